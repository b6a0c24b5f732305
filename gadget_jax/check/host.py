"""`HostChecker`: compiled (numba) validity checks of single states, motions and paths on one CPU core.

The callers check one state or one short motion at a time from Python or C++ (OMPL's validity checker
and motion validator, the expert-data generator, `plan`'s start/goal checks and recovery), where a jitted
JAX call per state costs more in dispatch than the check. The same geometry and rules as `check_paths`
(robot collision spheres vs sphere, box and cylinder obstacles, the self pairs of `Robot.self_pairs`,
allowed contacts, joint limits with a 1e-6 rad tolerance, NaN invalid), tested equal to it and to the
numpy checker `collision.NumpyHostChecker`, which stays the reference implementation.

The obstacles may instead be a `VoxelSet` (sensed geometry): its unmasked voxels are axis-aligned cubes
of edge `voxel_size`, checked with `check_paths_voxels`' exact sphere-vs-cube distance (the same formula,
in float64; tested equal to it). A thousand cubes would cost ~30x a scene's primitives one by one
(~70 us a Panda state), so they are sorted along the Morton curve of their lattice and cut into chunks of
`CUBE_CHUNK` spatial neighbours, and a body's spheres meet a chunk only when their bounding sphere reaches
the chunk's bounding box (~5 us a state at 1,024 voxels, ~2x a scene of primitives; docs/host_checker.md).
A grasp target's voxels that some spheres may touch (`VoxelSet.target` with allowed contacts) are oriented
boxes instead, with the per-sphere thresholds of a scene's allowed contacts.

One state is a serial-chain forward kinematics of the collision spheres from the MuJoCo model's body
tree (`body_pos`, `body_quat`, and for each hinge `jnt_axis`, `jnt_pos`, `qpos0`, as `mj_kinematics`
computes it; tested equal to it to 1e-9 m), then overlap tests in float64 that stop at the first
overlap: obstacle spheres (|c - s|^2 < (r + r_s)^2), boxes and cylinders (behind a bounding-sphere cull,
the squared excess of the centre over the primitive in its frame < r^2, as `NumpyHostChecker._overlaps`),
then the self pairs. A motion is interpolated inside the compiled code, so no Python runs per state.
`scene_distances` gives many states' minimum signed distance to the obstacles (`NumpyHostChecker.distances`'
scene distance, the same allowed contacts; tested equal to 1e-9 m) in one compiled loop.

numba is a pinned dependency. Without it (e.g. a machine that installs only some carried wheels),
`HostChecker` is `NumpyHostChecker` and importing this module warns once (RuntimeWarning): the same
verdicts, 10-50x slower per state. The compiled functions are cached on disk (`cache=True`, beside
this file in `__pycache__`): the first use in a fresh checkout compiles them (see docs/host_checker.md
for the time), later processes load them.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from gadget_jax.check.device import DEFAULT_RESOLUTION
from gadget_jax.check.host_numpy import NumpyHostChecker
from gadget_jax.errors import ConfigurationError
from gadget_jax.perception.voxels import VoxelSet, morton_order
from gadget_jax.robot.arm import Robot
from gadget_jax.scene.primitives import Scene

try:
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None
    warnings.warn("numba is not installed: HostChecker falls back to the numpy checker (same verdicts, 10-50x "
                  "slower per state); install the pinned numba from pyproject.toml", RuntimeWarning, stacklevel=2)

COMPILED = numba is not None
BOUND_SLACK = 1e-9  # m: the bounding-sphere cull skips a primitive only when it is clearly farther than this


def _njit(fn):
    """numba.njit with an on-disk cache (no bounds checks, numpy's error model: no division guards)."""
    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn) if COMPILED else fn


# ---------------------------------------------------------------------------------------------
# Kernels. Everything but the states travels in two flat buffers, fbuf (float64) and ibuf (int64), so that a
# call from Python passes three arrays (numba's dispatch costs ~0.15 us an argument). ibuf starts with a
# header of (start, rows, cols) per block, float blocks first; `_blocks` returns the blocks as 2-D views:
#   lim (dof, 2): [lo - 1e-6, hi + 1e-6]
#   body (nb, 19): body_pos (3), rotation in the parent frame row-major (9), jnt_axis (3), jnt_pos (3), qpos0
#   sph (S, 4): sphere centre in its body, radius (the spheres of a body are contiguous: MuJoCo orders geoms
#     by body)
#   grp (G, 4): a body's spheres' bounding sphere: centre in the body (3), radius (>= |c_s - centre| + r_s)
#   osph (ns, 4): centre, radius; osph_r2 (S, ns): (r + r_s)^2, -1 where allowed
#   obox (nb, 16): centre (3), world-from-box rotation row-major (9), half sizes (3), |half|
#   ocyl (nc, 15): centre (3), rotation (9), radius, half length, sqrt(radius^2 + half^2)
#   obox_r2 (S, nb), ocyl_r2 (S, nc): r^2, -1 where allowed
#   pair_r2 (P, 1): (r_i + r_j)^2 of the self pairs; gpair_r2 (Q, 1): (R_a + R_b + slack)^2 of their groups
#   cube (nv, 6): the voxel cubes of a VoxelSet (axis-aligned), centre (3), half sizes (3), in chunks of spatial
#     neighbours (Morton order); cchunk (K, 6): each chunk's bounding box, centre (3), half sizes (3)
#   cube_r2 (S, 1): r^2 (a voxel some sphere may touch, a grasp target's, is an obox instead)
#   body_i (nb, 2): parent body, qpos address of its hinge (-1: fixed)
#   grp_i (G, 3): body, first sphere, end sphere
#   pair (P, 2): self pairs, sorted by their groups; gpair (Q, 4): group a, group b, first pair, end pair
#   cchunk_i (K, 2): first cube, end cube of each chunk

