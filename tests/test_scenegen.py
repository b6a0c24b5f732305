"""Tests of gadget_jax/scenegen.py: determinism, per-family structure and ranges, base clearance."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from gadget_jax.errors import SceneError
from gadget_jax.scene import generate as sg
from gadget_jax.scene.arrays import quat_to_mat_np
from gadget_jax.scene.files import parse_scene
from gadget_jax.scene.mjcf import scene_model
from gadget_jax.scene.primitives import Box, Cylinder, Scene, Sphere

NUM_SEEDS = 200


@pytest.fixture(scope="module")
def generated() -> dict[str, list[tuple[Scene, tuple[sg.GoalRegion, ...]]]]:
    """`NUM_SEEDS` scenes (with regions) per family, generated once (~0.5 s in all)."""
    return {f: [sg.generate_scene_with_regions(f, s) for s in range(NUM_SEEDS)] for f in sg.FAMILIES}


# ---------------------------------------------------------------------------------------------
# numpy geometry (independent of the generator's own helpers)


def _local(o, p: np.ndarray) -> np.ndarray:
    """Points (..., 3) in the obstacle's frame."""
    rot = np.eye(3) if isinstance(o, Sphere) else quat_to_mat_np(o.quaternion)
    return (np.asarray(p, float) - np.asarray(o.position)) @ rot


def _point_distance(o, p: np.ndarray) -> np.ndarray:
    """Distance (...,) from points (..., 3) to the solid obstacle, 0 inside."""
    u = _local(o, p)
    if isinstance(o, Sphere):
        return np.maximum(np.linalg.norm(u, axis=-1) - o.radius, 0.0)
    if isinstance(o, Box):
        return np.linalg.norm(np.maximum(np.abs(u) - np.asarray(o.half_extents), 0.0), axis=-1)
    radial = np.maximum(np.linalg.norm(u[..., :2], axis=-1) - o.radius, 0.0)
    return np.hypot(radial, np.maximum(np.abs(u[..., 2]) - o.half_length, 0.0))


def _inside(o, p: np.ndarray) -> np.ndarray:
    return _point_distance(o, p) <= 0.0


def _bottom(o) -> float:
    """Lowest z of an obstacle."""
    if isinstance(o, Sphere):
        return o.position[2] - o.radius
    rot = quat_to_mat_np(o.quaternion)
    if isinstance(o, Box):
        return o.position[2] - float(np.abs(rot[2]) @ np.asarray(o.half_extents))
    axis_z = abs(rot[2, 2])  # |z component of the axis|
    return o.position[2] - (o.half_length * axis_z + o.radius * math.sqrt(max(0.0, 1 - axis_z ** 2)))


def _welded_spheres(robot) -> tuple[np.ndarray, np.ndarray]:
    """Centres (S, 3) and radii (S,) of the collision spheres on bodies welded to the world."""
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(robot.q_home)
    mujoco.mj_kinematics(m, d)
    ids = [g for g, b in zip(robot.sphere_geom_ids, robot.sphere_body, strict=True) if m.body_weldid[b] == 0]
    return d.geom_xpos[ids].copy(), m.geom_size[ids, 0].copy()


# ---------------------------------------------------------------------------------------------
# API


def test_same_seed_same_scene_and_regions():
    for family in sg.FAMILIES:
        for seed in (0, 7, 123456789):
            a, ra = sg.generate_scene_with_regions(family, seed)
            b, rb = sg.generate_scene_with_regions(family, seed)
            assert a.to_dict() == b.to_dict() and ra == rb
            assert sg.generate_scene(family, seed) == a and sg.goal_regions(family, seed) == ra


def test_different_seeds_differ(generated):
    for family, items in generated.items():
        dicts = [str(scene.to_dict()) for scene, _ in items]
        assert len(set(dicts)) == len(dicts), family


def test_families_use_independent_streams():
    # the same seed must not reuse one stream: the first uniform draw differs between families
    firsts = {f: sg._rng(f, 5).uniform() for f in sg.ALL_FAMILIES}
    assert len(set(firsts.values())) == len(sg.ALL_FAMILIES)
    assert sg._rng("spheres", 5).uniform() == firsts["spheres"]


