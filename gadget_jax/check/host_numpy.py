"""`NumpyHostChecker`: single states and short motions checked with MuJoCo's C kinematics and numpy.

The reference implementation of the compiled `gadget_jax.check.host.HostChecker` (same API and
verdicts, tested equal) and its fallback where numba is missing. The obstacles are a `Scene` (exact
primitives) or a `VoxelSet` (sensed geometry: each unmasked voxel an axis-aligned cube of edge
`voxel_size`, held as a box, so the checks are `check_paths_voxels`' exact sphere-vs-cube distances; its target
voxels skipped for the spheres of the bodies ``allowed_contacts`` pairs with "target", `check.voxels.voxel_allow`).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from gadget_jax.check.certify import certify_path
from gadget_jax.check.device import DEFAULT_RESOLUTION, allow_mask
from gadget_jax.check.voxels import voxel_allow
from gadget_jax.perception.voxels import VoxelSet, check_voxel_set
from gadget_jax.robot.arm import Robot
from gadget_jax.scene.arrays import scene_arrays
from gadget_jax.scene.primitives import Scene

# ---------------------------------------------------------------------------------------------
# Host-side checker for sampling-based planners


Primitives = tuple[np.ndarray, np.ndarray, np.ndarray]  # (positions (n, 3), rotations (n, 3, 3), sizes (n, k))


def obstacle_arrays(robot: Robot, obstacles: Scene | VoxelSet, allowed_contacts: tuple[tuple[str, str], ...] = ()
                    ) -> tuple[np.ndarray, np.ndarray, Primitives, np.ndarray, Primitives, np.ndarray]:
    """The host checkers' obstacles, float64: (spheres (ns, 4), their keep mask (S, ns), boxes, (S, nb),
    cylinders, (S, nc)); a keep mask is False where the robot sphere may touch the obstacle.

    A `VoxelSet` gives boxes only: one per unmasked voxel, centred at its point (float32, exact in float64),
    identity rotation, half extents `voxel_size / 2`, so the box distance |max(|c - p| - h, 0)| +
    min(max_i(|c - p|_i - h), 0) is `check.voxels.sphere_voxel_distances`' formula term for term. With allowed
    contacts (robot body, "target"), the keep mask is False for those bodies' spheres and the target's voxels.

    Raises:
        ConfigurationError: a bad allowed contact (with a `VoxelSet`: not (robot body, "target"), or no target).
        SceneError: a malformed `VoxelSet` (`check_voxel_set`).
    """
    num_s = robot.num_spheres
    if isinstance(obstacles, VoxelSet):
        check_voxel_set(obstacles, "voxels")
        allowed = voxel_allow(robot, obstacles, allowed_contacts)
        real = np.asarray(obstacles.mask)
        pos = np.asarray(obstacles.points, np.float64)[real]
        n = len(pos)
        boxes = (pos, np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), np.full((n, 3), 0.5 * obstacles.voxel_size))
        none = (np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 2)))
        keep = np.ones((num_s, n), bool)
        if allowed is not None:
            keep &= ~(allowed[:, None] & np.asarray(obstacles.target)[real][None, :])
        return (np.zeros((0, 4)), np.ones((num_s, 0), bool), boxes, keep, none, np.ones((num_s, 0), bool))
    a = scene_arrays(obstacles, host=True)
    allow = allow_mask(robot, obstacles, a, allowed_contacts, host=True)
    f64 = lambda x, m: x[m].astype(np.float64)  # noqa: E731
    return (f64(a.spheres, a.sphere_mask), ~allow.spheres[:, a.sphere_mask],
            (f64(a.boxes_pos, a.box_mask), f64(a.boxes_rot, a.box_mask), f64(a.boxes_half, a.box_mask)),
            ~allow.boxes[:, a.box_mask],
            (f64(a.cyl_pos, a.cyl_mask), f64(a.cyl_rot, a.cyl_mask), f64(a.cyl_size, a.cyl_mask)),
            ~allow.cylinders[:, a.cyl_mask])


MOTION_CHUNK = 16  # states per vectorised pass of NumpyHostChecker.motion_valid


class NumpyHostChecker:
    """Collision checks of single states and short motions with MuJoCo's C kinematics and numpy.

    The same geometry and rules as `check_paths` (tested equal). The reference implementation of the
    compiled `HostChecker` (same API and verdicts, tested equal, 10-50x faster per state) and its
    fallback where numba is missing. Not thread-safe (one `MjData`).

    Args:
        robot: the arm; scene: its obstacles, a `Scene` or a `VoxelSet` (`obstacle_arrays`).
        allowed_contacts: (robot body, obstacle name) pairs that may touch; with a `VoxelSet`, (robot body,
            "target") pairs for its target voxels.
        resolution: max joint step between checked states of a motion, rad.
    """

    def __init__(self, robot: Robot, scene: Scene | VoxelSet, allowed_contacts: tuple[tuple[str, str], ...] = (),
                 resolution: float = DEFAULT_RESOLUTION):
        self.robot = robot
        self.scene = scene
        self.allowed_contacts = tuple(allowed_contacts)
        self._certificates: dict[bytes, object] = {}
        self.model = robot.mj_model
        self.data = mujoco.MjData(self.model)
        self.resolution = resolution
        self.geom_ids = np.asarray(robot.sphere_geom_ids)
        self.radii = np.asarray(robot.sphere_radius, np.float64)
        self.pair_i, self.pair_j = np.asarray(robot.self_pairs).T
        self.pair_r = self.radii[self.pair_i] + self.radii[self.pair_j]
        self.lim = np.asarray(robot.q_limits, np.float64)
        self.num_checks = 0
        (self._sph, self._sph_keep, self._box, self._box_keep, self._cyl,
         self._cyl_keep) = obstacle_arrays(robot, scene, self.allowed_contacts)
        # every primitive frame in one matmul: local_b = (c - p_b) R_b = c R_b - p_b R_b, with the R_b side
        # by side (3, 3 nb) and the offsets p_b R_b flattened (3 nb,)
        self._box_frames = self._frames(*self._box[:2])
        self._cyl_frames = self._frames(*self._cyl[:2])
        # squared overlap thresholds (see _overlaps); allowed pairs get -1 so that they never count
        self._box_r2 = np.where(self._box_keep, self.radii[:, None] ** 2, -1.0)
        self._cyl_r2 = np.where(self._cyl_keep, self.radii[:, None] ** 2, -1.0)
        # (S, S) self thresholds: (r_i + r_j)^2 on checked pairs, -1 elsewhere
        self._self_r2 = np.full((robot.num_spheres, robot.num_spheres), -1.0)
        self._self_r2[self.pair_i, self.pair_j] = self.pair_r**2
        self._lo, self._hi = self.lim[:, 0] - 1e-6, self.lim[:, 1] + 1e-6
        self._sph_r2 = np.where(self._sph_keep, (self._sph[None, :, 3] + self.radii[:, None]) ** 2, -1.0)
        self._sph_c = np.ascontiguousarray(self._sph[:, :3])
        self._sph_sq = np.einsum("ij,ij->i", self._sph_c, self._sph_c)

    def sphere_centres(self, q) -> np.ndarray:
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.geom_xpos[self.geom_ids]

    def distances(self, q) -> tuple[float, float]:
        """(min scene distance, min self distance) for one state, m."""
        c = self.sphere_centres(q)
        d = np.inf
        if len(self._sph):
            ds = np.linalg.norm(c[:, None] - self._sph[None, :, :3], axis=-1) - self._sph[None, :, 3] - self.radii[:, None]
            d = min(d, np.min(np.where(self._sph_keep, ds, np.inf)))
        dself = np.inf
        if len(self.pair_i):
            dself = float(np.min(np.linalg.norm(c[self.pair_i] - c[self.pair_j], axis=-1) - self.pair_r))
        return min(d, self._primitive_distance(c)), dself

    def scene_distances(self, qs) -> np.ndarray:
        """(n,) min scene distance (m) of states qs (n, dof): `distances(q)[0]` of each (the compiled
        `HostChecker` computes them in one loop)."""
        qs = np.asarray(qs, np.float64).reshape(-1, self.robot.dof)
        return np.array([self.distances(q)[0] for q in qs], np.float64)

    @staticmethod
    def _frames(pos: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R side by side (3, 3 n), offsets p_b R_b (3 n,)) of n primitive frames (world-from-primitive)."""
        return (np.ascontiguousarray(rot.transpose(1, 0, 2).reshape(3, -1)),
                np.einsum("bj,bji->bi", pos, rot).reshape(-1))

    def _local(self, c: np.ndarray, frames: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """Sphere centres c (..., S, 3) in every primitive's frame: (..., S, n, 3)."""
        r, off = frames
        return (c @ r - off).reshape(*c.shape[:-1], -1, 3)

    def _box_excess(self, c: np.ndarray) -> np.ndarray:
        """|local| - half of sphere centres c (..., S, 3) in every box's frame: (..., S, nb, 3)."""
        return np.abs(self._local(c, self._box_frames)) - self._box[2]

    def _cyl_excess(self, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(radial, axial) excess of sphere centres c (..., S, 3) over every cylinder: two (..., S, nc)."""
        local = self._local(c, self._cyl_frames)
        size = self._cyl[2]
        return (np.sqrt(np.square(local[..., 0]) + np.square(local[..., 1])) - size[:, 0],
                np.abs(local[..., 2]) - size[:, 1])

    def _primitive_distance(self, c: np.ndarray) -> float:
        """Min signed distance of sphere centres c (S, 3) to the boxes and cylinders."""
        d = np.inf
        if len(self._box[0]):
            qv = self._box_excess(c)
            ds = (np.sqrt(np.square(np.maximum(qv, 0.0)).sum(-1)) + np.minimum(qv.max(-1), 0.0)
                  - self.radii[:, None])
            d = min(d, np.min(np.where(self._box_keep, ds, np.inf)))
        if len(self._cyl[0]):
            dr, dz = self._cyl_excess(c)
            ds = (np.minimum(np.maximum(dr, dz), 0.0)
                  + np.sqrt(np.square(np.maximum(dr, 0.0)) + np.square(np.maximum(dz, 0.0))) - self.radii[:, None])
            d = min(d, np.min(np.where(self._cyl_keep, ds, np.inf)))
        return float(d)

    def _overlaps(self, c: np.ndarray) -> np.ndarray:
        """(n,) True where the spheres at centres c (n, S, 3) overlap an obstacle they may not touch or
        a self pair. Squared-distance tests (no square roots but the cylinders' radial one); float64
        keeps the cancellation error of |a|^2 + |b|^2 - 2 a.b at ~1e-16 m^2."""
        bad = np.zeros(len(c), bool)
        sq = np.einsum("nij,nij->ni", c, c)
        if len(self._sph):  # overlap iff |c - s|^2 < (r + r_s)^2
            d2 = sq[:, :, None] + self._sph_sq - 2.0 * (c @ self._sph_c.T)
            bad |= (d2 < self._sph_r2).any(axis=(1, 2))
        if len(self.pair_i):  # the full (S, S) matrix: one matmul beats gathering the pairs
            d2 = sq[:, :, None] + sq[:, None, :] - 2.0 * (c @ c.transpose(0, 2, 1))
            bad |= (d2 < self._self_r2).any(axis=(1, 2))
        # outside a primitive its signed distance is |max(q, 0)| - r (inside it is negative), so a sphere
        # overlaps exactly when |max(q, 0)|^2 < r^2 (r > 0); _box_r2 / _cyl_r2 hold -1 where allowed
        if len(self._box[0]):
            qv = np.maximum(self._box_excess(c), 0.0)
            bad |= (np.einsum("nsbi,nsbi->nsb", qv, qv) < self._box_r2).any(axis=(1, 2))
        if len(self._cyl[0]):
            dr, dz = (np.maximum(e, 0.0) for e in self._cyl_excess(c))
            bad |= (dr * dr + dz * dz < self._cyl_r2).any(axis=(1, 2))
        return bad

    def states_valid(self, qs) -> np.ndarray:
        """(n,) bool for states qs (n, dof): within limits and collision-free (`is_valid` of each, in
        one vectorised pass after MuJoCo's kinematics of each state)."""
        qs = np.asarray(qs, np.float64).reshape(-1, self.robot.dof)
        self.num_checks += len(qs)
        ok = ((qs >= self._lo) & (qs <= self._hi)).all(axis=1)
        if not ok.any():
            return ok
        c = np.zeros((len(qs), len(self.geom_ids), 3))  # out-of-limit states keep zeros: invalid anyway
        for k, q in enumerate(qs):
            if ok[k]:
                c[k] = self.sphere_centres(q)
        return ok & ~self._overlaps(c)

    def is_valid(self, q) -> bool:
        """True if q is within limits and collision-free (same verdict as `check_paths`): `states_valid`
        of one state, without its batching (OMPL's state sampler calls this once per sample)."""
        self.num_checks += 1
        q = np.asarray(q, np.float64)
        if not ((q >= self._lo) & (q <= self._hi)).all():  # written so that NaN fails, as in states_valid
            return False
        return not self._overlaps(self.sphere_centres(q)[None])[0]

    def motion_states(self, q0, q1) -> np.ndarray:
        """The states `motion_valid` checks on the straight segment q0 -> q1: (n + 1, dof), endpoints
        included, no joint stepping more than `resolution`."""
        q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
        n = max(1, math.ceil(float(np.max(np.abs(q1 - q0))) / self.resolution - 1e-9))
        return q0 + (q1 - q0) * (np.arange(n + 1) / n)[:, None]

    def path_states(self, path) -> np.ndarray:
        """Every state `path_valid` checks on a (T, nq) path, in order: each segment's `motion_states` without
        its end, then the last waypoint (the same floats, built in one numpy pass)."""
        p = np.asarray(path, np.float64)
        d = np.diff(p, axis=0)
        n = np.maximum(1, np.ceil(np.abs(d).max(axis=1, initial=0.0) / self.resolution - 1e-9)).astype(np.int64)
        seg = np.repeat(np.arange(len(d)), n)
        i = np.arange(len(seg)) - np.repeat(np.cumsum(n) - n, n)
        return np.concatenate([p[seg] + d[seg] * (i / n[seg])[:, None], p[-1:]])

    def certify(self, path):
        """The continuous-time `Certificate` of a (T, dof) path under this checker's robot, scene, allowed
        contacts and resolution (`gadget_jax.check.certify.certify_path`; the last few are cached)."""
        p = np.ascontiguousarray(path, np.float32)
        k = p.tobytes() + str(p.shape).encode()
        if k not in self._certificates:
            if len(self._certificates) >= 8:
                self._certificates.pop(next(iter(self._certificates)))
            self._certificates[k] = certify_path(self.robot, self.scene, p, allowed_contacts=self.allowed_contacts,
                                                 resolution=self.resolution)
        return self._certificates[k]

    def path_certified(self, path) -> bool:
        """True if the continuous path is certified free (`certify`): the final verdict of a returned path."""
        return bool(self.certify(path).certified)

    def _all_valid(self, states: np.ndarray) -> bool:
        """True if every state is valid: `states_valid` in chunks of `MOTION_CHUNK`, in order, stopping at the
        first chunk with an invalid state."""
        return all(self.states_valid(states[lo:lo + MOTION_CHUNK]).all() for lo in range(0, len(states), MOTION_CHUNK))

    def motion_valid(self, q0, q1) -> bool:
        """True if every state of `motion_states(q0, q1)` is valid. They go through `states_valid` in
        chunks of `MOTION_CHUNK`, from q0, stopping at the first chunk with an invalid state."""
        return self._all_valid(self.motion_states(q0, q1))

    def path_valid(self, path) -> bool:
        """True if every waypoint and every segment of a (T, nq) path is valid at `resolution`."""
        p = np.asarray(path, np.float64)
        if len(p) == 1:
            return self.is_valid(p[0])
        return all(self.motion_valid(p[k], p[k + 1]) for k in range(len(p) - 1))

