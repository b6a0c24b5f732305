"""The benchmark's names, paper numbers and `EvalSettings` (what defines a record)."""

from __future__ import annotations

import dataclasses
import json
import pathlib

from gadget_jax.errors import ConfigurationError
from gadget_jax.sampling.reverse import (
    RECOMMENDED_CBF_ITERS,
    RECOMMENDED_CBF_LAST_STEPS,
    RECOMMENDED_CBF_SUBSTEPS,
    RECOMMENDED_LAMBDA_CFG,
)

ENVS = ("spheres", "bin", "shelf")  # the paper's families (Table 1; --env all)
# everyday task families with grasp goals (gadget_jax.scene.generate.TASK_FAMILIES; --env everyday)
TASK_ENVS = ("tabletop", "tabletop_under", "crate", "cage", "bookshelf")
METHODS = ("gadget", "gadget_recover", "gadget_nocbf", "mpd", "mpnet", "dp3", "birrt", "bitstar", "linear")
DEFAULT_METHODS = ("gadget", "gadget_nocbf", "mpd", "birrt", "bitstar")
DIFFUSION_METHODS = ("gadget", "gadget_nocbf", "mpd")
PLANNER_METHODS = ("birrt", "bitstar")
LABELS = {"gadget": "GADGET", "gadget_recover": "GADGET + recovery", "gadget_nocbf": "GADGET w/o CBF", "mpd": "MPD", "birrt": "Bi-RRT",
          "bitstar": "BIT*", "linear": "straight line", "mpnet": "MPNet", "dp3": "DP3"}
TESTSETS = pathlib.Path("data/testsets")
DEFAULT_CHECKPOINT = pathlib.Path("checkpoints/gadget_panda")
DEFAULT_MPD_CHECKPOINT = pathlib.Path("checkpoints/mpd_panda")
PLANNER_WAYPOINTS = 64  # a planner path is checked on at least this many waypoints (CI denominator)
# GADGET with CBF, paper Table 1 (Panda): spheres / bin / shelf
PAPER = {"spheres": {"sr": 95.5, "ci": 8.2, "time": 0.59, "path_length": 8.3},
         "bin": {"sr": 92.2, "ci": 4.6, "time": 0.60, "path_length": 8.7},
         "shelf": {"sr": 80.1, "ci": 5.9, "time": 0.77, "path_length": 8.7}}
# GADGET with CBF, paper's cross-robot results (spheres scenes, model trained on the Panda only): SR [%]
PAPER_ROBOTS_SR = {"panda": 95.5, "gen3_7dof": 97.7, "gen3_6dof": 97.9, "ur5": 89.7}


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """Everything that defines the records (a change makes existing records incompatible)."""

    samples: int = 30
    seed: int = 0
    steps: int | None = None  # reverse steps (None = the K training steps)
    lambda_cfg: float = RECOMMENDED_LAMBDA_CFG
    lambda_cbf: float | None = None  # None = guidance.DEFAULT_LAMBDA_CBF
    eps: float | None = None  # None: the `GuideParams.create` defaults, for these four
    alpha_cbf: float | None = None
    max_step: float | None = None
    lambda_self: float = 0.0  # GADGET's self-collision barrier weight (0 = off, the paper; guidance module docstring)
    eps_self: float | None = None  # its margin, m (None = guidance.DEFAULT_EPS_SELF)
    end_taper: float = 0.0  # GADGET's end relaxation of the barrier, waypoints (0 = off, the paper; guidance docstring)
    smooth_width: float = 0.0  # GADGET's CBF step spread over neighbouring waypoints (0 = off, the paper; guidance.smooth_step)
    cbf_iters: int = RECOMMENDED_CBF_ITERS
    cbf_substeps: int = RECOMMENDED_CBF_SUBSTEPS  # GADGET's barrier states per segment (1 = the waypoints only, the paper)
    cbf_last_steps: int | None = RECOMMENDED_CBF_LAST_STEPS  # GADGET's CBF only at the last this many steps (None = every step)
    cbf_field: bool = False  # GADGET's barrier read from a distance field (sampling.cbf_field; False = the pair form, the paper)
    mpd_lambda: float | None = None  # None = the GADGET CBF's lambda_cbf (see `mpd_guide`)
    mpd_guide_fraction: float = 0.25
    mpd_guide_iters: int = 5
    birrt_time: float = 10.0
    bitstar_time: float = 1.0
    simplify_time: float | None = None  # None = OMPL simplifyMax
    resolution: float = 0.01
    recover_budget: float = 20.0  # gadget_recover: plan's time_budget, s (recovery stages stop at it)
    n_max: int | None = None  # diffusion methods: voxel slots of the encoder and CBF (None = the trained num_points)
    checkpoint: str = str(DEFAULT_CHECKPOINT)
    mpd_checkpoint: str = str(DEFAULT_MPD_CHECKPOINT)
    mpnet_checkpoint: str = "checkpoints/mpnet_panda"  # the learned baselines (experiments/evaluation/baselines.py)
    dp3_checkpoint: str = "checkpoints/dp3_panda"



def apply_settings_file(s: EvalSettings, path: pathlib.Path) -> EvalSettings:
    """`s` with the fields given in the JSON object at `path` (a sweep's best.json: its "settings").

    Raises:
        ConfigurationError: unreadable file, not an object, or a key that is no EvalSettings field.
    """
    try:
        d = json.loads(pathlib.Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigurationError(f"--settings {path}: cannot read a JSON object ({e})") from e
    if isinstance(d, dict) and isinstance(d.get("settings"), dict):
        d = d["settings"]
    if not isinstance(d, dict):
        raise ConfigurationError(f"--settings {path}: expected a JSON object of EvalSettings fields")
    fields = {f.name for f in dataclasses.fields(EvalSettings)}
    bad = sorted(set(d) - fields)
    if bad:
        raise ConfigurationError(f"--settings {path}: unknown field(s) {bad}; allowed: {sorted(fields)}")
    return dataclasses.replace(s, **d)

