"""Scene embeddings: t-SNE of the encoder's scene codes phi(s) per scene family, with silhouette scores.

    python -m experiments.studies.embeddings                       # 200 scenes per family (~1 min on a CPU)
    python -m experiments.studies.embeddings --n 50 --out /tmp/emb

Scenes: the first ``--n`` distinct scenes of every ``data/testsets/<robot>_*.json`` family file
(``spheres``, ``bin``, ``shelf`` and any newer family found there; ``--families`` restricts them),
voxelised as in training (`gadget_jax.perception.voxels.scene_voxels`, N = the encoder's points) and encoded by
the checkpoint's PointNet (`GadgetNet.encode`). The codes (D = the latent size) are embedded in 2-D by
scikit-learn's t-SNE (``--perplexity``, PCA initialisation, ``--seed``).

Silhouette score (scikit-learn, Euclidean; in [-1, 1], 1 = tight, well separated families) of the
family labels, on the raw codes and on the 2-D embedding. Outputs under ``--out`` (default
``results/studies/embeddings``): ``embeddings.png``, ``table.md``, ``summary.json`` and ``codes.npz``
(codes, labels, 2-D embedding).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import numpy as np

from experiments.eval import file_id
from gadget_jax.errors import GadgetError
from gadget_jax.scene.files import atomic_write_text, load_problems

TESTSETS = pathlib.Path("data/testsets")
OUT = pathlib.Path("results/studies/embeddings")
CORE_FAMILIES = ("spheres", "bin", "shelf")


def family_files(robot: str, families: tuple[str, ...] | None) -> dict[str, pathlib.Path]:
    """family -> test-set file: the core families first, then any other ``<robot>_<family>.json`` (or ``.json.gz``)."""
    files = sorted([*TESTSETS.glob(f"{robot}_*.json"), *TESTSETS.glob(f"{robot}_*.json.gz")])
    found = {p.name.removesuffix(".gz").removesuffix(".json")[len(robot) + 1:]: p for p in files}
    order = [f for f in CORE_FAMILIES if f in found] + sorted(f for f in found if f not in CORE_FAMILIES)
    if families is not None:
        missing = sorted(set(families) - set(found))
        if missing:
            raise GadgetError(f"no test set for famil(ies) {missing} in {TESTSETS} (have {sorted(found)})")
        order = [f for f in order if f in families]
    return {f: found[f] for f in order}


def distinct_scenes(path: pathlib.Path, n: int) -> list:
    """The first n distinct scenes of a problem file (problems may share a scene)."""
    out, seen = [], set()
    for p in load_problems(path):
        key = json.dumps(p.scene.to_dict(), sort_keys=True)
        if key not in seen:
            seen.add(key)
            out.append(p.scene)
            if len(out) == n:
                break
    return out


def encode_scenes(model, scenes: list, batch: int = 64) -> np.ndarray:
    """(S, D) scene codes phi(s) of the model's encoder, scenes voxelised as in training."""
    import jax
    import jax.numpy as jnp

    from gadget_jax.model.network import GadgetNet
    from gadget_jax.perception.voxels import scene_voxels

    net = GadgetNet(model.cfg)
    enc = jax.jit(lambda p, m: net.apply({"params": model.params}, p, m, method=GadgetNet.encode))
    n_pts = model.cfg.encoder.num_points
    codes = []
    for lo in range(0, len(scenes), batch):
        vs = [scene_voxels(s, n_max=n_pts) for s in scenes[lo:lo + batch]]
        pts = jnp.stack([v.points for v in vs])
        mask = jnp.stack([v.mask for v in vs])
        if len(vs) < batch:  # pad the last batch: one compile
            pad = batch - len(vs)
            pts = jnp.concatenate([pts, jnp.zeros((pad,) + pts.shape[1:], pts.dtype)])
            mask = jnp.concatenate([mask, jnp.zeros((pad,) + mask.shape[1:], mask.dtype)])
        codes.append(np.asarray(enc(pts, mask))[:len(vs)])
    return np.concatenate(codes)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robot", default="panda")
    ap.add_argument("--families", default=None, help="comma-separated (default: every test-set family)")
    ap.add_argument("--n", type=int, default=200, help="distinct scenes per family")
    ap.add_argument("--checkpoint", default="checkpoints/gadget_panda")
    ap.add_argument("--perplexity", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=pathlib.Path, default=OUT)
    a = ap.parse_args(argv)
    if a.n < 2:
        ap.error(f"--n must be >= 2, got {a.n}")
    from experiments.plan import load_model_or_exit

    try:
        files = family_files(a.robot, None if a.families is None else tuple(a.families.split(",")))
        if len(files) < 2:
            raise GadgetError(f"need >= 2 families for a silhouette score, found {list(files)}")
        scenes = {f: distinct_scenes(p, a.n) for f, p in files.items()}
    except GadgetError as e:
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    model = load_model_or_exit(a.checkpoint)
    import jax
    from sklearn.manifold import TSNE
    from sklearn.metrics import silhouette_samples, silhouette_score

    t0 = time.perf_counter()
    labels = np.concatenate([np.full(len(s), k) for k, s in enumerate(scenes.values())])
    codes = encode_scenes(model, [s for ss in scenes.values() for s in ss])
    encode_s = time.perf_counter() - t0
    perplexity = min(a.perplexity, (len(codes) - 1) / 3)
    emb = TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=a.seed).fit_transform(codes)
    sil_codes = float(silhouette_score(codes, labels))
    sil_2d = float(silhouette_score(emb, labels))
    per_codes, per_2d = silhouette_samples(codes, labels), silhouette_samples(emb, labels)
    per_family = {f: {"codes": float(per_codes[labels == k].mean()), "tsne": float(per_2d[labels == k].mean())}
                  for k, f in enumerate(files)}
    core = np.isin(labels, [k for k, f in enumerate(files) if f in CORE_FAMILIES])
    sil_core = (float(silhouette_score(codes[core], labels[core]))
                if len(set(labels[core].tolist())) >= 2 else None)
    from experiments.machine import cpu_model

    device = (f"{os.cpu_count()}-core {cpu_model()} CPU" if jax.default_backend() == "cpu"
              else f"{jax.devices()[0].device_kind} ({jax.default_backend()})")

    meta = {"command": "python -m experiments.studies.embeddings " + " ".join(sys.argv[1:] if argv is None else argv),
            "date": time.strftime("%Y-%m-%d", time.gmtime()), "device": device, "cpu": cpu_model(),
            "checkpoint": a.checkpoint, "families": {f: str(p) for f, p in files.items()},
            "n": {f: len(s) for f, s in scenes.items()}, "latent_dim": int(codes.shape[1]),
            "file_sha256_12": {f: file_id(p) for f, p in files.items()},
            "perplexity": perplexity, "seed": a.seed, "silhouette_codes": sil_codes, "silhouette_tsne": sil_2d,
            "silhouette_per_family": per_family, "silhouette_codes_core_families": sil_core, "encode_s": encode_s}
    a.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(a.out / "summary.json", json.dumps(meta, indent=1))
    tmp = a.out / ".codes.tmp.npz"
    np.savez_compressed(tmp, codes=codes, labels=labels, tsne=emb, families=np.array(list(files)))
    tmp.replace(a.out / "codes.npz")
    rows = [f"| {f} | {len(s)} | {per_family[f]['codes']:.3f} | {per_family[f]['tsne']:.3f} | {files[f]} |"
            for f, s in scenes.items()]
    atomic_write_text(a.out / "table.md", "\n".join([
        f"# Scene embeddings: t-SNE of the {a.checkpoint} encoder's codes", "",
        f"Command: `{meta['command']}`; {device}, {meta['cpu']}; {meta['date']}.", "",
        f"Silhouette score of the family labels (Euclidean): {sil_codes:.3f} on the {codes.shape[1]}-D codes, "
        f"{sil_2d:.3f} on the 2-D t-SNE (perplexity {perplexity:g}, seed {a.seed})"
        + ("" if sil_core is None else f"; {sil_core:.3f} on the codes of the paper's families "
           f"({', '.join(f for f in files if f in CORE_FAMILIES)}) alone") + ".", "",
        "| family | scenes (first distinct ones of the file) | mean silhouette, codes | mean silhouette, t-SNE | file |",
        "| --- | --- | --- | --- | --- |", *rows, ""]))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 5.6), layout="constrained")
    for k, f in enumerate(files):
        sel = labels == k
        ax.scatter(emb[sel, 0], emb[sel, 1], s=9, alpha=0.75, label=f"{f} (n = {int(sel.sum())})")
    ax.legend(fontsize=8, markerscale=1.5)
    ax.set(xlabel="t-SNE 1", ylabel="t-SNE 2", xticks=[], yticks=[])
    ax.set_title(f"t-SNE of the scene codes phi(s) ({codes.shape[1]}-D, {a.checkpoint.rstrip('/').split('/')[-1]}), "
                 f"{a.robot} test scenes\nsilhouette {sil_codes:.2f} (codes) / {sil_2d:.2f} (2-D); "
                 f"n = {len(codes)} scenes; {device}", fontsize=9)
    png = a.out / "embeddings.png"
    tmp_png = a.out / ".embeddings.tmp.png"
    fig.savefig(tmp_png, dpi=110)
    plt.close(fig)
    tmp_png.replace(png)
    print(f"silhouette {sil_codes:.3f} (codes), {sil_2d:.3f} (t-SNE); n = {meta['n']} -> {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