def test_unknown_family_and_bad_seed():
    with pytest.raises(SceneError, match="unknown scene family 'kitchen'") as e:
        sg.generate_scene("kitchen", 0)
    assert all(f in str(e.value) for f in sg.ALL_FAMILIES)
    with pytest.raises(SceneError, match="unknown scene family"):
        sg.start_mode("kitchen")
    for seed in (-1, 1.5, True, "3", None):
        with pytest.raises(SceneError, match="non-negative integer"):
            sg.generate_scene("spheres", seed)
    assert sg.generate_scene("spheres", np.int64(3)) == sg.generate_scene("spheres", 3)


def test_scenes_survive_json_validation(generated):
    for items in generated.values():
        for scene, _ in items:
            assert parse_scene(scene.to_dict()) == scene


# ---------------------------------------------------------------------------------------------
# Families


def test_spheres_counts_and_ranges(generated):
    counts, radii = [], []
    shoulder = np.asarray(sg.SHOULDER)
    for scene, regions in generated["spheres"]:
        assert regions == ()
        assert all(isinstance(o, Sphere) for o in scene.obstacles)
        assert [o.name for o in scene.obstacles] == [f"sphere_{i}" for i in range(len(scene.obstacles))]
        c = np.array([o.position for o in scene.obstacles])
        r = np.array([o.radius for o in scene.obstacles])
        counts.append(len(r))
        radii.extend(r)
        assert np.all(c[:, 2] - r >= 0.0)  # on or above the base plane
        reach = np.linalg.norm(c - shoulder, axis=1)
        assert np.all((reach >= sg.SPHERE_REACH[0]) & (reach <= sg.SPHERE_REACH[1]))
        assert np.all(np.abs(np.arctan2(c[:, 1], c[:, 0])) <= sg.SPHERE_AZIMUTH)
        gap = np.linalg.norm(c[:, None] - c[None], axis=-1) - (r[:, None] + r[None])
        assert np.all(gap[~np.eye(len(r), dtype=bool)] >= 0.0)  # no two spheres overlap
    assert min(counts) == sg.NUM_SPHERES[0] and max(counts) == sg.NUM_SPHERES[1]
    radii = np.asarray(radii)
    assert np.all((radii >= sg.SPHERE_RADIUS[0]) & (radii <= sg.SPHERE_RADIUS[1]))
    assert radii.min() < sg.SPHERE_RADIUS[0] + 0.01 and radii.max() > sg.SPHERE_RADIUS[1] - 0.01


