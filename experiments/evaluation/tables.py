"""Markdown tables and the bar chart of a summary."""

from __future__ import annotations

import json
import pathlib
from typing import Any

from experiments.evaluation.settings import LABELS, METHODS, PAPER, PAPER_ROBOTS_SR
from gadget_jax.robot.arm import ROBOT_NAMES


def _fmt(x: float | None, scale: float = 1.0, digits: int = 2) -> str:
    return "-" if x is None else f"{x * scale:.{digits}f}"


def _pm(st: dict[str, Any], scale: float = 1.0, digits: int = 2) -> str:
    if not st or st.get("mean") is None:
        return "-"
    return f"{st['mean'] * scale:.{digits}f} ± {st['std'] * scale:.{digits}f}"


def _sr95(a: dict[str, Any]) -> str:
    """The Wilson interval of an aggregate's SR as "lo-hi" in %, or "-"."""
    ci95 = a.get("sr_ci95")
    return "-" if not ci95 else f"{100 * ci95[0]:.1f}-{100 * ci95[1]:.1f}"


def render_tables(summary: dict[str, Any]) -> str:
    """Markdown: the paper's layout, then the extra metrics."""
    envs = [e for e in summary["envs"]]
    methods = [m for m in METHODS if any(m in summary["envs"][e]["methods"] for e in envs)]
    robot = summary["robot"]
    out = [f"# Benchmark: {robot}", "",
           "T [s] (mean ± std over successes), CI [%] (waypoints in collision), PL [rad] (returned path, mean ± std "
           "over successes), SR [%]. n = problems per environment.", ""]
    head = "| method | " + " | ".join(f"{e} T [s] | {e} CI [%] | {e} PL [rad] | {e} SR [%]" for e in envs) + " |"
    out += [head, "|" + " --- |" * (1 + 4 * len(envs))]
    for m in methods:
        cells = []
        for e in envs:
            a = summary["envs"][e]["methods"].get(m, {}).get("aggregate")
            if a is None:
                cells += ["-"] * 4
                continue
            cells += [_pm(a["time"]), _fmt(a["ci"], 100, 1), _pm(a["path_length"], 1, 1), _fmt(a["sr"], 100, 1)]
        out.append(f"| {LABELS[m]} | " + " | ".join(cells) + " |")
    if robot == "panda" and any(e in PAPER for e in envs):
        cells = []
        for e in envs:
            p = PAPER.get(e)
            cells += ["-"] * 4 if p is None else [f"{p['time']:.2f}", f"{p['ci']:.1f}", f"{p['path_length']:.1f}",
                                                  f"{p['sr']:.1f}"]
        out.append("| GADGET (paper, Table 1) | " + " | ".join(cells) + " |")
    elif robot in PAPER_ROBOTS_SR and "spheres" in envs:
        cells = []
        for e in envs:
            cells += ["-"] * 3 + [f"{PAPER_ROBOTS_SR[robot]:.1f}" if e == "spheres" else "-"]
        out.append("| GADGET (paper, zero-shot) | " + " | ".join(cells) + " |")
    ns = {e: sorted({a["aggregate"]["n"] for a in summary["envs"][e]["methods"].values()}) for e in envs}
    out += ["", "n: " + ", ".join(f"{e} {'/'.join(map(str, v))}" for e, v in ns.items())]
    aggs = [(e, m, entry.get("aggregate", {})) for e in envs for m, entry in summary["envs"][e]["methods"].items()]
    part = [f"{e}/{LABELS[m]} {a['n_timed']} of {a['n']}" for e, m, a in aggs  # summaries before n_timed: all timed
            if a.get("n_timed", a.get("n")) != a.get("n")]
    if part:
        out += ["", "T statistics from the queries run one at a time (the rest ran batched for throughput, "
                "--query-batch): " + ", ".join(part) + "."]
    out += [""]
    out += ["Extra metrics (not in the paper): d_min [cm] = clearance of the returned path to the obstacles (mean ± "
            "std over successes), free [%] = share of collision-free samples, T p50 / p95 [s] over successes, T all "
            "[s] = mean over every query (failures: time spent), SR 95 % = Wilson interval.", ""]
    out += ["| env | method | d_min [cm] | free [%] | T p50 [s] | T p95 [s] | T all [s] | SR 95 % | compile [s] |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for e in envs:
        for m in methods:
            a = summary["envs"][e]["methods"].get(m, {}).get("aggregate")
            if a is None:
                continue
            comp = a.get("compile_s", {})
            out.append(f"| {e} | {LABELS[m]} | {_pm(a['d_min'], 100, 1)} | {_fmt(a['free_share'], 100, 1)} | "
                       f"{_fmt(a['time']['p50'])} | {_fmt(a['time']['p95'])} | {_fmt(a['time_all']['mean'])} | {_sr95(a)} | "
                       f"{_fmt(comp.get('total') if comp.get('count') else None, 1, 1)} |")
    by_device: dict[str, list[str]] = {}
    for e in envs:
        for m, entry in summary["envs"][e]["methods"].items():
            timed = entry.get("aggregate", {}).get("timed_on")
            if not entry.get("aggregate", {}).get("n"):
                continue  # no records yet: nothing was timed
            dev = entry.get("devices") or summary.get("devices", {})
            text = ("timed on " + " + ".join(timed)) if timed else (
                f"JAX on {', '.join(dev.get('jax_devices', []))} ({dev.get('jax_backend')}), host CPU {dev.get('cpu')} "
                f"({dev.get('cpu_count')} logical cores)")
            if f"{e}/{LABELS[m]}" not in by_device.setdefault(text, []):
                by_device[text].append(f"{e}/{LABELS[m]}")
    out += [""] + [f"Devices: {text}: {', '.join(runs)}." for text, runs in by_device.items()]
    older = [f"{e}/{LABELS[m]} ({', '.join(entry['config']['records_config_ids'])})" for e in envs
             for m, entry in summary["envs"][e]["methods"].items() if entry.get("config", {}).get("records_config_ids")]
    if older:
        out += ["", "Records of an earlier configuration than this code's, summarised as they are (--aggregate-only; "
                "they do not resume): " + ", ".join(older) + "."]
    return "\n".join(out) + "\n"


def plot_bars(summary: dict[str, Any], png: pathlib.Path) -> None:
    """Grouped bars of SR (with its Wilson interval) and CI per environment and method, each bar labelled with
    the n of its records (`experiments.plotting.plot_eval_bars`)."""
    from experiments.plotting import plot_eval_bars

    plot_eval_bars(summary, png)


def render_robot_table(out: pathlib.Path) -> str | None:
    """Markdown: the spheres results of every robot with a ``summary_<robot>.json`` in ``out`` (zero-shot transfer
    of the Panda model), beside the paper's SR; None when fewer than two robots have spheres results."""
    rows, robots = [], []
    for robot in ROBOT_NAMES:
        path = out / f"summary_{robot}.json"
        if not path.exists():
            continue
        methods = json.loads(path.read_text())["envs"].get("spheres", {}).get("methods", {})
        aggs = {m: methods[m]["aggregate"] for m in METHODS if methods.get(m, {}).get("aggregate", {}).get("n")}
        if not aggs:
            continue
        robots.append(robot)
        for m, a in aggs.items():
            paper = f"{PAPER_ROBOTS_SR[robot]:.1f}" if m == "gadget" else "-"
            rows.append(f"| {robot} | {LABELS[m]} | {a['n']} | {_fmt(a['sr'], 100, 1)} | {_sr95(a)} | {paper} | "
                        f"{_fmt(a['ci'], 100, 1)} | {_pm(a['time'])} | {_pm(a['path_length'], 1, 1)} | "
                        f"{_pm(a['d_min'], 100, 1)} |")
    if len(robots) < 2:
        return None
    return "\n".join([
        "# Spheres scenes per robot (the model is trained on the Panda only; the others are zero-shot)", "",
        "SR [%] (95 % Wilson interval), paper SR = GADGET with CBF in the paper; CI [%] waypoints in collision; "
        "T [s] and PL [rad] mean ± std over successes; d_min [cm] clearance of the returned path.", "",
        "| robot | method | n | SR [%] | SR 95 % | paper SR [%] | CI [%] | T [s] | PL [rad] | d_min [cm] |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |", *rows, ""])


