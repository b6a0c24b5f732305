"""Sweep GADGET's guidance strengths (lambda_cfg x lambda_cbf) on the *validation* problems.

    python -m experiments.data.make_valsets --out data/valsets --n 50
    python -m experiments.studies.sweep_guidance --valsets data/valsets --n 20 --envs shelf,bin,spheres \
        --lambda-cfg 0,1,3 --lambda-cbf-scale 0,0.1,1,10 --out results/sweeps/grid

Each setting runs `experiments.eval` on the first ``--n`` problems of ``<valsets>/<robot>_<env>.json``
(scene seeds 20,000,000+, never the test sets) into ``<out>/cfg<w>_cbf<s>/`` (resumable), all in
one process: the guidance values are traced, so the sampler compiles once. A CBF scale of 0 runs
``gadget_nocbf`` (no CBF term at all), any other runs ``gadget`` with lambda_cbf = scale x
`DEFAULT_LAMBDA_CBF`. Writes ``<out>/sweep.json`` and prints a table of SR / CI / T per setting.

``--configs FILE`` sweeps a list of named settings instead of the lambda grid (static ones too, e.g.
reverse steps or the CBF window; each new static value compiles once)::

    [{"tag": "k100_last10", "method": "gadget", "settings": {"steps": 100, "cbf_last_steps": 10}}, ...]

(``settings``: `experiments.eval.EvalSettings` fields). Every run also writes ``<out>/best.json``: the
``gadget`` setting with the highest SR averaged over the environments (ties: lower CI, then lower T),
which ``python -m experiments.eval --settings <out>/best.json`` takes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib

from experiments import eval as ev
from gadget_jax.errors import ConfigurationError
from gadget_jax.robot.arm import ROBOT_NAMES, load_robot
from gadget_jax.sampling.cbf import DEFAULT_LAMBDA_CBF


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--valsets", type=pathlib.Path, default=pathlib.Path("data/valsets"))
    ap.add_argument("--robot", default="panda", choices=ROBOT_NAMES,
                    help="the deployed arm: its <valsets>/<robot>_<env>.json (make_valsets --robots)")
    ap.add_argument("--envs", default="shelf,bin,spheres")
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--lambda-cfg", default="0,1,3")
    ap.add_argument("--lambda-cbf-scale", default="0,0.1,1,10", help="multiples of DEFAULT_LAMBDA_CBF (0 = no CBF)")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--samples", type=int, default=30)
    ap.add_argument("--checkpoint", default=str(ev.DEFAULT_CHECKPOINT))
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("results/sweeps/grid"))
    ap.add_argument("--configs", type=pathlib.Path, default=None,
                    help="JSON list of {tag, method, settings} to sweep instead of the lambda grid")
    ap.add_argument("--table", type=pathlib.Path, default=None,
                    help="only print the markdown table of an existing sweep.json (and write sweep.md beside it)")
    a = ap.parse_args(argv)
    if a.table is not None:
        out = json.loads(a.table.read_text())
        text = sweep_table(out)
        (a.table.parent / "sweep.md").write_text(text)
        print(text)
        return out
    sets = [(e, a.valsets / f"{a.robot}_{e}.json") for e in a.envs.split(",")]
    missing = [str(f) for _, f in sets if not (f.is_file() or f.with_name(f.name + ".gz").is_file())]  # as load_problems
    if missing:
        raise ConfigurationError(f"no validation set {', '.join(missing)}: make it with "
                                 f"`python -m experiments.data.make_valsets --robots {a.robot} --families {a.envs}`")
    robot = load_robot(a.robot)  # one Robot for every setting: the sampler compiles once
    rows = []
    for tag, method, s in _settings(a):
        w, scale = s.lambda_cfg, (s.lambda_cbf if s.lambda_cbf is not None else DEFAULT_LAMBDA_CBF) / DEFAULT_LAMBDA_CBF
        if method == "gadget_nocbf":
            scale = 0.0
        summary = ev.evaluate(a.robot, sets, [method], a.n, s, a.out / tag, plot=False, progress=False,
                              command=f"sweep_guidance {tag}", robot=robot)
        for env, _ in sets:
            agg = summary["envs"][env]["methods"][method]["aggregate"]
            rows.append({"tag": tag, "method": method, "settings": dataclasses.asdict(s), "lambda_cfg": w, "lambda_cbf_scale": scale, "lambda_cbf": scale * DEFAULT_LAMBDA_CBF,
                         "env": env, "n": agg["n"], "sr": agg["sr"], "ci": agg["ci"],
                         "free_share": agg["free_share"], "time_mean": agg["time_all"]["mean"]})
            print(f"{tag:>16} {env:>8}: SR {100 * agg['sr']:5.1f} %  CI {100 * agg['ci']:5.1f} %  free "
                  f"{100 * agg['free_share']:5.1f} %  T {agg['time_all']['mean']:.2f} s (n {agg['n']})", flush=True)
    out = {"valsets": str(a.valsets), "robot": a.robot, "n": a.n, "settings": dataclasses.asdict(ev.EvalSettings(samples=a.samples,
                                                                                                steps=a.steps)),
           "devices": ev.devices_record(), "rows": rows}
    best = pick_best(rows)
    out["best"] = best
    a.out.mkdir(parents=True, exist_ok=True)
    _write_json(a.out / "sweep.json", out)
    (a.out / "sweep.md").write_text(sweep_table(out))
    if best is not None:
        _write_json(a.out / "best.json", best)
        print(f"best: {best['tag']} (mean SR {100 * best['mean_sr']:.1f} %, CI {100 * best['mean_ci']:.1f} %, "
              f"T {best['mean_time']:.2f} s) -> {a.out / 'best.json'}", flush=True)
    return out


def sweep_table(out: dict) -> str:
    """Markdown: one row per setting, SR / CI / mean T per environment, and the mean SR."""
    rows = out["rows"]
    envs = list(dict.fromkeys(r["env"] for r in rows))
    tags = list(dict.fromkeys(r["tag"] for r in rows))
    best = (out.get("best") or {}).get("tag")
    head = "| setting | method | " + " | ".join(f"{e} SR / CI [%] / T [s]" for e in envs) + " | mean SR [%] |"
    lines = [head, "| --- | --- | " + " | ".join("---" for _ in envs) + " | --- |"]
    for tag in tags:
        rs = {r["env"]: r for r in rows if r["tag"] == tag}
        cells = [f"{100 * rs[e]['sr']:.0f} / {100 * rs[e]['ci']:.1f} / {rs[e]['time_mean']:.2f}" if e in rs else "-"
                 for e in envs]
        mean = sum(r["sr"] for r in rs.values()) / len(rs)
        name = f"**{tag}**" if tag == best else tag
        lines.append(f"| {name} | {next(iter(rs.values()))['method']} | " + " | ".join(cells) + f" | {100 * mean:.1f} |")
    n = sorted({r["n"] for r in rows})
    dev = out.get("devices", {})
    return "\n".join(lines) + f"\n\nn = {n} validation problems per environment; devices: {json.dumps(dev)}\n"


def _write_json(path: pathlib.Path, obj: object) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    tmp.replace(path)


def _settings(a: argparse.Namespace):
    """(tag, method, EvalSettings) of every setting to run."""
    if a.configs is None:
        for w in _floats(a.lambda_cfg):
            for scale in _floats(a.lambda_cbf_scale):
                method = "gadget_nocbf" if scale == 0 else "gadget"
                yield (f"cfg{w:g}_cbf{scale:g}", method,
                       ev.EvalSettings(samples=a.samples, steps=a.steps, lambda_cfg=w,
                                       lambda_cbf=scale * DEFAULT_LAMBDA_CBF, checkpoint=a.checkpoint))
        return
    try:
        items = json.loads(a.configs.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigurationError(f"--configs {a.configs}: cannot read a JSON list ({e})") from e
    if not isinstance(items, list) or not all(isinstance(c, dict) and "tag" in c for c in items):
        raise ConfigurationError(f"--configs {a.configs}: expected a list of objects with a 'tag'")
    fields = {f.name for f in dataclasses.fields(ev.EvalSettings)}
    for c in items:
        method = c.get("method", "gadget")
        if method not in ("gadget", "gadget_nocbf"):
            raise ConfigurationError(f"--configs {a.configs}: {c['tag']}: method must be gadget or gadget_nocbf")
        bad = sorted(set(c.get("settings", {})) - fields)
        if bad:
            raise ConfigurationError(f"--configs {a.configs}: {c['tag']}: unknown settings {bad}")
        base = ev.EvalSettings(samples=a.samples, steps=a.steps, checkpoint=a.checkpoint)
        yield c["tag"], method, dataclasses.replace(base, **c.get("settings", {}))


def pick_best(rows: list[dict]) -> dict | None:
    """The `gadget` setting with the highest mean SR over environments (ties: lower mean CI, then T)."""
    by_tag: dict[str, list[dict]] = {}
    for r in rows:
        if r["method"] == "gadget":
            by_tag.setdefault(r["tag"], []).append(r)
    if not by_tag:
        return None

    def score(rs: list[dict]) -> tuple[float, float, float]:
        k = len(rs)
        return (-sum(r["sr"] for r in rs) / k, sum(r["ci"] for r in rs) / k, sum(r["time_mean"] for r in rs) / k)

    tag = min(by_tag, key=lambda t: score(by_tag[t]))
    sr, ci, t = score(by_tag[tag])
    settings = {k: v for k, v in by_tag[tag][0]["settings"].items() if k not in ("checkpoint", "mpd_checkpoint")}
    return {"tag": tag, "mean_sr": -sr, "mean_ci": ci, "mean_time": t, "settings": settings,
            "per_env": {r["env"]: {"sr": r["sr"], "ci": r["ci"], "n": r["n"]} for r in by_tag[tag]}}


if __name__ == "__main__":
    main()