def test_bin_structure(generated):
    names = ["bin_floor"] + [f"bin_wall_{i}" for i in range(4)]
    num_objects = []
    for scene, regions in generated["bin"]:
        obs = {o.name: o for o in scene.obstacles}
        assert [o.name for o in scene.obstacles[:5]] == names
        assert all(isinstance(obs[n], Box) for n in names)
        objects = [o for o in scene.obstacles[5:]]
        assert [o.name for o in objects] == [f"bin_obj_{i}" for i in range(len(objects))]
        num_objects.append(len(objects))
        floor = obs["bin_floor"]
        t = 2 * floor.half_extents[2]
        assert sg.BIN_WALL[0] <= t <= sg.BIN_WALL[1]
        assert sg.BIN_BASE_Z[0] <= _bottom(floor) <= sg.BIN_BASE_Z[1]
        for i in range(4):
            w = obs[f"bin_wall_{i}"]
            assert min(w.half_extents) == pytest.approx(t / 2)
            assert _bottom(w) == pytest.approx(_bottom(floor) + t)  # standing on the floor
            assert w.quaternion == floor.quaternion
        height = obs["bin_wall_0"].position[2] + obs["bin_wall_0"].half_extents[2] - _bottom(floor)
        assert sg.BIN_HEIGHT[0] - 1e-9 <= height <= sg.BIN_HEIGHT[1] + 1e-9
        assert all(sg.BIN_HALF_WIDTH[0] - 1e-9 <= h <= sg.BIN_HALF_WIDTH[1] + 1e-9 for h in floor.half_extents[:2])

        (region,) = regions
        assert region.name == "bin_interior" and region.approach == (0.0, 0.0, -1.0)
        structure = scene.obstacles[:5]
        pts = region.sample(np.random.default_rng(0), 64)
        assert not any(_inside(o, pts).any() for o in structure)  # the interior is free of the bin itself
        assert not any(_inside(o, np.asarray(region.center)) for o in scene.obstacles)
        # open at the top: straight above the centre is free
        above = np.asarray(region.center) + np.linspace(0.0, 0.6, 30)[:, None] * [0.0, 0.0, 1.0]
        assert not any(_inside(o, above).any() for o in scene.obstacles)
        floor_top = _bottom(floor) + t
        for o in objects:  # resting on the floor, inside the walls
            assert _bottom(o) == pytest.approx(floor_top, abs=1e-9)
            assert region.contains(np.array([*o.position[:2], region.center[2]]))
            for w in structure[1:]:
                assert np.all(_point_distance(w, _surface_points(o)) > 0.0)
            assert region.center[2] - _top(o) > 0.0
    assert min(num_objects) == 0 and max(num_objects) == sg.BIN_MAX_OBJECTS
    assert {type(o) for s, _ in generated["bin"] for o in s.obstacles[5:]} == {Sphere, Box, Cylinder}


def _surface_points(o, n: int = 200) -> np.ndarray:
    """Points on an obstacle's surface (n, 3), for overlap checks."""
    rng = np.random.default_rng(1)
    if isinstance(o, Sphere):
        u = rng.normal(size=(n, 3))
        return np.asarray(o.position) + o.radius * u / np.linalg.norm(u, axis=1, keepdims=True)
    rot = quat_to_mat_np(o.quaternion)
    if isinstance(o, Box):
        u = rng.uniform(-1, 1, (n, 3))
        k = rng.integers(3, size=n)
        u[np.arange(n), k] = np.sign(u[np.arange(n), k])
        local = u * np.asarray(o.half_extents)
    else:
        a = rng.uniform(0, 2 * np.pi, n)
        local = np.stack([o.radius * np.cos(a), o.radius * np.sin(a), rng.uniform(-1, 1, n) * o.half_length], -1)
    return np.asarray(o.position) + local @ rot.T


def _top(o) -> float:
    return float(_surface_points(o, 2000)[:, 2].max())


def test_shelf_structure(generated):
    fixed = ["shelf_side_0", "shelf_side_1", "shelf_back", "shelf_bottom", "shelf_top"]
    num_planks = []
    for scene, regions in generated["shelf"]:
        names = [o.name for o in scene.obstacles]
        planks = [n for n in names if n.startswith("shelf_plank_")]
        assert names == fixed + planks and planks == [f"shelf_plank_{i}" for i in range(len(planks))]
        assert all(isinstance(o, Box) for o in scene.obstacles)
        num_planks.append(len(planks))
        assert len(regions) == len(planks) + 1
        assert [r.name for r in regions] == [f"shelf_compartment_{i}" for i in range(len(regions))]
        zs = [r.center[2] for r in regions]
        assert zs == sorted(zs)
        for r in regions:
            depth, width, height = (2 * (h + sg.REGION_MARGIN) for h in r.half_extents)
            assert depth >= 0.25 and height >= 0.2 and width >= sg.SHELF_WIDTH[0] - 1e-9  # Panda hand fits
            assert sg.SHELF_TCP_Z[0] - 1e-9 <= r.center[2] <= sg.SHELF_TCP_Z[1] + 1e-9
            assert np.linalg.norm(np.subtract(r.center, sg.SHOULDER)) <= sg.SHELF_REACH + 1e-9
            pts = r.sample(np.random.default_rng(0), 64)
            assert not any(_inside(o, pts).any() for o in scene.obstacles)  # compartment free of boards
            # the opening faces the robot: from the centre back towards the robot nothing is hit
            a = np.asarray(r.approach)
            to_robot = -np.asarray(r.center[:2]) / np.linalg.norm(r.center[:2])
            assert np.dot(-a[:2], to_robot) > math.cos(math.radians(40))
            out = np.asarray(r.center) - np.linspace(0.0, 0.5, 40)[:, None] * a
            assert not any(_inside(o, out).any() for o in scene.obstacles)
            # ... and the back is closed: further in, the back board is hit
            back = np.asarray(r.center) + np.linspace(0.0, 0.5, 200)[:, None] * a
            assert _inside(next(o for o in scene.obstacles if o.name == "shelf_back"), back).any()
    assert min(num_planks) == sg.SHELF_PLANKS[0] and max(num_planks) == sg.SHELF_PLANKS[1]


