"""gadget_jax.check.samples: the host two-pass check equals check_paths (also across long segments), per-segment
substeps meet the resolution, a collision between free waypoints is caught, one compilation per capacity
bucket, check="shortest" finds the same best path, and the device check equals the host check."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.perception.voxels import VoxelSet


@pytest.fixture(scope="module")
def voxels() -> VoxelSet:
    """A 5 x 5 wall of voxels (N = 64) across the arm2 workspace in front of the base (as tests/test_sampler.py)."""
    g = np.linspace(-0.06, 0.06, 5)
    pts = np.array([[0.3, 0.0 + a, 0.1 + b] for a in g for b in g], np.float32)
    p = np.zeros((64, 3), np.float32)
    p[: len(pts)] = pts
    return VoxelSet(points=jnp.asarray(p), mask=jnp.arange(64) < len(pts), voxel_size=0.03)


def test_two_pass_check_agrees_with_check_paths(arm2, one_sphere, voxels):
    from gadget_jax.check.device import check_paths
    from gadget_jax.check.samples import check_samples

    # straight lines from one start (check_samples takes each segment at its own substep count,
    # check_paths all at the longest one's power of two: other states, the same resolution)
    s = np.array([0.0, 0.3])
    ends = np.array([[1.5, 0.3], [1.5, -1.2], [-1.5, 1.0], [0.5, 1.8], [1.2, -1.5], [-1.5, -1.5]])
    u = np.linspace(0.0, 1.0, 16)[None, :, None]
    paths = (s + u * (ends - s)[:, None]).astype(np.float32)  # (6, 16, 2)
    got = check_samples(arm2, paths, voxels, one_sphere)
    want = check_paths(arm2, one_sphere, paths)
    assert 0 < want.valid.sum() < len(paths)  # some lines cross the ball
    np.testing.assert_array_equal(got.valid, want.valid)
    np.testing.assert_array_equal(got.waypoint_collision, want.waypoint_collision)
    ok = got.valid
    np.testing.assert_allclose(got.min_scene_distance[ok], want.min_scene_distance[ok], atol=2e-3)
    assert np.all(got.min_scene_distance >= want.min_scene_distance - 2e-3)  # upper bounds where rejected
    # the same lines with 60 % of the motion in the last segment (0.9 rad or more: over MAX_SUBSTEPS x 0.01)
    u = np.r_[np.linspace(0.0, 0.4, 15), 1.0][None, :, None]
    jumpy = (s + u * (ends - s)[:, None]).astype(np.float32)
    got, want = check_samples(arm2, jumpy, voxels, one_sphere), check_paths(arm2, one_sphere, jumpy)
    long_free = want.valid & (np.abs(np.diff(jumpy, axis=1)).max(axis=(1, 2)) > 0.64)
    assert long_free.any()  # verified, not rejected for its long segment
    np.testing.assert_array_equal(got.valid, want.valid)


def test_segment_states_meet_the_resolution():
    """Every segment gets its own substeps: consecutive checked states (waypoints included) differ by at
    most the resolution in every joint, also across a single segment of over MAX_SUBSTEPS x resolution,
    the states lie on their segments, and a path over the budget of (T - 1) x MAX_SUBSTEPS states gets
    none (`over`)."""
    from gadget_jax.check.samples import MAX_SUBSTEPS, segment_states

    rng = np.random.default_rng(3)
    paths = np.cumsum(rng.normal(0, 0.05, (4, 12, 4)), axis=1).astype(np.float32)
    paths[2, 5:] += 1.0  # one segment of 1 rad (100 substeps at 0.01 rad): verified like any other
    paths[3, 5::2] += 1.5  # 1.5 rad up and down on 7 of the 11 segments: > 7 x 150 > 11 x 64 states
    states, seg, n, over = segment_states(paths, 0.01)
    assert 1.0 > MAX_SUBSTEPS * 0.01 and n[2, 4] >= 100
    assert over.tolist() == [False, False, False, True] and np.all(n[3] == 1)
    assert n.shape == (4, 11) and len(states) == len(seg) == int(np.sum(n - 1))
    for b in range(3):
        seq = [paths[b, 0]]
        for k in range(11):
            seq += list(states[seg == b * 11 + k]) + [paths[b, k + 1]]
        assert np.max(np.abs(np.diff(np.asarray(seq), axis=0))) <= 0.01 + 1e-6
    for k in range(33):  # on the segment: x_k + u (x_{k+1} - x_k) with 0 < u < 1
        b, i = divmod(k, 11)
        d = paths[b, i + 1] - paths[b, i]
        j = int(np.argmax(np.abs(d)))
        u = (states[seg == k][:, j] - paths[b, i, j]) / d[j]
        np.testing.assert_allclose(states[seg == k], paths[b, i] + u[:, None] * d, atol=1e-5)
        assert np.all((u > 0) & (u < 1))


def test_check_samples_catches_a_collision_between_free_waypoints(arm2, one_sphere, voxels):
    """A two-waypoint path whose ends are free but whose segment sweeps the arm through the ball."""
    from gadget_jax.check.device import check_paths
    from gadget_jax.check.samples import check_samples

    angles = np.linspace(-np.pi, np.pi, 181, dtype=np.float32)
    single = np.stack([angles, np.ones_like(angles)], axis=1)[:, None, :].repeat(2, axis=1)
    free = check_paths(arm2, one_sphere, single).valid  # joint 1 swept, joint 2 at 1 rad
    hit = np.flatnonzero(~free[1:] & free[:-1])  # free -> colliding transitions (the joint limits count too)
    i = int(hit[0])  # the ball (the second transition is into the joint limit)
    j = i + 1 + int(np.argmax(free[i + 1:]))  # the next free angle
    a, b = angles[i], angles[j]
    assert free[i] and free[j] and not free[i + 1:j].any() and b - a < 0.64  # free ends within 64 substeps
    path = np.array([[[a, 1.0], [b, 1.0]]], np.float32)
    got = check_samples(arm2, path, voxels, one_sphere)
    assert not got.waypoint_collision.any() and got.segment_collision[0, 0] and not got.valid[0]
    assert got.min_scene_distance[0] < 0.0


def test_check_samples_compiles_once_per_capacity_bucket(arm2, voxels):
    """Scenes with other obstacle counts or orders in one capacity bucket reuse the compiled check
    (the obstacle ids are static reporting fields and must not reach the jit cache key)."""
    from gadget_jax.check.device import _check_paths_jit, _check_states_jit
    from gadget_jax.check.samples import check_samples
    from gadget_jax.scene.files import parse_scene

    def scene(n, offset):
        return parse_scene({"obstacles": [{"type": "sphere", "position": [0.3 + 0.05 * i + offset, 0.4, 0.1],
                                           "radius": 0.03} for i in range(n)]})

    u = np.linspace(0.0, 1.0, 8)[None, :, None]
    paths = (np.array([0.0, 0.3]) + u * np.array([[0.02, 0.0], [0.0, -0.02]])[:, None]).astype(np.float32)
    check_samples(arm2, paths, voxels, scene(5, 0.0))  # compiles (capacity bucket 8, one substep)
    longer = paths * 10.0  # segments of 0.03 rad: a dense pass with interior states
    check_samples(arm2, longer, voxels, scene(5, 0.0))
    before = _check_paths_jit._cache_size(), _check_states_jit._cache_size()
    for n, off in ((6, 0.01), (7, 0.02), (8, 0.03)):
        check_samples(arm2, paths, voxels, scene(n, off))
        check_samples(arm2, longer, voxels, scene(n, off))
    assert (_check_paths_jit._cache_size(), _check_states_jit._cache_size()) == before


def test_shortest_check_finds_the_same_best_path_with_less_checking(arm2, one_sphere, voxels):
    from gadget_jax.check.device import check_paths
    from gadget_jax.check.samples import DENSE_CHUNK, _check_samples, path_lengths

    s = np.array([0.0, 0.3])
    ends = np.array([[1.5, 0.3], [1.5, -1.2], [-1.5, 1.0], [0.5, 1.8], [1.2, -1.5], [-1.5, -1.5],
                     [-0.4, 0.9], [-0.8, 0.2], [-0.3, -0.5], [-1.0, -0.6], [0.2, 1.2]])
    u = np.linspace(0.0, 1.0, 16)[None, :, None]
    paths = (s + u * (ends - s)[:, None]).astype(np.float32)
    want = check_paths(arm2, one_sphere, paths)
    got, unverified = _check_samples(arm2, paths, voxels, one_sphere, shortest=True)
    length = path_lengths(paths)
    best = lambda v: int(np.argmin(np.where(v, length, np.inf)))  # noqa: E731
    assert want.valid.sum() > DENSE_CHUNK  # enough free paths that the early stop can skip some
    assert best(got.valid) == best(want.valid)
    assert unverified.any() and not np.any(got.valid & unverified)
    assert np.all(got.valid <= want.valid)  # never a false "free"
    np.testing.assert_array_equal(got.valid[~unverified], want.valid[~unverified])  # checked ones: exact verdicts
    np.testing.assert_array_equal(got.waypoint_collision, want.waypoint_collision)


@pytest.mark.slow  # slow: check="device" is for GPUs and off by default
def test_device_check_equals_the_host_check(arm2, one_sphere, voxels):
    """check="device" (one jitted call over a fixed budget of state slots) gives the host two-pass
    check's verdicts on straight, jumpy (a segment over MAX_SUBSTEPS x resolution) and over-budget
    paths, against a scene and against voxels, with the dense distances of the survivors."""
    from gadget_jax.check.samples import check_samples, check_samples_device

    s = np.array([0.0, 0.3])
    ends = np.array([[1.5, 0.3], [1.5, -1.2], [-1.5, 1.0], [0.5, 1.8], [1.2, -1.5], [-1.5, -1.5]])
    u = np.linspace(0.0, 1.0, 16)[None, :, None]
    straight = (s + u * (ends - s)[:, None]).astype(np.float32)
    u = np.r_[np.linspace(0.0, 0.4, 15), 1.0][None, :, None]
    jumpy = (s + u * (ends - s)[:, None]).astype(np.float32)
    wild = straight[:1].copy()
    wild[0, 1::2, 0] += 2.0  # 2 rad up and down on every segment: over the budget of 15 x 64 states
    paths = np.concatenate([straight, jumpy, wild])
    g = np.arange(-0.06, 0.0601, 0.03)  # voxel cubes filling the ball of `one_sphere` (0.08 m at 0.35, 0.25, 0.1)
    pts = np.array([[0.35 + a, 0.25 + b, 0.1 + c] for a in g for b in g for c in g if a * a + b * b + c * c < 0.08 ** 2])
    ball = np.zeros((128, 3), np.float32)
    ball[: len(pts)] = pts
    ball_voxels = VoxelSet(points=jnp.asarray(ball), mask=jnp.arange(128) < len(pts), voxel_size=0.03)
    for scene, vox in ((one_sphere, voxels), (None, ball_voxels)):
        want = check_samples(arm2, paths, vox, scene)
        got = jax.tree.map(np.asarray, check_samples_device(arm2, paths, vox, scene))
        assert 0 < want.valid.sum() < len(paths) and not want.valid[-1]
        for f in ("valid", "waypoint_collision", "within_limits"):
            np.testing.assert_array_equal(getattr(got, f), getattr(want, f), err_msg=f)
        ok = want.valid
        np.testing.assert_array_equal(got.segment_collision[ok], want.segment_collision[ok])
        np.testing.assert_allclose(got.min_scene_distance[ok], want.min_scene_distance[ok], atol=1e-5)
        np.testing.assert_allclose(got.min_distance[ok], want.min_distance[ok], atol=1e-5)
        # rejected in the host's waypoint pass: its distances are upper bounds of the device's dense ones
        assert np.all(got.min_scene_distance[~ok] <= want.min_scene_distance[~ok] + 1e-5)