FLOAT_BLOCKS = ("lim", "body", "sph", "grp", "osph", "osph_r2", "obox", "obox_r2", "ocyl", "ocyl_r2", "pair_r2",
                "gpair_r2", "cube", "cube_r2", "cchunk")
INT_BLOCKS = ("body_i", "grp_i", "pair", "gpair", "cchunk_i")
CUBE_CHUNK = 16  # voxel cubes per chunk: one bounding-box cull skips them all
_NUM_FLOAT = len(FLOAT_BLOCKS)
_HEADER = 3 * (_NUM_FLOAT + len(INT_BLOCKS))


@_njit
def _fb(fbuf, ibuf, k):
    h = 3 * k
    return fbuf[ibuf[h]:ibuf[h] + ibuf[h + 1] * ibuf[h + 2]].reshape((ibuf[h + 1], ibuf[h + 2]))


@_njit
def _ib(ibuf, k):
    h = 3 * (_NUM_FLOAT + k)
    return ibuf[ibuf[h]:ibuf[h] + ibuf[h + 1] * ibuf[h + 2]].reshape((ibuf[h + 1], ibuf[h + 2]))


@_njit
def _blocks(fbuf, ibuf):
    return (_fb(fbuf, ibuf, 0), _fb(fbuf, ibuf, 1), _fb(fbuf, ibuf, 2), _fb(fbuf, ibuf, 3), _fb(fbuf, ibuf, 4),
            _fb(fbuf, ibuf, 5), _fb(fbuf, ibuf, 6), _fb(fbuf, ibuf, 7), _fb(fbuf, ibuf, 8), _fb(fbuf, ibuf, 9),
            _fb(fbuf, ibuf, 10), _fb(fbuf, ibuf, 11), _fb(fbuf, ibuf, 12), _fb(fbuf, ibuf, 13), _fb(fbuf, ibuf, 14),
            _ib(ibuf, 0), _ib(ibuf, 1), _ib(ibuf, 2), _ib(ibuf, 3), _ib(ibuf, 4))