def test_goal_region_contains_and_sample():
    region = sg.GoalRegion(name="r", center=(0.5, 0.2, 0.3), half_extents=(0.1, 0.2, 0.05),
                           quaternion=(math.cos(0.4), 0.0, 0.0, math.sin(0.4)))
    pts = region.sample(np.random.default_rng(0), 500)
    assert pts.shape == (500, 3) and region.contains(pts).all()
    np.testing.assert_allclose(pts.mean(0), region.center, atol=0.02)
    rot = quat_to_mat_np(region.quaternion)
    outside = np.asarray(region.center) + rot @ np.array([0.0, 0.0, 0.051])  # just above the top face
    assert not region.contains(outside) and region.contains(np.asarray(region.center))
    assert region.to_dict()["half_extents"] == [0.1, 0.2, 0.05]


# ---------------------------------------------------------------------------------------------
# Base clearance


def test_base_clearance_of_welded_links_on_every_robot(robots, generated):
    """No obstacle intersects a collision sphere of a body welded to the world at home (all robots).

    The UR5 has no collision sphere on its base, so its first link's spheres (shoulder, spinning
    about the z axis) are checked instead, for every angle of the first joint.
    """
    checked = {}
    for name, robot in robots.items():
        centres, radii = _welded_spheres(robot)
        if name == "ur5":
            assert len(radii) == 0
            m = robot.mj_model
            ids = [g for g, b in zip(robot.sphere_geom_ids, robot.sphere_body, strict=True) if b == 2]
            d = mujoco.MjData(m)
            cs = []
            for q1 in np.linspace(-np.pi, np.pi, 12, endpoint=False):
                d.qpos[:] = np.asarray(robot.q_home)
                d.qpos[0] = q1
                mujoco.mj_kinematics(m, d)
                cs.append(d.geom_xpos[ids].copy())
            centres, radii = np.concatenate(cs), np.tile(m.geom_size[ids, 0], len(cs))
        assert len(radii) > 0
        checked[name] = (centres, radii)
    worst = np.inf
    for items in generated.values():
        for scene, _ in items:
            for o in scene.obstacles:
                for centres, radii in checked.values():
                    worst = min(worst, float(np.min(_point_distance(o, centres) - radii)))
    assert worst > 0.05, f"an obstacle comes within {worst:.3f} m of a base sphere"


def test_numpy_distance_matches_mujoco(robots, generated):
    """Cross-check the numpy geometry above with `mj_geomDistance` on the combined models (a subset)."""
    for name in ("panda", "gen3_6dof"):
        robot = robots[name]
        centres, radii = _welded_spheres(robot)
        base_ids = [g for g, b in zip(robot.sphere_geom_ids, robot.sphere_body, strict=True)
                    if robot.mj_model.body_weldid[b] == 0]
        for family in sg.FAMILIES:
            for scene, _ in generated[family][:5]:
                m = scene_model(robot, scene)
                d = mujoco.MjData(m)
                d.qpos[:] = np.asarray(robot.q_home)
                mujoco.mj_forward(m, d)
                for o in scene.obstacles:
                    og = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, o.name)
                    for k, g in enumerate(base_ids):
                        mj = mujoco.mj_geomDistance(m, d, g, og, 10.0, None)
                        ours = float(_point_distance(o, centres[k]) - radii[k])
                        assert mj == pytest.approx(ours, abs=2e-3), (name, o.name)
                        assert mj > 0.0


