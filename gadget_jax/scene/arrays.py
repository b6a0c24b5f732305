"""A `Scene` as padded JAX arrays (`SceneArrays`): the one place that turns a scene into arrays.
"""

from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gadget_jax.errors import SceneError
from gadget_jax.scene.primitives import OBSTACLE_TYPES, Scene

# ---------------------------------------------------------------------------------------------
# Padded JAX arrays


@struct.dataclass
class SceneArrays:
    """Obstacles as fixed-size padded arrays (a pytree). Masked-out slots hold harmless far-away
    dummies so every distance stays finite; consumers mask them with `jnp.where`."""

    spheres: jax.Array  # (Ns, 4) [x, y, z, r]
    sphere_mask: jax.Array  # (Ns,) bool
    boxes_pos: jax.Array  # (Nb, 3)
    boxes_rot: jax.Array  # (Nb, 3, 3) world-from-box
    boxes_half: jax.Array  # (Nb, 3)
    box_mask: jax.Array  # (Nb,) bool
    cyl_pos: jax.Array  # (Nc, 3)
    cyl_rot: jax.Array  # (Nc, 3, 3) world-from-cylinder (axis = column 2)
    cyl_size: jax.Array  # (Nc, 2) [radius, half_length]
    cyl_mask: jax.Array  # (Nc,) bool
    # obstacle index (into Scene.obstacles) of every slot, -1 for padding: static, for reporting
    sphere_ids: tuple[int, ...] = struct.field(pytree_node=False, default=())
    box_ids: tuple[int, ...] = struct.field(pytree_node=False, default=())
    cyl_ids: tuple[int, ...] = struct.field(pytree_node=False, default=())


_FAR = 1.0e3  # m, where padding slots live


def _bucket(n: int, minimum: int) -> int:
    """Round a count up to a power of two (>= minimum) so that similar scenes share one compile."""
    cap = minimum
    while cap < n:
        cap *= 2
    return cap


def quat_to_mat_np(q) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


# (spheres, boxes, cylinders) slots every ordinary scene pads to: all test and validation scenes of the eight
# families fit (most filled: 16 spheres, 23 boxes, 40 cylinders, over their first 1,000 test problems), so they
# share one compilation of every check. The checks skip empty slot chunks on a CPU
# (`check.device.sphere_scene_distances`), so the padding costs little there.
STANDARD_CAPACITY = (16, 32, 64)

# The (spheres, boxes, cylinders) layouts of `plan`'s device call, smallest first: a Scene takes the first that
# holds it (`device_capacity`). Accelerators run the obstacle pass dense over every slot, so the check, the
# shortcut and the certificate cost in proportion to the slots: (16, 16, 16) holds 89 % of the nine families' test
# scenes, and with it `device_plan` took 3.28 s against 4.32 s at `STANDARD_CAPACITY` with that dense pass on a
# 2-core CPU (median of 8 validation problems, the same verdicts; `experiments.bench.slot_layouts --dense`,
# results/bench/slot_layouts_cpu_dense.json), at one more compilation per layout in `warmup`. One layout until a
# GPU run decides (`bench.plan --compact-slots`).
DEVICE_CAPACITIES: tuple[tuple[int, int, int], ...] = (STANDARD_CAPACITY,)
COMPACT_CAPACITIES: tuple[tuple[int, int, int], ...] = ((16, 16, 16), STANDARD_CAPACITY)
# Layouts fitted to the families' scenes, cheapest first, for the A/B of `bench.plan --slot-layouts tight` (not the
# library's default): the validation scenes fill 20.8 slot-costs at the mean (a box or cylinder slot counted twice
# a sphere's), and these give them 41 against 85 for `COMPACT_CAPACITIES` and 208 for the standard layout (the 400
# validation problems: 50 take (16, 0, 0), 197 (4, 8, 4), 111 (0, 16, 8), 25 (0, 16, 16), 17 the standard; an
# ad-hoc count over `_type_counts`, docs/results.md "Where the batched call's GPU time goes"). A type with 0 slots
# is skipped by every check (`check.device.sphere_scene_distances`).
TIGHT_CAPACITIES: tuple[tuple[int, int, int], ...] = ((16, 0, 0), (4, 8, 4), (0, 16, 8), (0, 16, 16), STANDARD_CAPACITY)


def _type_counts(scene: Scene) -> list[int]:
    """The scene's obstacle count of each type, in `OBSTACLE_TYPES` order."""
    return [sum(1 for o in scene.obstacles if o.type == k) for k in OBSTACLE_TYPES]


