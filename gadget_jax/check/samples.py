"""Verifying sampled paths at the project's 0.01 rad resolution (`check_paths` semantics: no joint
moves more than `resolution` between checked states), three ways:

* `check_samples` (host, two passes): the waypoints of all B samples in one batched call, then the
  interior states of the samples whose waypoints are free, each segment at its own substep count
  (`segment_states`), in a few fixed-size calls; with ``shortest`` (`_check_samples`) the survivors
  are taken shortest first and the pass stops once the shortest free path is known.
* `check_samples_device`: the same states and verdicts in one jitted call (no host round trip), for
  accelerators.
* `check_paths_voxels`: against occupied voxel cubes instead of scene primitives (no `Scene` at hand,
  e.g. perception output); the two functions above use it when given no scene.

`gadget_jax.sampling.reverse` calls these after the reverse process and re-exports them.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from gadget_jax.check.device import (
    DEFAULT_RESOLUTION,
    MAX_SUBSTEPS,
    CheckResult,
    check_paths_arrays,
    check_states_arrays,
    eval_states,
    scene_check_inputs,
    segment_states,
    state_mins,
)
from gadget_jax.check.field import VoxelField, cached_field
from gadget_jax.check.voxels import (
    _voxel_state,
    _voxel_states,
    check_paths_voxels,
    map_state_chunks,
    voxel_allow,
    voxel_state_mins,
)
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.robot.arm import Robot
from gadget_jax.scene.arrays import SceneArrays
from gadget_jax.scene.primitives import Scene


def path_lengths(paths: np.ndarray) -> np.ndarray:
    """(B, T, dof) -> (B,) joint-space lengths sum_k ||x_{k+1} - x_k||_2, rad (float64)."""
    p = np.asarray(paths, np.float64)
    return np.sum(np.linalg.norm(np.diff(p, axis=-2), axis=-1), axis=-1)


CHECK_MODES = ("all", "shortest", "device")
DENSE_CHUNK = 4  # paths per group of the dense pass with check="shortest"


DEVICE_CHECK_CHUNK = 4096  # states per lax.map slice of `check_samples_device` (bounds the pair memory)


@functools.partial(jax.jit, static_argnames=("voxel_check",))
def _check_samples_device(robot: Robot, arrays: SceneArrays | VoxelSet, allow, paths: jax.Array,
                          resolution: jax.Array, voxel_check: bool, field: VoxelField | None = None) -> CheckResult:
    """Jitted core of `check_samples_device`: the waypoints and every `segment_states` state of all B
    paths in one call, each path with the whole budget of (T - 1) (MAX_SUBSTEPS - 1) slots, i.e.
    `check_samples_packed` with a buffer no path within the budget can overflow."""
    T = paths.shape[1]
    return check_samples_packed(robot, arrays, allow, paths, resolution, voxel_check=voxel_check,
                                per_path=(T - 1) * (MAX_SUBSTEPS - 1), field=field)


PACKED_STATES_PER_PATH = 1024  # interior states per sample in the packed device check (B x this in all)


@functools.partial(jax.jit, static_argnames=("voxel_check", "per_path", "chunk"))
def check_samples_packed(robot: Robot, arrays: SceneArrays | VoxelSet, allow, paths: jax.Array, resolution: jax.Array,
                         voxel_check: bool, per_path: int = PACKED_STATES_PER_PATH,
                         field: VoxelField | None = None, chunk: int | None = None) -> CheckResult:
    """`_check_samples_device` with every sample's interior states packed into one buffer of B x `per_path`
    slots (instead of (T - 1)(MAX_SUBSTEPS - 1) slots a path, mostly padding): the same states and verdicts
    while they fit; a sample whose states fall past the buffer's end (the samples together need more than
    B x `per_path` states) is not verified (invalid), as is one over the per-path budget of `segment_states`.
    With voxels and their `field` (`check.field.voxel_field`), the states go through `voxel_state_mins`
    (the same verdicts, and the same distances below `FIELD_EXACT_BELOW`). The states are evaluated `chunk` at a
    time (static; None: `DEVICE_CHECK_CHUNK`): the same states and verdicts at any chunk."""
    B, T, dof = paths.shape
    if voxel_check:
        state_fn = lambda q: _voxel_state(robot, arrays, q, allow)  # noqa: E731
    else:
        state_fn = lambda q: state_mins(robot, arrays, q, allow)  # noqa: E731
    d = paths[:, 1:] - paths[:, :-1]
    n = jnp.maximum(1, jnp.ceil(jnp.max(jnp.abs(d), axis=-1) / resolution - 1e-9)).astype(jnp.int32)
    over = jnp.sum(n, axis=1) > (T - 1) * MAX_SUBSTEPS
    n = jnp.where(over[:, None], 1, n).reshape(-1)  # (B (T - 1),)
    counts = n - 1
    ends = jnp.cumsum(counts)  # one past each segment's last interior slot
    K = B * per_path
    j = jnp.arange(K)
    seg = jnp.minimum(jnp.searchsorted(ends, j, side="right"), B * (T - 1) - 1)
    used = j < ends[-1]
    u = ((j - (ends[seg] - counts[seg]) + 1) / n[seg]).astype(paths.dtype)
    states = paths[:, :-1].reshape(-1, dof)[seg] + u[:, None] * d.reshape(-1, dof)[seg]
    qs = jnp.concatenate([paths.reshape(B * T, dof), states])
    chunk = chunk or DEVICE_CHECK_CHUNK
    if voxel_check and field is not None:
        d_all, d_scene = map_state_chunks(lambda x: voxel_state_mins(robot, arrays, field, x, allow), qs, chunk)
    else:
        d_all, d_scene = jax.lax.map(state_fn, qs, batch_size=chunk)
    w_all, w_scene = d_all[: B * T].reshape(B, T), d_scene[: B * T].reshape(B, T)
    s_all = jnp.where(used, d_all[B * T:], jnp.inf)
    s_scene = jnp.where(used, d_scene[B * T:], jnp.inf)
    wp = w_all < 0.0
    hit = jnp.zeros(B * (T - 1), jnp.int32).at[seg].max((s_all < 0.0).astype(jnp.int32)).reshape(B, T - 1) > 0
    segc = hit | wp[:, :-1] | wp[:, 1:]
    path_of = seg // (T - 1)
    dmin = jnp.minimum(jnp.min(w_all, axis=1), jnp.full(B, jnp.inf).at[path_of].min(s_all))
    dsc = jnp.minimum(jnp.min(w_scene, axis=1), jnp.full(B, jnp.inf).at[path_of].min(s_scene))
    fits = ends.reshape(B, T - 1)[:, -1] <= K  # every interior state of the path has a slot
    lim = robot.q_limits
    inside = jnp.all((paths >= lim[:, 0] - 1e-6) & (paths <= lim[:, 1] + 1e-6), axis=(1, 2))
    valid = inside & ~jnp.any(wp, axis=1) & ~jnp.any(segc, axis=1) & ~over & fits
    return CheckResult(valid=valid, waypoint_collision=wp, segment_collision=segc, within_limits=inside,
                       min_distance=dmin, min_scene_distance=dsc, num_substeps=1)


def check_samples_device(robot: Robot, paths, voxels: VoxelSet, scene: Scene | SceneArrays | None = None,
                         allowed_contacts: tuple[tuple[str, str], ...] = (),
                         resolution: float = DEFAULT_RESOLUTION) -> CheckResult:
    """`check_samples` in one jitted call, for accelerators: the same states (`segment_states`: each
    segment at its own substep count, the per-path budget of (T - 1) x `MAX_SUBSTEPS`), the same
    verdicts, but no host round trip between the waypoint and the segment pass, and every sample is
    checked densely (also those with a colliding waypoint, so their distances are the dense ones).

    Each path gets the whole budget of (T - 1)(MAX_SUBSTEPS - 1) state slots whatever its length
    (slots past its states are masked), i.e. ~120k states for 30 Panda samples of 64 waypoints. That
    is meant for a GPU (not yet timed there); on a CPU it is far more work than `check_samples`, which
    evaluates only the states a path needs and only for paths whose waypoints are free (ad-hoc
    probe, commit fe8e120, 30 Panda samples on 3 validation shelves, 2-core CPU: 1.9-2.3 s vs 0.10-0.44 s, the
    same verdicts): use "all" or "shortest" there. `num_substeps` of the result is 1 (the counts vary per segment).
    """
    p = jnp.asarray(paths, jnp.float32)
    if scene is not None:
        arrays, allow = scene_check_inputs(robot, scene, allowed_contacts)
        arrays = arrays.replace(sphere_ids=(), box_ids=(), cyl_ids=())  # one compilation per capacity bucket
        return _check_samples_device(robot, arrays, allow, p, jnp.float32(resolution), voxel_check=False)
    allowed = voxel_allow(robot, voxels, allowed_contacts)
    return _check_samples_device(robot, voxels, allowed, p, jnp.float32(resolution), voxel_check=True,
                                 field=cached_field(voxels))


def check_samples(robot: Robot, paths: np.ndarray, voxels: VoxelSet, scene: Scene | SceneArrays | None = None,
                  allowed_contacts: tuple[tuple[str, str], ...] = (),
                  resolution: float = DEFAULT_RESOLUTION) -> CheckResult:
    """Check (B, T, dof) sampled paths: every waypoint of all B in one batched call, then densely
    the paths whose waypoints are all free.

    Against `scene` with `check_paths_arrays` (exact primitives) when given, else against the voxel
    cubes (`check_paths_voxels`). Pass 1 checks the waypoints of all samples at once (a path with a
    colliding waypoint is invalid whatever its segments do). Pass 2 checks the interior states of the
    surviving paths' segments (`segment_states`: each segment at its own substep count, so that no
    joint moves more than `resolution` between checked states), all survivors' states in a few
    fixed-size calls (`STATE_CALLS`). A survivor too long to verify within the budget of
    (T - 1) x `MAX_SUBSTEPS` states (an L-infinity length over 40 rad at T = 64 and 0.01 rad: no
    trained model produces those, a random one does) is invalid, which bounds the cost of checking
    garbage.

    Returns:
        `CheckResult` of numpy arrays (B, ...); `num_substeps` is the largest per-segment count used.
        For samples rejected in pass 1, `segment_collision`, `min_distance` and `min_scene_distance`
        come from the waypoints alone (the distances are then upper bounds of the dense ones);
        `valid`, `waypoint_collision` and `within_limits` are exact.
    """
    return _check_samples(robot, paths, voxels, scene, allowed_contacts, resolution)[0]


def _check_samples(robot: Robot, paths: np.ndarray, voxels: VoxelSet, scene: Scene | SceneArrays | None = None,
                   allowed_contacts: tuple[tuple[str, str], ...] = (), resolution: float = DEFAULT_RESOLUTION,
                   shortest: bool = False) -> tuple[CheckResult, np.ndarray]:
    """`check_samples`; with `shortest`, pass 2 takes the survivors shortest first, `DENSE_CHUNK` at a
    time, and stops after the first group that holds a free path (returned as the second value: the
    survivors left unchecked)."""
    p = np.asarray(paths, np.float32)
    if scene is not None:
        arrays, allow = scene_check_inputs(robot, scene, allowed_contacts)
        run = lambda x, n: check_paths_arrays(robot, arrays, allow, jnp.asarray(x), n, batch_size=len(x))  # noqa: E731
        states_fn = lambda qs: check_states_arrays(robot, arrays, allow, qs)  # noqa: E731
    else:
        field, allowed = cached_field(voxels), voxel_allow(robot, voxels, allowed_contacts)
        run = lambda x, n: check_paths_voxels(robot, voxels, jnp.asarray(x), n, field, allowed)  # noqa: E731
        states_fn = lambda qs: _voxel_states(robot, voxels, qs, field, allowed)  # noqa: E731
    res = jax.tree.map(np.array, run(p, 1))  # pass 1: waypoints (segments only at their ends)
    keep = np.flatnonzero(res.valid)
    groups = [keep]
    if shortest:  # shortest first: the first group with a free path holds the shortest free path
        keep = keep[np.argsort(path_lengths(p)[keep], kind="stable")]
        groups = [keep[c:c + DENSE_CHUNK] for c in range(0, len(keep), DENSE_CHUNK)]
    unverified = np.zeros(len(p), bool)
    n_max, T = 1, p.shape[1]
    for g, group in enumerate(groups):
        if shortest and g > 0 and np.any(res.valid[keep[:g * DENSE_CHUNK]]):  # a shorter free path is known
            rest = keep[g * DENSE_CHUNK:]
            unverified[rest] = True
            res.valid[rest] = False
            break
        if len(group) == 0:
            continue
        states, seg, n, over = segment_states(p[group], resolution)
        n_max = max(n_max, int(n.max()))
        d_all, d_scene = eval_states(states_fn, states)
        segc = np.zeros(len(group) * (T - 1), bool)
        np.logical_or.at(segc, seg, d_all < 0.0)
        segc = segc.reshape(len(group), T - 1)
        path = seg // (T - 1)
        dmin = np.full(len(group), np.inf, np.float32)
        dsc = np.full(len(group), np.inf, np.float32)
        np.minimum.at(dmin, path, d_all)
        np.minimum.at(dsc, path, d_scene)
        res.segment_collision[group] |= segc
        res.min_distance[group] = np.minimum(res.min_distance[group], dmin)
        res.min_scene_distance[group] = np.minimum(res.min_scene_distance[group], dsc)
        res.valid[group] &= ~segc.any(axis=1) & ~over
    return res.replace(num_substeps=n_max), unverified