def test_keepout_around_the_base_axis(generated):
    """Every obstacle keeps `BASE_KEEPOUT_RADIUS` from the axis segment below `BASE_KEEPOUT_TOP`,
    measured on points of its surface (so `base_clearance` is checked, not trusted)."""
    worst = np.inf
    for items in generated.values():
        for scene, _ in items[:50]:
            for o in scene.obstacles:
                p = _surface_points(o, 400)
                nearest = np.stack([np.zeros(len(p)), np.zeros(len(p)), np.minimum(p[:, 2], sg.BASE_KEEPOUT_TOP)], -1)
                dist = float(np.linalg.norm(p - nearest, axis=1).min())
                assert dist >= sg.base_clearance(o) - 1e-9  # base_clearance is a lower bound
                worst = min(worst, dist)
    assert worst >= sg.BASE_KEEPOUT_RADIUS


# ---------------------------------------------------------------------------------------------
# Task families (grasp goals)

NUM_TASK_SEEDS = 40
# a grasped object stands on one of these (the support's top face is its bottom)
_SUPPORTS = {"tabletop": ("table_top",), "tabletop_under": ("table_top",), "crate": ("crate_floor",),
             "cage": ("cage_stand",), "bookshelf": ("bookshelf_bottom", "bookshelf_board_")}
_OBJECT_PREFIX = {"tabletop": "table_obj_", "tabletop_under": "table_obj_", "crate": "crate_obj_",
                  "cage": "cage_obj", "bookshelf": "book_"}


@pytest.fixture(scope="module")
def tasks() -> dict[str, list[tuple[Scene, tuple[sg.GraspTarget, ...]]]]:
    """`NUM_TASK_SEEDS` scenes per task family (~1 s in all)."""
    return {f: [sg.generate_scene_with_regions(f, s) for s in range(NUM_TASK_SEEDS)] for f in sg.TASK_FAMILIES}


def _top_face(o: Box) -> float:
    return o.position[2] + o.half_extents[2]  # boxes of the structures are yawed only


def test_task_families_are_deterministic_and_distinct(tasks):
    for family, items in tasks.items():
        a, ta = sg.generate_scene_with_regions(family, 3)
        b, tb = sg.generate_scene_with_regions(family, 3)
        assert a.to_dict() == b.to_dict() and [t.to_dict() for t in ta] == [t.to_dict() for t in tb]
        assert sg.start_mode(family) == "mixed"
        dicts = [str(scene.to_dict()) for scene, _ in items]
        assert len(set(dicts)) == len(dicts), family
        for scene, targets in items:
            assert parse_scene(scene.to_dict()) == scene
            assert targets and all(isinstance(t, sg.GraspTarget) for t in targets)
    assert [sg.start_mode(f) for f in sg.FAMILIES] == ["random"] * 3


def test_task_families_keep_the_base_keepout_and_the_grid(tasks):
    worst = np.inf
    for items in tasks.values():
        for scene, _ in items[:15]:
            for o in scene.obstacles:
                p = _surface_points(o, 300)
                nearest = np.stack([np.zeros(len(p)), np.zeros(len(p)), np.minimum(p[:, 2], sg.BASE_KEEPOUT_TOP)], -1)
                dist = float(np.linalg.norm(p - nearest, axis=1).min())
                assert dist >= sg.base_clearance(o) - 1e-9
                worst = min(worst, dist)
                assert np.all(np.abs(p[:, :2]) <= sg.GRID_HALF + 1e-9) and np.all(p[:, 2] <= sg.GRID_TOP + 1e-9)
    assert worst >= sg.BASE_KEEPOUT_RADIUS


