"""The scale of the CBF's field form (`sampling.cbf_field.FIELD_CBF_SCALE`): the ratio of the pair form's gradient
norm to the field form's, per sample, on validation problems, so that one `lambda_cbf` serves both forms.

    python -m experiments.studies.cbf_field_scale --per-family 4 --out results/studies/cbf_field_scale.json

The samples are the reverse process without the CBF (`fast10_sub2`, `cbf_last_steps` 0; every one of them violates
the barrier somewhere), both losses are evaluated at them (x_t = x_{t-1}) with the encoder's voxels, and the printed
ratio is computed at the scale in the code: the scale to set is that scale times the median ratio. Also printed, the
median cosine between the two gradients (their directions agree where it is near 1).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib

import numpy as np

from experiments.bench.plan import _problems, _settings
from experiments.cli import run_main
from gadget_jax.scene.files import atomic_write_text

FAMILIES = ("spheres", "bin", "shelf", "cage", "bookshelf", "tabletop")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-family", type=int, default=4, help="validation problems per family")
    ap.add_argument("--settings", default="experiments/presets/fast10_sub2.json")
    ap.add_argument("--out", default="results/studies/cbf_field_scale.json")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    import gadget_jax as gj
    from gadget_jax.check.field import voxel_field_device
    from gadget_jax.perception.voxels import scene_voxels
    from gadget_jax.sampling.cbf import cbf_loss
    from gadget_jax.sampling.cbf_field import FIELD_CBF_SCALE, cbf_field_loss
    from gadget_jax.sampling.reverse import denoise

    model, robot = gj.load_model(gj.DEFAULT_CHECKPOINT), gj.load_robot("panda")
    cfg, guide, _ = _settings(model, args.settings)
    plain, sub = dataclasses.replace(cfg, cbf_last_steps=0), cfg.cbf_substeps
    pair = jax.jit(jax.vmap(jax.grad(lambda m, v, g: cbf_loss(robot, m, m, v, g, None, sub)), in_axes=(0, None, None)))
    fld = jax.jit(jax.vmap(jax.grad(lambda m, f, v, g: cbf_field_loss(robot, m, m, f, v, g, sub)),
                           in_axes=(0, None, None, None)))
    build = jax.jit(voxel_field_device)
    rows = []
    for fam, i, p in _problems(FAMILIES, args.per_family, split="val"):
        v = scene_voxels(p.scene, n_max=model.cfg.encoder.num_points)
        paths = denoise(model.params, robot, v, jnp.asarray(p.q_start), jnp.asarray(p.q_goal), jax.random.key(i),
                        guide, plain)
        a = np.asarray(pair(paths, v, guide)).reshape(len(paths), -1)
        b = np.asarray(fld(paths, build(v), v, guide)).reshape(len(paths), -1)
        na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        ok = (na > 0) & (nb > 0)
        rows.append({"family": fam, "index": i, "violating_both": int(ok.sum()),
                     "pairs_only": int(((na > 0) & (nb == 0)).sum()), "field_only": int(((na == 0) & (nb > 0)).sum()),
                     "ratio": (na[ok] / nb[ok]).tolist(), "cosine": (np.sum(a * b, 1)[ok] / (na * nb)[ok]).tolist()})
        print(f"{fam:10s} {i}  both {ok.sum():2d}  ratio median {np.median(rows[-1]['ratio']):.4f}  "
              f"cosine median {np.median(rows[-1]['cosine']):.2f}", flush=True)
    ratio = np.concatenate([r["ratio"] for r in rows])
    summary = {"scale_in_code": FIELD_CBF_SCALE, "median_ratio": float(np.median(ratio)),
               "scale_to_set": float(FIELD_CBF_SCALE * np.median(ratio)),
               "median_cosine": float(np.median(np.concatenate([r["cosine"] for r in rows]))),
               "per_family_median_ratio": {f: float(np.median(np.concatenate([r["ratio"] for r in rows
                                                                               if r["family"] == f])))
                                           for f in FAMILIES},
               "settings": args.settings, "per_family": args.per_family, "device": jax.devices()[0].device_kind}
    print(json.dumps(summary, indent=1))
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps({"summary": summary, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    run_main(main)
