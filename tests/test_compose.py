"""Tests of gadget_jax/scene/compose.py: the ``composed`` family (furniture pieces and clutter)."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.check.host import HostChecker
from gadget_jax.planning.problems import grasp_contacts, sample_problem
from gadget_jax.robot.arm import fk_tcp
from gadget_jax.scene import compose as sc
from gadget_jax.scene import generate as sg
from gadget_jax.scene.files import parse_scene
from gadget_jax.scene.primitives import Box, Cylinder

NUM_SEEDS = 150


@pytest.fixture(scope="module")
def comps() -> list[sc.Composition]:
    """`NUM_SEEDS` compositions (~1 s)."""
    return [sc.composition(s) for s in range(NUM_SEEDS)]


def _thickness(o) -> float:
    """The smallest full extent of a box (a board's or wall's thickness), or a cylinder's diameter."""
    return 2 * min(o.half_extents) if isinstance(o, Box) else 2 * o.radius


def test_registered_and_deterministic(comps):
    assert "composed" in sg.ALL_FAMILIES and "composed" not in sg.TASK_FAMILIES
    assert sg.start_mode("composed") == "varied"
    for s in (0, 7, 42):
        scene, targets = sg.generate_scene_with_regions("composed", s)
        assert scene == comps[s].scene == sc.composition(s).scene
        assert targets == comps[s].targets
    assert len({c.scene for c in comps}) == NUM_SEEDS


def test_obstacles_valid_clear_of_base_and_in_grid(comps):
    for c in comps:
        assert parse_scene(c.scene.to_dict()) == c.scene  # every obstacle a valid primitive
        for o in c.scene.obstacles:
            assert isinstance(o, Box | Cylinder)
            assert all(v > 0 for v in (o.half_extents if isinstance(o, Box) else (o.radius, o.half_length)))
            clear = sg.BASE_KEEPOUT_RADIUS + (0.0 if "_obj_" in o.name else sg.STRUCTURE_CLEARANCE)
            assert sg.base_clearance(o) >= clear - 1e-9, o.name
            lo, hi = sg._aabb(o)
            assert max(abs(lo[0]), abs(lo[1]), abs(hi[0]), abs(hi[1])) <= sg.GRID_HALF + 1e-9
            assert hi[2] <= sg.GRID_TOP + 1e-9 and lo[2] >= sg.FLOOR_Z - 1e-9


def test_ranges(comps):
    boards, walls, bars = [], [], []
    for c in comps:
        for o in c.scene.obstacles:
            kind = o.name.split("_")[0].rstrip("0123456789")
            if kind == "shelf" and "_board_" in o.name:
                boards.append(_thickness(o))
            elif kind == "cabinet" and any(k in o.name for k in ("_side_", "_back", "_board_", "_top", "_bottom")):
                walls.append(_thickness(o))
            elif kind == "cage" and "bar" in o.name:
                bars.append(o.radius)
            elif kind == "box" and "_wall_" in o.name:
                assert sc.BOX_WALL[0] - 1e-9 <= _thickness(o) <= sc.BOX_WALL[1] + 1e-9
    for values, (lo, hi) in ((boards, sc.SHELF_BOARD), (walls, sc.CABINET_WALL), (bars, sc.CAGE_BAR_RADIUS)):
        assert values and lo - 1e-9 <= min(values) and max(values) <= hi + 1e-9
        assert min(values) < lo + 0.2 * (hi - lo)  # the thin end of the range occurs (1 cm boards)
    for c in comps:
        assert sc.NUM_PIECES[0] <= len(c.pieces) <= sc.NUM_PIECES[1] and c.pieces[0] in sc.ENCLOSURE_KINDS


def test_composition_variety(comps):
    """Several pieces per scene often, every kind occurs, pieces stand beside and behind the arm too."""
    assert np.mean([len(c.pieces) >= 2 for c in comps]) > 0.6
    assert {k for c in comps for k in c.pieces} == set(sc.PIECE_KINDS)
    azimuths = [math.degrees(math.atan2(o.position[1], o.position[0]))
                for c in comps for o in c.scene.obstacles if "_obj_" not in o.name]
    assert max(np.abs(azimuths)) > 150 and np.mean(np.abs(azimuths) > 90) > 0.2
    approaches = {t.name.rsplit("_", 1)[-1] for c in comps for t in c.targets if "cage" in t.name}
    assert set(sc.CAGE_SIDES) <= approaches  # grasps through every kind of cage opening
    assert any(t.approach[2] == -1.0 for c in comps for t in c.targets)  # top grasps
    assert any(t.approach[2] == 0.0 for c in comps for t in c.targets)  # side grasps


def test_targets_inside_their_enclosure(comps):
    for c in comps:
        assert c.targets
        interior = {r.name: r for r in c.interiors}
        holder = dict(c.holders)
        for t in c.targets:
            region = interior[holder[t.obstacle]]
            assert region.contains(np.asarray(t.position)), (t.name, region.name)


@pytest.mark.parametrize("seed", [1, 2, 5, 12])
def test_problem_valid_and_goal_in_enclosure(panda, seed):
    c = sc.composition(seed)
    prob = sample_problem(panda, c.scene, seed * 1000, c.targets, start=sg.start_mode("composed"))
    meta = dict(prob.meta)
    target = {t.name: t for t in c.targets}[meta["grasp"]]
    assert prob.allowed_contacts == grasp_contacts(panda, target)
    assert HostChecker(panda, c.scene).is_valid(np.asarray(prob.q_start))  # the start touches nothing
    assert HostChecker(panda, c.scene, prob.allowed_contacts).is_valid(np.asarray(prob.q_goal))
    pos = np.asarray(fk_tcp(panda, jnp.asarray(prob.q_goal, jnp.float32))[0], float)
    region = {r.name: r for r in c.interiors}[dict(c.holders)[target.obstacle]]
    grown = sg.GoalRegion(region.name, region.center, tuple(h + 0.01 for h in region.half_extents), region.quaternion)
    assert grown.contains(pos)  # within the IK tolerance of a point inside the enclosure