def _pack(floats: dict[str, np.ndarray], ints: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(fbuf, ibuf) buffers of 2-D blocks named as FLOAT_BLOCKS and INT_BLOCKS (see the layout above)."""
    head, f_parts, i_parts = [], [], []
    pos = 0
    for name in FLOAT_BLOCKS:
        a = np.asarray(floats[name], np.float64)
        head += [pos, a.shape[0], a.shape[1]]
        f_parts.append(a.reshape(-1))
        pos += a.size
    pos = _HEADER
    for name in INT_BLOCKS:
        a = np.asarray(ints[name], np.int64)
        head += [pos, a.shape[0], a.shape[1]]
        i_parts.append(a.reshape(-1))
        pos += a.size
    return (np.ascontiguousarray(np.concatenate(f_parts)),
            np.ascontiguousarray(np.concatenate([np.asarray(head, np.int64)] + i_parts)))


@_njit
def _scratch(fbuf, ibuf):
    """Work arrays of one state: sphere centres (S, 3), group centres (G, 3), body poses (nb, 3), (nb, 3, 3)
    (the world body's pose set once), a rotation (3, 3)."""
    nb, num_s, num_g = ibuf[3 * 1 + 1], ibuf[3 * 2 + 1], ibuf[3 * 3 + 1]  # rows of body, sph, grp
    xmat = np.zeros((nb, 3, 3))
    xmat[0, 0, 0] = xmat[0, 1, 1] = xmat[0, 2, 2] = 1.0
    return np.empty((num_s, 3)), np.empty((num_g, 3)), np.zeros((nb, 3)), xmat, np.empty((3, 3))


@_njit
def _kinematics(q, body, body_i, sph, grp, grp_i, c, gc, xpos, xmat, r):
    """Collision-sphere centres c (S, 3) and their bodies' bounding-sphere centres gc (G, 3) for q (dof,):
    MuJoCo's body-tree kinematics (parents come before their children in MuJoCo's body order). xpos
    (nb, 3), xmat (nb, 3, 3) (row 0: the world, identity) and r (3, 3) are scratch."""
    nb = body.shape[0]
    for b in range(1, nb):
        p = body_i[b, 0]
        for i in range(3):
            xpos[b, i] = xpos[p, i] + xmat[p, i, 0] * body[b, 0] + xmat[p, i, 1] * body[b, 1] \
                + xmat[p, i, 2] * body[b, 2]
            for j in range(3):
                r[i, j] = xmat[p, i, 0] * body[b, 3 + j] + xmat[p, i, 1] * body[b, 6 + j] \
                    + xmat[p, i, 2] * body[b, 9 + j]
        adr = body_i[b, 1]
        if adr < 0:
            xmat[b] = r
            continue
        # hinge: rotate about jnt_axis (body frame) through the anchor jnt_pos, by q - qpos0 (Rodrigues)
        x, y, z = body[b, 12], body[b, 13], body[b, 14]
        a = q[adr] - body[b, 18]
        s, co = math.sin(a), math.cos(a)
        t = 1.0 - co
        h00, h01, h02 = t * x * x + co, t * x * y - s * z, t * x * z + s * y
        h10, h11, h12 = t * x * y + s * z, t * y * y + co, t * y * z - s * x
        h20, h21, h22 = t * x * z - s * y, t * y * z + s * x, t * z * z + co
        jx, jy, jz = body[b, 15], body[b, 16], body[b, 17]
        for i in range(3):
            r0, r1, r2 = r[i, 0], r[i, 1], r[i, 2]
            m0 = r0 * h00 + r1 * h10 + r2 * h20
            m1 = r0 * h01 + r1 * h11 + r2 * h21
            m2 = r0 * h02 + r1 * h12 + r2 * h22
            xmat[b, i, 0], xmat[b, i, 1], xmat[b, i, 2] = m0, m1, m2
            # anchor - R_after jnt_pos, with anchor = pos + R_before jnt_pos
            xpos[b, i] += (r0 * jx + r1 * jy + r2 * jz) - (m0 * jx + m1 * jy + m2 * jz)
    for g in range(grp.shape[0]):
        b = grp_i[g, 0]
        for i in range(3):
            gc[g, i] = xpos[b, i] + xmat[b, i, 0] * grp[g, 0] + xmat[b, i, 1] * grp[g, 1] + xmat[b, i, 2] * grp[g, 2]
        for k in range(grp_i[g, 1], grp_i[g, 2]):
            for i in range(3):
                c[k, i] = xpos[b, i] + xmat[b, i, 0] * sph[k, 0] + xmat[b, i, 1] * sph[k, 1] \
                    + xmat[b, i, 2] * sph[k, 2]


@_njit
def _box_excess2(x, y, z, obox, o):
    """|max(|R^T (p - centre)| - half, 0)|^2 of point (x, y, z) for box o: its squared distance to the box."""
    dx, dy, dz = x - obox[o, 0], y - obox[o, 1], z - obox[o, 2]
    e = 0.0
    for i in range(3):  # local_i = (R^T d)_i: column i of R
        v = abs(dx * obox[o, 3 + i] + dy * obox[o, 6 + i] + dz * obox[o, 9 + i]) - obox[o, 12 + i]
        if v > 0.0:
            e += v * v
    return e


@_njit
def _cyl_excess(x, y, z, ocyl, o):
    """(radial, axial) excess (m) of point (x, y, z) over cylinder o: |local_xy| - radius, |local_z| - half."""
    dx, dy, dz = x - ocyl[o, 0], y - ocyl[o, 1], z - ocyl[o, 2]
    lx = dx * ocyl[o, 3] + dy * ocyl[o, 6] + dz * ocyl[o, 9]
    ly = dx * ocyl[o, 4] + dy * ocyl[o, 7] + dz * ocyl[o, 10]
    lz = dx * ocyl[o, 5] + dy * ocyl[o, 8] + dz * ocyl[o, 11]
    return math.sqrt(lx * lx + ly * ly) - ocyl[o, 12], abs(lz) - ocyl[o, 13]


@_njit
def _cyl_excess2(x, y, z, ocyl, o):
    """Squared distance of point (x, y, z) to cylinder o (0 inside): radial and axial excess, clamped."""
    er, ez = _cyl_excess(x, y, z, ocyl, o)
    return (er * er if er > 0.0 else 0.0) + (ez * ez if ez > 0.0 else 0.0)


@_njit
def _aabb_excess2(x, y, z, aabb, o):
    """Squared distance of point (x, y, z) to axis-aligned box o of `aabb` (centre (3), half sizes (3); 0 inside):
    |max(|p - centre| - half, 0)|^2, `check_paths_voxels`' cube distance without its square root."""
    ex, ey, ez = abs(x - aabb[o, 0]) - aabb[o, 3], abs(y - aabb[o, 1]) - aabb[o, 4], abs(z - aabb[o, 2]) - aabb[o, 5]
    return (ex * ex if ex > 0.0 else 0.0) + (ey * ey if ey > 0.0 else 0.0) + (ez * ez if ez > 0.0 else 0.0)


@_njit
def _aabb_sd(x, y, z, aabb, o):
    """Signed distance (m) of point (x, y, z) to axis-aligned box o of `aabb`: |max(e, 0)| + min(max_i e_i, 0),
    e = |p - centre| - half (`check.voxels.sphere_voxel_distances` term for term)."""
    ex, ey, ez = abs(x - aabb[o, 0]) - aabb[o, 3], abs(y - aabb[o, 1]) - aabb[o, 4], abs(z - aabb[o, 2]) - aabb[o, 5]
    out2 = (ex * ex if ex > 0.0 else 0.0) + (ey * ey if ey > 0.0 else 0.0) + (ez * ez if ez > 0.0 else 0.0)
    inside = max(ex, ey, ez)
    return math.sqrt(out2) + (inside if inside < 0.0 else 0.0)


@_njit
def _cubes_overlap(c, gc, x, y, z, rg, s0, s1, cube, cube_r2, cchunk, cchunk_i):
    """True if a sphere s0 .. s1 - 1 of a group (bounding sphere at (x, y, z), radius rg) overlaps a voxel cube:
    a chunk of cubes is skipped when the group's bounding sphere misses the chunk's bounding box (the cubes lie
    in it), a cube when the bounding sphere misses it; a sphere overlaps iff its squared excess < r^2."""
    rg2 = rg * rg
    for k in range(cchunk.shape[0]):
        if _aabb_excess2(x, y, z, cchunk, k) >= rg2:
            continue
        for o in range(cchunk_i[k, 0], cchunk_i[k, 1]):
            if _aabb_excess2(x, y, z, cube, o) >= rg2:
                continue
            for s in range(s0, s1):
                if _aabb_excess2(c[s, 0], c[s, 1], c[s, 2], cube, o) < cube_r2[s, 0]:
                    return True
    return False


@_njit
def _overlap(c, gc, sph, grp, grp_i, osph, osph_r2, obox, obox_r2, ocyl, ocyl_r2, pair, pair_r2, gpair, gpair_r2,
             cube, cube_r2, cchunk, cchunk_i):
    """True if a sphere at centres c (S, 3) overlaps an obstacle it may not touch, or a self pair does.

    A body's spheres are tested against an obstacle only when their bounding sphere (centre gc, radius
    R) comes within BOUND_SLACK of it, the self pairs of two bodies only when their bounding spheres do,
    and a sphere's pairs with another body only when it comes within reach of that body's bounding
    sphere: farther, no sphere of the body can overlap (|c_s - centre| + r_s <= R).
    """
    for g in range(grp.shape[0]):
        x, y, z, rg = gc[g, 0], gc[g, 1], gc[g, 2], grp[g, 3] + BOUND_SLACK
        s0, s1 = grp_i[g, 1], grp_i[g, 2]
        for o in range(osph.shape[0]):
            dx, dy, dz = x - osph[o, 0], y - osph[o, 1], z - osph[o, 2]
            reach = rg + osph[o, 3]
            if dx * dx + dy * dy + dz * dz >= reach * reach:
                continue
            for k in range(s0, s1):  # overlap iff |c - s|^2 < (r + r_s)^2 (-1 where allowed)
                dx, dy, dz = c[k, 0] - osph[o, 0], c[k, 1] - osph[o, 1], c[k, 2] - osph[o, 2]
                if dx * dx + dy * dy + dz * dz < osph_r2[k, o]:
                    return True
        # outside a primitive its signed distance is |max(excess, 0)| - r (inside, negative): a sphere
        # overlaps exactly when the squared clamped excess < r^2 (r > 0; -1 where allowed)
        for o in range(obox.shape[0]):
            if _box_excess2(x, y, z, obox, o) >= rg * rg:
                continue
            for k in range(s0, s1):
                if _box_excess2(c[k, 0], c[k, 1], c[k, 2], obox, o) < obox_r2[k, o]:
                    return True
        for o in range(ocyl.shape[0]):
            if _cyl_excess2(x, y, z, ocyl, o) >= rg * rg:
                continue
            for k in range(s0, s1):
                if _cyl_excess2(c[k, 0], c[k, 1], c[k, 2], ocyl, o) < ocyl_r2[k, o]:
                    return True
        if _cubes_overlap(c, gc, x, y, z, rg, s0, s1, cube, cube_r2, cchunk, cchunk_i):
            return True
    for u in range(gpair.shape[0]):
        a, b = gpair[u, 0], gpair[u, 1]
        dx, dy, dz = gc[a, 0] - gc[b, 0], gc[a, 1] - gc[b, 1], gc[a, 2] - gc[b, 2]
        if dx * dx + dy * dy + dz * dz >= gpair_r2[u, 0]:
            continue
        rb = grp[b, 3] + BOUND_SLACK
        last, near = -1, False
        for p in range(gpair[u, 2], gpair[u, 3]):  # sorted by i: sphere i first against b's bounding sphere
            i, j = pair[p, 0], pair[p, 1]
            if i != last:
                last = i
                dx, dy, dz = c[i, 0] - gc[b, 0], c[i, 1] - gc[b, 1], c[i, 2] - gc[b, 2]
                reach = rb + sph[i, 3]
                near = dx * dx + dy * dy + dz * dz < reach * reach
            if not near:
                continue
            dx, dy, dz = c[i, 0] - c[j, 0], c[i, 1] - c[j, 1], c[i, 2] - c[j, 2]
            if dx * dx + dy * dy + dz * dz < pair_r2[p, 0]:
                return True
    return False


@_njit
def _valid(q, w, lim, body, sph, grp, osph, osph_r2, obox, obox_r2, ocyl, ocyl_r2, pair_r2, gpair_r2,
           cube, cube_r2, cchunk, body_i, grp_i, pair, gpair, cchunk_i):
    """True if q (dof,) is within `lim` (written so that NaN fails) and collision-free; w is `_scratch`."""
    for j in range(q.shape[0]):
        if not (q[j] >= lim[j, 0] and q[j] <= lim[j, 1]):
            return False
    c, gc, xpos, xmat, r = w
    _kinematics(q, body, body_i, sph, grp, grp_i, c, gc, xpos, xmat, r)
    return not _overlap(c, gc, sph, grp, grp_i, osph, osph_r2, obox, obox_r2, ocyl, ocyl_r2, pair, pair_r2, gpair,
                        gpair_r2, cube, cube_r2, cchunk, cchunk_i)


@_njit
def _num_steps(q0, q1, resolution):
    """Segments of the motion q0 -> q1 so that no joint steps more than `resolution` (as motion_states)."""
    step = 0.0
    for j in range(q0.shape[0]):
        d = abs(q1[j] - q0[j])
        if d > step or d != d:  # NaN propagates as in np.max
            step = d
    # a non-finite step (NaN or inf joints) checks the ends only: they are invalid (NaN or out of limits)
    return max(1, math.ceil(step / resolution - 1e-9)) if math.isfinite(step) else 1


@_njit
def _motion(q0, q1, resolution, q, w, lim, body, sph, grp, osph, osph_r2, obox, obox_r2, ocyl, ocyl_r2, pair_r2,
            gpair_r2, cube, cube_r2, cchunk, body_i, grp_i, pair, gpair, cchunk_i):
    """(valid, states checked) for the states q0 + (q1 - q0) i / n, i = 0..n (`motion_states`), from q0,
    stopping at the first invalid one; q (dof,) and w (`_scratch`) are scratch."""
    n = _num_steps(q0, q1, resolution)
    for i in range(n + 1):
        t = i / n
        for j in range(q0.shape[0]):
            q[j] = q0[j] + (q1[j] - q0[j]) * t
        if not _valid(q, w, lim, body, sph, grp, osph, osph_r2, obox, obox_r2, ocyl, ocyl_r2, pair_r2, gpair_r2,
                      cube, cube_r2, cchunk, body_i, grp_i, pair, gpair, cchunk_i):
            return False, i + 1
    return True, n + 1


@_njit
def _box_sd(x, y, z, obox, o):
    """Signed distance (m) of point (x, y, z) to box o: |max(e, 0)| + min(max_i e_i, 0), e = |local| - half."""
    dx, dy, dz = x - obox[o, 0], y - obox[o, 1], z - obox[o, 2]
    out2, inside = 0.0, -np.inf
    for i in range(3):
        v = abs(dx * obox[o, 3 + i] + dy * obox[o, 6 + i] + dz * obox[o, 9 + i]) - obox[o, 12 + i]
        if v > 0.0:
            out2 += v * v
        if v > inside:
            inside = v
    return math.sqrt(out2) + (inside if inside < 0.0 else 0.0)


@_njit
def _cyl_sd(x, y, z, ocyl, o):
    """Signed distance (m) of point (x, y, z) to cylinder o from its radial and axial excess (dr, dz):
    min(max(dr, dz), 0) + |max((dr, dz), 0)|."""
    er, ez = _cyl_excess(x, y, z, ocyl, o)
    m = er if er > ez else ez
    er, ez = max(er, 0.0), max(ez, 0.0)
    return (m if m < 0.0 else 0.0) + math.sqrt(er * er + ez * ez)


SD_SPHERE, SD_BOX, SD_CYLINDER = 0, 1, 2  # `_obstacle_sd`'s kinds


@_njit
def _obstacle_sd(x, y, z, prim, o, kind):
    """Signed distance (m) of point (x, y, z) to obstacle o of `prim` (osph, obox or ocyl, by `kind`)."""
    if kind == SD_BOX:
        return _box_sd(x, y, z, prim, o)
    if kind == SD_CYLINDER:
        return _cyl_sd(x, y, z, prim, o)
    dx, dy, dz = x - prim[o, 0], y - prim[o, 1], z - prim[o, 2]
    return math.sqrt(dx * dx + dy * dy + dz * dz) - prim[o, 3]


@_njit
def _group_distance(best, c, gc, sph, grp, grp_i, g, prim, prim_r2, kind):
    """min(best, signed distance (m) of group g's spheres to the obstacles of `prim` they may not touch).

    The group is skipped for an obstacle when its bounding sphere (centre gc, radius R) is farther than
    `best` by BOUND_SLACK: signed distances are 1-Lipschitz and |c_s - centre| + r_s <= R, so each of its
    spheres is >= sd(centre) - R away and none can be nearer.
    """
    rg = grp[g, 3] + BOUND_SLACK
    for o in range(prim.shape[0]):
        if _obstacle_sd(gc[g, 0], gc[g, 1], gc[g, 2], prim, o, kind) - rg >= best:
            continue
        for k in range(grp_i[g, 1], grp_i[g, 2]):
            if prim_r2[k, o] < 0.0:  # allowed
                continue
            d = _obstacle_sd(c[k, 0], c[k, 1], c[k, 2], prim, o, kind) - sph[k, 3]
            if d < best:
                best = d
    return best


@_njit
def _cubes_distance(best, c, gc, sph, grp, grp_i, g, cube, cchunk, cchunk_i):
    """min(best, signed distance (m) of group g's spheres to the voxel cubes): `_group_distance`'s cull per
    chunk (the signed distance to the chunk's bounding box is a lower bound of its cubes') and per cube."""
    rg = grp[g, 3] + BOUND_SLACK
    x, y, z = gc[g, 0], gc[g, 1], gc[g, 2]
    for k in range(cchunk.shape[0]):
        if _aabb_sd(x, y, z, cchunk, k) - rg >= best:
            continue
        for o in range(cchunk_i[k, 0], cchunk_i[k, 1]):
            if _aabb_sd(x, y, z, cube, o) - rg >= best:
                continue
            for s in range(grp_i[g, 1], grp_i[g, 2]):
                d = _aabb_sd(c[s, 0], c[s, 1], c[s, 2], cube, o) - sph[s, 3]
                if d < best:
                    best = d
    return best


@_njit
def _scene_distance(c, gc, sph, grp, grp_i, osph, osph_r2, obox, obox_r2, ocyl, ocyl_r2, cube, cchunk, cchunk_i):
    """Min signed distance (m) of the spheres at centres c (S, 3) to the obstacles they may not touch
    (`NumpyHostChecker.distances`' scene distance; inf without any): per sphere and obstacle, sd(c) - r, with
    sd = |c - s| - r_s for spheres; pairs whose threshold is -1 (allowed) are skipped."""
    best = np.inf
    for g in range(grp.shape[0]):
        best = _group_distance(best, c, gc, sph, grp, grp_i, g, osph, osph_r2, SD_SPHERE)
        best = _group_distance(best, c, gc, sph, grp, grp_i, g, obox, obox_r2, SD_BOX)
        best = _group_distance(best, c, gc, sph, grp, grp_i, g, ocyl, ocyl_r2, SD_CYLINDER)
        best = _cubes_distance(best, c, gc, sph, grp, grp_i, g, cube, cchunk, cchunk_i)
    return best


# entry points from Python: (states, fbuf, ibuf) and the scratch they allocate (thread-safe, ~0.1 us)


@_njit
def _sphere_centres(q, fbuf, ibuf):
    lim, body, sph, grp, _, _, _, _, _, _, _, _, _, _, _, body_i, grp_i, _, _, _ = _blocks(fbuf, ibuf)
    c, gc, xpos, xmat, r = _scratch(fbuf, ibuf)
    _kinematics(q, body, body_i, sph, grp, grp_i, c, gc, xpos, xmat, r)
    return c


@_njit
def _state_valid(q, fbuf, ibuf):
    return _valid(q, _scratch(fbuf, ibuf), *_blocks(fbuf, ibuf))


@_njit
def _states_valid(qs, fbuf, ibuf):
    b, w = _blocks(fbuf, ibuf), _scratch(fbuf, ibuf)
    out = np.empty(qs.shape[0], np.bool_)
    for k in range(qs.shape[0]):
        out[k] = _valid(qs[k], w, *b)
    return out


@_njit
def _motion_valid(q0, q1, resolution, fbuf, ibuf):
    return _motion(q0, q1, resolution, np.empty(q0.shape[0]), _scratch(fbuf, ibuf), *_blocks(fbuf, ibuf))


@_njit
def _path_valid(path, resolution, fbuf, ibuf):
    """(valid, states checked) for a (T, dof) path, T >= 2: each segment as `_motion`, in order."""
    b, w, q = _blocks(fbuf, ibuf), _scratch(fbuf, ibuf), np.empty(path.shape[1])
    total = 0
    for k in range(path.shape[0] - 1):
        ok, n = _motion(path[k], path[k + 1], resolution, q, w, *b)
        total += n
        if not ok:
            return False, total
    return True, total


@_njit
def _states_scene_distance(qs, fbuf, ibuf):
    """(n,) `_scene_distance` of states qs (n, dof), limits not checked."""
    (_, body, sph, grp, osph, osph_r2, obox, obox_r2, ocyl, ocyl_r2, _, _, cube, _, cchunk, body_i, grp_i, _, _,
     cchunk_i) = _blocks(fbuf, ibuf)
    c, gc, xpos, xmat, r = _scratch(fbuf, ibuf)
    out = np.empty(qs.shape[0])
    for k in range(qs.shape[0]):
        _kinematics(qs[k], body, body_i, sph, grp, grp_i, c, gc, xpos, xmat, r)
        out[k] = _scene_distance(c, gc, sph, grp, grp_i, osph, osph_r2, obox, obox_r2, ocyl, ocyl_r2, cube, cchunk,
                                 cchunk_i)
    return out


# ---------------------------------------------------------------------------------------------
# The checker


class HostChecker(NumpyHostChecker):
    """Validity of single states, motions and paths with compiled kinematics and overlap tests.

    The API of `NumpyHostChecker`, whose obstacle arrays and allow masks it packs for the compiled code
    and whose numpy `distances` it keeps (on the compiled sphere centres): the same verdicts, tested
    equal to it and to `check_paths`. The checks are thread-safe (no shared scratch; `num_checks` is a
    plain counter). Where numba is missing this name is `NumpyHostChecker` itself (module docstring).

    Args:
        robot: the arm; scene: its obstacles, a `Scene` or a `VoxelSet` (its voxel cubes, module docstring).
        allowed_contacts: (robot body, obstacle name) pairs that may touch; with a `VoxelSet`, (robot body,
            "target") pairs for its target voxels (`check.voxels.voxel_allow`).
        resolution: max joint step between checked states of a motion, rad.

    Raises:
        ConfigurationError: resolution <= 0, an allowed contact naming an unknown body or obstacle (with a
            `VoxelSet`: anything but "target", or a set without target voxels).
        SceneError: a malformed `VoxelSet`.
    """

    def __init__(self, robot: Robot, scene: Scene | VoxelSet, allowed_contacts: tuple[tuple[str, str], ...] = (),
                 resolution: float = DEFAULT_RESOLUTION):
        if not (resolution > 0):
            raise ConfigurationError(f"resolution must be > 0 rad, got {resolution}")
        super().__init__(robot, scene, allowed_contacts, resolution)
        self._dof = robot.dof
        self._fbuf, self._ibuf = _pack(*_robot_blocks(robot, self))

    def _q(self, q, what: str = "q") -> np.ndarray:
        q = np.ascontiguousarray(q, np.float64)
        if q.shape != (self._dof,):
            raise ConfigurationError(f"{what}: expected shape ({self._dof},), got {q.shape}")
        return q

    def sphere_centres(self, q) -> np.ndarray:
        """Collision-sphere centres (S, 3) m for q (dof,): MuJoCo's kinematics, compiled."""
        return _sphere_centres(self._q(q), self._fbuf, self._ibuf)

    def is_valid(self, q) -> bool:
        """True if q (dof,) is within limits and collision-free (the verdict of `check_paths`)."""
        q = self._q(q)
        self.num_checks += 1
        return _state_valid(q, self._fbuf, self._ibuf)

    def states_valid(self, qs) -> np.ndarray:
        """(n,) bool for states qs (n, dof) (or (dof,)): `is_valid` of each, in one compiled loop."""
        qs = np.ascontiguousarray(qs, np.float64)
        if qs.ndim not in (1, 2) or qs.shape[-1] != self._dof:
            raise ConfigurationError(f"qs: expected shape (n, {self._dof}), got {qs.shape}")
        qs = qs.reshape(-1, self._dof)
        self.num_checks += len(qs)
        return _states_valid(qs, self._fbuf, self._ibuf)

    def scene_distances(self, qs) -> np.ndarray:
        """(n,) min scene distance (m) of states qs (n, dof) (or (dof,)): `distances(q)[0]` of each (the
        same allowed contacts; limits not checked), in one compiled loop."""
        qs = np.ascontiguousarray(qs, np.float64)
        if qs.ndim not in (1, 2) or qs.shape[-1] != self._dof:
            raise ConfigurationError(f"qs: expected shape (n, {self._dof}), got {qs.shape}")
        return _states_scene_distance(qs.reshape(-1, self._dof), self._fbuf, self._ibuf)

    def motion_valid(self, q0, q1) -> bool:
        """True if every state of `motion_states(q0, q1)` is valid: checked from q0 in one compiled loop
        that stops at the first invalid state (`num_checks` counts the states it checked)."""
        ok, n = _motion_valid(self._q(q0, "q0"), self._q(q1, "q1"), self.resolution, self._fbuf, self._ibuf)
        self.num_checks += n
        return ok

    def path_valid(self, path) -> bool:
        """True if every waypoint and every segment of a (T, dof) path is valid at `resolution`."""
        p = np.ascontiguousarray(path, np.float64)
        if p.ndim != 2 or p.shape[1] != self._dof or len(p) == 0:
            raise ConfigurationError(f"path: expected shape (T, {self._dof}) with T >= 1, got {p.shape}")
        if len(p) == 1:
            return self.is_valid(p[0])
        ok, n = _path_valid(p, self.resolution, self._fbuf, self._ibuf)
        self.num_checks += n
        return ok


def _robot_blocks(robot: Robot, ref: NumpyHostChecker) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The float and int blocks of the kernels' layout (see FLOAT_BLOCKS) from the robot's MuJoCo model
    and the numpy checker's obstacle arrays and thresholds."""
    m = robot.mj_model
    nb, num_s = m.nbody, robot.num_spheres
    body = np.zeros((nb, 19))
    body_i = np.full((nb, 2), -1, np.int64)
    body[:, :3] = m.body_pos
    body[:, 3:12] = _quat_mats(m.body_quat).reshape(nb, 9)
    body_i[:, 0] = m.body_parentid
    joint = np.asarray(robot.body_joint)
    moving = np.flatnonzero(joint >= 0)
    j = joint[moving]
    adr = m.jnt_qposadr[j]
    body[moving, 12:15], body[moving, 15:18], body[moving, 18] = m.jnt_axis[j], m.jnt_pos[j], m.qpos0[adr]
    body_i[moving, 1] = adr
    if np.any(body_i[1:, 0] >= np.arange(1, nb)):
        raise ConfigurationError(f"{robot.name}: a body comes before its parent (MuJoCo orders parents first)")
    sph = np.concatenate([m.geom_pos[list(robot.sphere_geom_ids)], ref.radii[:, None]], axis=1).astype(np.float64)
    sphere_body = np.asarray(robot.sphere_body)
    starts = np.flatnonzero(np.r_[True, sphere_body[1:] != sphere_body[:-1]])
    ends = np.r_[starts[1:], num_s]
    if len(np.unique(sphere_body)) != len(starts):
        raise ConfigurationError(f"{robot.name}: the collision spheres of a body are not contiguous")
    grp_i = np.stack([sphere_body[starts], starts, ends], axis=1)
    group_of = np.repeat(np.arange(len(starts)), ends - starts)
    centre = np.add.reduceat(sph[:, :3], starts, axis=0) / (ends - starts)[:, None]
    reach = np.linalg.norm(sph[:, :3] - centre[group_of], axis=1) + ref.radii
    grp = np.concatenate([centre, np.maximum.reduceat(reach, starts)[:, None]], axis=1)
    # self pairs sorted by their groups; one cull test per pair of groups
    pair = np.stack([ref.pair_i, ref.pair_j], axis=1).reshape(-1, 2).astype(np.int64)
    ga, gb = group_of[pair[:, 0]], group_of[pair[:, 1]]
    order = np.lexsort((gb, ga))
    pair, ga, gb = pair[order], ga[order], gb[order]
    new = np.flatnonzero(np.r_[True, (ga[1:] != ga[:-1]) | (gb[1:] != gb[:-1])]) if len(pair) else np.zeros(0, int)
    gpair = np.stack([ga[new], gb[new], new, np.r_[new[1:], len(pair)]], axis=1).reshape(-1, 4)
    gpair_r2 = ((grp[gpair[:, 0], 3] + grp[gpair[:, 1], 3] + BOUND_SLACK) ** 2).reshape(-1, 1)
    pair_r2 = ((ref.radii[pair[:, 0]] + ref.radii[pair[:, 1]]) ** 2).reshape(-1, 1)
    pos, rot, half = ref._box
    box_r2 = ref._box_r2
    voxels = isinstance(ref.scene, VoxelSet)
    # voxel cubes go to the cube kernels; those some sphere may touch (a grasp target's), with their per-sphere
    # thresholds, to the oriented boxes' (the same distance for an identity rotation)
    boxed = np.any(box_r2 < 0.0, axis=0) if voxels else np.ones(len(pos), bool)
    cube, cchunk, cchunk_i = _cube_chunks(pos[~boxed], half[~boxed, 0], ref.scene.voxel_size if voxels else 1.0,
                                          voxels)
    pos, rot, half, box_r2 = pos[boxed], rot[boxed], half[boxed], box_r2[:, boxed]
    obox = np.concatenate([pos, rot.reshape(-1, 9), half, np.linalg.norm(half, axis=1, keepdims=True)], axis=1)
    pos, rot, size = ref._cyl
    ocyl = np.concatenate([pos, rot.reshape(-1, 9), size[:, :2], np.linalg.norm(size[:, :2], axis=1, keepdims=True)],
                          axis=1)
    floats = {"lim": np.stack([ref._lo, ref._hi], axis=1), "body": body, "sph": sph, "grp": grp,
              "osph": ref._sph.reshape(-1, 4), "osph_r2": ref._sph_r2.reshape(num_s, -1),
              "obox": obox.reshape(-1, 16), "obox_r2": box_r2.reshape(num_s, -1),
              "ocyl": ocyl.reshape(-1, 15), "ocyl_r2": ref._cyl_r2.reshape(num_s, -1),
              "pair_r2": pair_r2, "gpair_r2": gpair_r2, "cube": cube, "cube_r2": (ref.radii ** 2).reshape(-1, 1),
              "cchunk": cchunk}
    return floats, {"body_i": body_i, "grp_i": grp_i, "pair": pair, "gpair": gpair, "cchunk_i": cchunk_i}


def _cube_chunks(pos: np.ndarray, half: np.ndarray, voxel_size: float, use: bool
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cube blocks (cube (nv, 6), cchunk (K, 6), cchunk_i (K, 2)) of axis-aligned cubes at `pos` (nv, 3) with
    half edges `half` (nv,): sorted along the Morton curve of their lattice (`voxel_size`), cut into runs of
    `CUBE_CHUNK`, each run's bounding box grown by 1e-12 m (float64 rounding of its centre and half sizes).
    Empty blocks unless `use`."""
    if not use or len(pos) == 0:
        return np.zeros((0, 6)), np.zeros((0, 6)), np.zeros((0, 2), np.int64)
    lattice = np.round((pos - pos.min(axis=0)) / voxel_size).astype(np.int64)
    order = morton_order(lattice)
    pos, half = pos[order], half[order]
    cube = np.concatenate([pos, np.repeat(half[:, None], 3, axis=1)], axis=1)
    starts = np.arange(0, len(pos), CUBE_CHUNK)
    ends = np.minimum(starts + CUBE_CHUNK, len(pos))
    lo = np.minimum.reduceat(pos - half[:, None], starts, axis=0)
    hi = np.maximum.reduceat(pos + half[:, None], starts, axis=0)
    cchunk = np.concatenate([0.5 * (lo + hi), 0.5 * (hi - lo) + 1e-12], axis=1)
    return cube, cchunk, np.stack([starts, ends], axis=1).astype(np.int64)


def _quat_mats(q: np.ndarray) -> np.ndarray:
    """(n, 4) quaternions [w, x, y, z] (normalised here, as MuJoCo does) -> (n, 3, 3) rotation matrices."""
    q = np.asarray(q, np.float64)
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


if not COMPILED:  # pragma: no cover - see the module docstring
    HostChecker = NumpyHostChecker  # type: ignore[misc]  # noqa: F811