def test_objects_stand_on_their_surfaces_without_intersecting(tasks):
    for family, items in tasks.items():
        for scene, _ in items[:20]:
            objects = [o for o in scene.obstacles if o.name.startswith(_OBJECT_PREFIX[family])]
            supports = [o for o in scene.obstacles if o.name.startswith(_SUPPORTS[family])]
            assert objects and supports
            for o in objects:
                assert isinstance(o, Box | Cylinder) and abs(quat_to_mat_np(o.quaternion)[2, 2]) == pytest.approx(1.0)
                bottom = _bottom(o)
                under = [s for s in supports if abs(_top_face(s) - bottom) < 1e-9
                         and _inside(s, np.array([*o.position[:2], bottom - 1e-4]))]
                assert under, f"{family}: {o.name} floats (bottom {bottom:.4f} m)"
                # shrunk surface points of the object lie in no other obstacle: no intersections
                pts = np.asarray(o.position) + 0.995 * (_surface_points(o, 300) - np.asarray(o.position))
                for other in scene.obstacles:
                    if other is not o:
                        assert not _inside(other, pts).any(), f"{family}: {o.name} intersects {other.name}"


def test_grasp_targets_lie_in_their_objects_along_the_stated_approach(tasks):
    num_side = {f: 0 for f in tasks}
    for family, items in tasks.items():
        for scene, targets in items:
            obs = {o.name: o for o in scene.obstacles}
            structure = [o for o in scene.obstacles if not o.name.startswith(_OBJECT_PREFIX[family])]
            for t in targets:
                o = obs[t.obstacle]
                p, a = np.asarray(t.position), np.asarray(t.approach)
                assert _point_distance(o, p) == 0.0  # the TCP is inside the grasped object
                assert np.linalg.norm(a) == pytest.approx(1.0)
                assert np.linalg.norm(p - np.asarray(sg.SHOULDER)) <= sg.GRASP_REACH + 1e-9
                top = _top(o)
                if a[2] == -1.0:  # top grasp: at most GRASP_DEPTH below the top, on the object's axis
                    assert t.rolls == ()
                    assert top - p[2] <= sg.GRASP_DEPTH + 1e-9
                    np.testing.assert_allclose(p[:2], o.position[:2], atol=1e-12)
                else:  # side grasp: horizontal, fingers closing horizontally, lifted off the support
                    num_side[family] += 1
                    assert a[2] == 0.0 and t.rolls == (0.0, math.pi)
                    assert p[2] - _bottom(o) >= min(sg.SIDE_GRASP_LIFT, _half_height_of(o)) - 1e-9
                # the way in: from the TCP back against the approach, no structure part is hit
                back = p - np.linspace(0.0, 0.3, 60)[:, None] * a
                hit = [s.name for s in structure if _inside(s, back).any()]
                assert not hit, f"{family}: {t.name} approach blocked by {hit}"
                if family == "tabletop":
                    assert (a[2] == 0.0) == (_half_height_of(o) >= sg.TALL_HALF_HEIGHT)
                if family == "bookshelf":  # along the shelf's depth axis, into the shelf
                    back_board = obs["bookshelf_back"]
                    depth_axis = quat_to_mat_np(back_board.quaternion)[:, 0]
                    np.testing.assert_allclose(a, depth_axis, atol=1e-12)
    assert num_side["tabletop_under"] > 0 and num_side["bookshelf"] > 0 and num_side["tabletop"] > 0


def _half_height_of(o) -> float:
    return o.half_extents[2] if isinstance(o, Box) else o.half_length