def default_capacity(scene: Scene) -> tuple[int, int, int]:
    """`scene_arrays`' default (spheres, boxes, cylinders) slots: `STANDARD_CAPACITY`, or for a type with more
    obstacles than that, its count rounded up to a power of two (so larger scenes share buckets too)."""
    return tuple(max(std, _bucket(c, std)) for c, std in zip(_type_counts(scene), STANDARD_CAPACITY, strict=True))


def device_capacity(scene: Scene, capacities: tuple[tuple[int, int, int], ...] | None = None) -> tuple[int, int, int]:
    """The first of `capacities` (default `DEVICE_CAPACITIES`) that holds the scene's obstacles of each type, else
    `default_capacity`."""
    counts = _type_counts(scene)
    for cap in DEVICE_CAPACITIES if capacities is None else capacities:
        if all(c <= k for c, k in zip(counts, cap, strict=True)):
            return tuple(cap)
    return default_capacity(scene)


def scene_arrays(scene: Scene, capacity: tuple[int, int, int] | None = None, *, host: bool = False) -> SceneArrays:
    """Pack a scene into `SceneArrays`.

    Args:
        scene: the scene.
        capacity: (spheres, boxes, cylinders) slots; default `default_capacity` (`STANDARD_CAPACITY`, or
            a larger power of two), so jitted consumers compile once for all ordinary scenes.
        host: numpy arrays (the same float32 values) instead of JAX arrays, for host-side consumers
            (`collision.HostChecker`): no transfer to the device and back.

    Raises:
        SceneError: the scene has more obstacles of a type than `capacity` allows.
    """
    groups = {k: [(i, o) for i, o in enumerate(scene.obstacles) if o.type == k] for k in OBSTACLE_TYPES}
    if capacity is None:
        capacity = default_capacity(scene)
    if (not isinstance(capacity, tuple | list) or len(capacity) != 3
            or not all(isinstance(c, numbers.Integral) and not isinstance(c, bool) and c >= 0 for c in capacity)):
        raise SceneError(f"capacity must be 3 non-negative ints (spheres, boxes, cylinders), got {capacity!r}")
    capacity = tuple(int(c) for c in capacity)
    for k, cap in zip(OBSTACLE_TYPES, capacity, strict=True):
        if len(groups[k]) > cap:
            raise SceneError(f"too many {k} obstacles: {len(groups[k])} > capacity {cap}")
    ns, nb, nc = capacity
    spheres = np.tile(np.array([_FAR, _FAR, _FAR, 1e-3]), (ns, 1))
    smask = np.zeros(ns, bool)
    for s, (_, o) in enumerate(groups["sphere"]):
        spheres[s] = [*o.position, o.radius]
        smask[s] = True
    bpos = np.full((nb, 3), _FAR)
    brot = np.tile(np.eye(3), (nb, 1, 1))
    bhalf = np.full((nb, 3), 1e-3)
    bmask = np.zeros(nb, bool)
    for s, (_, o) in enumerate(groups["box"]):
        bpos[s], brot[s], bhalf[s], bmask[s] = o.position, quat_to_mat_np(o.quaternion), o.half_extents, True
    cpos = np.full((nc, 3), _FAR)
    crot = np.tile(np.eye(3), (nc, 1, 1))
    csize = np.full((nc, 2), 1e-3)
    cmask = np.zeros(nc, bool)
    for s, (_, o) in enumerate(groups["cylinder"]):
        cpos[s], crot[s], csize[s], cmask[s] = o.position, quat_to_mat_np(o.quaternion), (o.radius, o.half_length), True

    def ids(k, cap):
        got = [i for i, _ in groups[k]]
        return tuple(got + [-1] * (cap - len(got)))

    xp = np if host else jnp
    f32 = lambda a: xp.asarray(a, xp.float32)  # noqa: E731
    return SceneArrays(
        spheres=f32(spheres), sphere_mask=xp.asarray(smask),
        boxes_pos=f32(bpos), boxes_rot=f32(brot), boxes_half=f32(bhalf), box_mask=xp.asarray(bmask),
        cyl_pos=f32(cpos), cyl_rot=f32(crot), cyl_size=f32(csize), cyl_mask=xp.asarray(cmask),
        sphere_ids=ids("sphere", ns), box_ids=ids("box", nb), cyl_ids=ids("cylinder", nc),
    )