def test_cage_openings_and_enclosure(tasks):
    """Panels: a ray from the object out through a side (or the roof) hits the cage iff that side is
    closed. Bars: open sides have none, closed ones have gaps of at most `CAGE_BAR_GAP` (the hand,
    ~0.2 m wide, cannot pass). Both styles and every opening occur."""
    styles, openings = set(), set()
    for scene, targets in tasks["cage"]:
        names = [o.name for o in scene.obstacles]
        bars = any(n.startswith("cage_post_") for n in names)
        styles.add("bars" if bars else "panels")
        sides = {t.name.rsplit("_", 1)[1] for t in targets}
        openings |= sides
        assert 1 <= len(targets) <= 2 and {t.obstacle for t in targets} == {"cage_obj"}
        obj = next(o for o in scene.obstacles if o.name == "cage_obj")
        rot = quat_to_mat_np(next(o for o in scene.obstacles if o.name == "cage_stand").quaternion)
        c = np.asarray(obj.position)
        if not bars:
            cage = [o for o in scene.obstacles if o.name.startswith(("cage_panel_", "cage_roof"))]
            for side, d in (("front", -rot[:, 0]), ("back", rot[:, 0]), ("left", rot[:, 1]), ("right", -rot[:, 1]),
                            ("top", np.array([0.0, 0.0, 1.0]))):
                ray = c + np.linspace(0.0, 0.6, 600)[:, None] * d
                assert any(_inside(o, ray).any() for o in cage) == (side not in sides), (side, sides)
            continue
        for side in ("front", "back", "left", "right"):
            side_bars = [o for o in scene.obstacles if o.name.startswith(f"cage_bar_{side}_")]
            assert (not side_bars) == (side in sides)
            if side_bars:
                axis = rot[:, 1] if side in ("front", "back") else rot[:, 0]
                posts = [o for o in scene.obstacles if o.name.startswith("cage_post_")]
                along = sorted(float(np.asarray(o.position) @ axis) for o in side_bars)
                ends = sorted(float(np.asarray(o.position) @ axis) for o in posts)
                u = [ends[0], *along, ends[-1]]
                r = side_bars[0].radius
                assert max(np.diff(u)) - 2 * r <= sg.CAGE_BAR_GAP[1] + 1e-9
        assert any(n.startswith("cage_roof_bar_") for n in names) == ("top" not in sides)
    assert styles == {"bars", "panels"} and openings == set(sg.CAGE_OPENINGS)


def test_task_parameter_ranges(tasks):
    boards = []
    for scene, _ in tasks["bookshelf"]:
        b = [o for o in scene.obstacles if o.name.startswith("bookshelf_")]
        t = 2 * next(o for o in b if o.name == "bookshelf_bottom").half_extents[2]
        assert sg.BOOKSHELF_BOARD[0] <= t <= sg.BOOKSHELF_BOARD[1]
        boards.append(t)
        planks = [o for o in b if o.name.startswith("bookshelf_board_")]
        assert sg.BOOKSHELF_BOARDS[0] <= len(planks) <= sg.BOOKSHELF_BOARDS[1]
    assert min(boards) < 0.015  # boards down to ~1 cm occur
    for family in ("tabletop", "tabletop_under"):
        for scene, _ in tasks[family]:
            top = next(o for o in scene.obstacles if o.name == "table_top")
            assert sg.TABLE_TOP_Z[0] - 1e-9 <= _top_face(top) <= sg.TABLE_TOP_Z[1] + 1e-9
            assert 2 * top.half_extents[0] <= sg.TABLE_DEPTH[1] + 1e-9 and 2 * top.half_extents[1] >= sg.TABLE_WIDTH[0] - 1e-9
            objects = [o for o in scene.obstacles if o.name.startswith("table_obj_")]
            assert sg.TABLE_OBJECTS[0] <= len(objects) <= sg.TABLE_OBJECTS[1]
            for leg in (o for o in scene.obstacles if o.name.startswith("table_leg_")):
                assert _bottom(leg) == pytest.approx(sg.FLOOR_Z)
    for scene, targets in tasks["tabletop_under"]:
        board = next(o for o in scene.obstacles if o.name == "under_board")
        for t in targets:  # targets stand under the board
            o = next(x for x in scene.obstacles if x.name == t.obstacle)
            assert _inside(board, np.array([*o.position[:2], board.position[2]]))
    for scene, _ in tasks["crate"]:
        walls = [o for o in scene.obstacles if o.name.startswith("crate_wall_")]
        assert len(walls) == 4 and all(sg.CRATE_WALL_HEIGHT[0] - 1e-9 <= 2 * w.half_extents[2] <= sg.CRATE_WALL_HEIGHT[1] + 1e-9
                                       for w in walls)
