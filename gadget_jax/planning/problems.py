"""Sampling planning problems (start and goal configurations) in a scene, with mink IK for goals
that put the TCP inside a bin or a shelf compartment, or at a grasped object (the task families of
`gadget_jax.scene.generate`: the hand and fingers may touch that object, via the problem's
``allowed_contacts``)."""

from __future__ import annotations

import numpy as np

from gadget_jax.check.host import HostChecker
from gadget_jax.errors import ConfigurationError, PlanningError
from gadget_jax.robot.arm import Robot
from gadget_jax.robot.ik import _frame_from_approach, gripper_bodies, solve_ik
from gadget_jax.scene.files import Problem
from gadget_jax.scene.generate import GraspTarget
from gadget_jax.scene.primitives import Scene

MIN_SEPARATION = 1.5  # rad, L2 distance between start and goal (the benchmark's rule: start and goal >= 1.5 rad apart)
START_KINDS = ("random", "ready", "mixed", "previous_grasp", "varied")
PREVIOUS_GRASP_SHARE = 1.0 / 3.0  # share of previous-grasp starts under start="varied" (the rest: half ready, half random)
PREVIOUS_GRASP_RETREAT = (0.0, 0.03, 0.06, 0.10)  # m, a previous-grasp start's TCP backs off its grasp along the
# approach by the first of these at which the arm touches nothing (the hand has let go and is leaving the object)
PREVIOUS_GRASP_TRIES = 4  # IK calls (other target, roll, initial configuration) for a previous-grasp start per goal
READY_NOISE = 0.15  # rad, a ready-like start is q_home + uniform(-this, this) per joint (then verified valid)
READY_TRIES = 200  # noise draws before a ready-like start gives up (and the problem draws a new goal)
STARTS_PER_GOAL = 20  # starts drawn for one grasp goal before a new goal is drawn (the separation test)
GRASP_TRIES = 60  # default max_tries for grasp targets (an IK call each: a seed whose grasps all fail costs ~3 s)
GRASP_IK_HOME = 0.5  # share of grasp IK calls started near q_home instead of at a random valid configuration
GRASP_IK_HOME_NOISE = 0.5  # rad, uniform per-joint noise around q_home of such a start
# (measured on 6 scenes each of tabletop_under / crate / cage, 4 rolls per target: IK from near home
# converged in 25-95 % of calls, from uniform random configurations in 35-65 %)


def grasp_contacts(robot: Robot, target: GraspTarget | str) -> tuple[tuple[str, str], ...]:
    """The ``allowed_contacts`` of a grasp: every gripper body with the grasped obstacle (a `GraspTarget`, or an
    obstacle's name: `perception.voxels.TARGET` for a `VoxelSet`'s target voxels)."""
    name = target if isinstance(target, str) else target.obstacle
    return tuple((b, name) for b in gripper_bodies(robot))


def _random_valid(robot: Robot, checker: HostChecker, rng: np.random.Generator, tries: int) -> np.ndarray | None:
    lim = np.asarray(robot.q_limits, np.float64)
    for _ in range(tries):
        q = rng.uniform(lim[:, 0], lim[:, 1])
        if checker.is_valid(q):
            return q
    return None


def _ready_valid(robot: Robot, checker: HostChecker, rng: np.random.Generator) -> np.ndarray | None:
    """A ready-like configuration: q_home plus uniform noise of +-`READY_NOISE` rad, within limits and valid."""
    lim = np.asarray(robot.q_limits, np.float64)
    home = np.asarray(robot.q_home, np.float64)
    for _ in range(READY_TRIES):
        q = np.clip(home + rng.uniform(-READY_NOISE, READY_NOISE, home.shape), lim[:, 0], lim[:, 1])
        if checker.is_valid(q):
            return q
    return None


def sample_problem(robot: Robot, scene: Scene, seed: int, regions: tuple = (), *, max_tries: int | None = None,
                   min_separation: float = MIN_SEPARATION, name: str | None = None,
                   meta: tuple = (), start: str = "random") -> Problem:
    """Sample a start and a goal: both within limits, collision-free, >= `min_separation` rad apart.

    Without `regions` both are uniform random valid configurations. With goal regions
    (`gadget_jax.scene.generate.GoalRegion`, e.g. a bin interior or shelf compartments), the goal is found
    by mink IK to a TCP pose sampled inside a region, with the TCP z axis along the region's
    `approach` direction and a random roll, then verified collision-free. With grasp targets
    (`gadget_jax.scene.generate.GraspTarget`, all of `regions`), the goal is found by IK to a drawn target's
    TCP pose (its approach, a roll from its `rolls`) and verified valid with the gripper bodies allowed
    to touch that object only (`grasp_contacts`, which become the problem's ``allowed_contacts``); the
    start is then drawn (up to `STARTS_PER_GOAL` times) collision-free against everything.

    Args:
        max_tries: goal attempts before giving up (default 200, `GRASP_TRIES` for grasp targets).
        start: ``random`` (uniform valid configurations), ``ready`` (q_home plus small noise, see
            `READY_NOISE`, verified valid), ``mixed`` (one of the two per problem, by a fair coin),
            ``previous_grasp`` (grasp targets only: the arm where it grasped another target of the scene,
            `previous_grasp_start`) or ``varied`` (previous_grasp with probability `PREVIOUS_GRASP_SHARE`,
            else ready or random by a fair coin; where the scene has one grasp target only, ready or random).
            With anything but ``random`` (the draws of the original sampler, unchanged) the problem's
            meta gains ``("start", "random" | "ready" | "previous_grasp")``, a previous-grasp start also
            ``start_grasp`` (the target it grasped) and ``start_retreat`` (m); grasp goals add ``grasp``
            (target name), ``grasp_object`` and ``approach``. ``mixed`` draws as before these kinds existed.

    Raises:
        PlanningError: no valid problem found within `max_tries` attempts.
        ConfigurationError: an unknown `start`, grasp targets mixed with goal regions, or ``previous_grasp``
            without two grasp targets.
    """
    if start not in START_KINDS:
        raise ConfigurationError(f"start must be one of {START_KINDS}, got {start!r}")
    rng = np.random.default_rng([int(seed), 0x9A0B1E])
    grasps = [r for r in regions if isinstance(r, GraspTarget)]
    if grasps and len(grasps) != len(regions):
        raise ConfigurationError("regions: grasp targets and goal regions cannot be mixed")
    if start == "previous_grasp" and len(grasps) < 2:
        raise ConfigurationError(f"start='previous_grasp' needs at least two grasp targets, got {len(grasps)}")
    kind = _start_kind(start, rng, len(grasps))
    extra = () if start == "random" else (("start", kind),)
    checker = HostChecker(robot, scene)
    if grasps:
        return _sample_grasp_problem(robot, scene, seed, tuple(grasps), rng, checker, kind,
                                     GRASP_TRIES if max_tries is None else max_tries, min_separation, name,
                                     tuple(meta) + extra)
    max_tries = 200 if max_tries is None else max_tries
    for _ in range(max_tries):
        q_start = (_random_valid(robot, checker, rng, 1000) if kind == "random"
                   else _ready_valid(robot, checker, rng))
        if q_start is None:
            break
        if regions:
            region = regions[int(rng.integers(len(regions)))]
            target = region.sample(rng, 1)[0]
            rot = _frame_from_approach(np.asarray(region.approach, float), float(rng.uniform(-np.pi, np.pi)))
            q_init = _random_valid(robot, checker, rng, 100)
            q_goal = solve_ik(robot, target, rot, q_init if q_init is not None else np.asarray(robot.q_home))
            if q_goal is None or not checker.is_valid(q_goal):
                continue
        else:
            q_goal = _random_valid(robot, checker, rng, 1000)
            if q_goal is None:
                continue
        if np.linalg.norm(q_goal - q_start) >= min_separation:
            return Problem(robot=robot.name, scene=scene, q_start=tuple(float(v) for v in q_start),
                           q_goal=tuple(float(v) for v in q_goal), name=name, meta=tuple(meta) + extra)
    raise PlanningError(f"no valid start/goal pair found in {max_tries} tries (seed {seed})")


def _start_kind(start: str, rng: np.random.Generator, num_grasps: int) -> str:
    """The start kind of one problem for a `sample_problem` ``start`` mode (draws from `rng` for the mixtures)."""
    if start == "mixed":
        return "ready" if rng.uniform() < 0.5 else "random"
    if start == "varied":
        if rng.uniform() < PREVIOUS_GRASP_SHARE and num_grasps >= 2:
            return "previous_grasp"
        return "ready" if rng.uniform() < 0.5 else "random"
    return start


def previous_grasp_start(robot: Robot, checker: HostChecker, others: tuple[GraspTarget, ...],
                         rng: np.random.Generator) -> tuple[np.ndarray, str, float] | None:
    """A start where the arm has just grasped another target of the scene and let go: IK to one of
    `others` (drawn from `rng`, with a roll from its `rolls`), its TCP backed off along the approach by the
    first of `PREVIOUS_GRASP_RETREAT` at which `checker` (no allowed contacts) finds the arm valid. Up to
    `PREVIOUS_GRASP_TRIES` draws of target, roll and initial configuration.

    Returns:
        (q (dof,) rad, the target's name, the retreat in m), or None when no draw gives a valid start.
    """
    lim = np.asarray(robot.q_limits, np.float64)
    for _ in range(PREVIOUS_GRASP_TRIES):
        target = others[int(rng.integers(len(others)))]
        approach = np.asarray(target.approach, float)
        rot = _frame_from_approach(approach, target.sample_roll(rng))
        q = np.clip(np.asarray(robot.q_home, np.float64) + rng.uniform(-GRASP_IK_HOME_NOISE, GRASP_IK_HOME_NOISE, robot.dof),
                    lim[:, 0], lim[:, 1])
        for retreat in PREVIOUS_GRASP_RETREAT:  # each IK starts where the last converged: the arm backs out
            sol = solve_ik(robot, np.asarray(target.position) - retreat * approach, rot, q)
            if sol is None:
                break
            q = sol
            if checker.is_valid(q):
                return q, target.name, float(retreat)
    return None


def _sample_grasp_problem(robot: Robot, scene: Scene, seed: int, targets: tuple[GraspTarget, ...],
                          rng: np.random.Generator, checker: HostChecker, kind: str, max_tries: int,
                          min_separation: float, name: str | None, meta: tuple) -> Problem:
    """`sample_problem` for grasp targets: IK goal first (valid with its grasp contacts), then starts."""
    goal_checkers: dict[str, HostChecker] = {}
    for _ in range(max_tries):
        target = targets[int(rng.integers(len(targets)))]
        contacts = grasp_contacts(robot, target)
        if target.name not in goal_checkers:
            goal_checkers[target.name] = HostChecker(robot, scene, contacts)
        rot = _frame_from_approach(np.asarray(target.approach, float), target.sample_roll(rng))
        # IK from a random valid configuration or from near home (more often converges; see GRASP_IK_HOME)
        if rng.uniform() < GRASP_IK_HOME:
            lim = np.asarray(robot.q_limits, np.float64)
            q_init = np.clip(np.asarray(robot.q_home, np.float64) + rng.uniform(-GRASP_IK_HOME_NOISE, GRASP_IK_HOME_NOISE,
                                                                                  robot.dof), lim[:, 0], lim[:, 1])
        else:
            q_init = _random_valid(robot, checker, rng, 100)
        q_goal = solve_ik(robot, np.asarray(target.position), rot,
                          q_init if q_init is not None else np.asarray(robot.q_home))
        if q_goal is None or not goal_checkers[target.name].is_valid(q_goal):
            continue
        for _ in range(STARTS_PER_GOAL if kind != "previous_grasp" else 1):
            start_info: tuple = ()
            if kind == "previous_grasp":
                found = previous_grasp_start(robot, checker, tuple(t for t in targets if t.name != target.name), rng)
                q_start = None if found is None else found[0]
                start_info = () if found is None else (("start_grasp", found[1]), ("start_retreat", found[2]))
            else:
                q_start = (_random_valid(robot, checker, rng, 1000) if kind == "random"
                           else _ready_valid(robot, checker, rng))
            if q_start is None:
                break
            if np.linalg.norm(q_goal - q_start) >= min_separation:
                info = (("grasp", target.name), ("grasp_object", target.obstacle),
                        ("approach", [float(v) for v in target.approach])) + start_info
                return Problem(robot=robot.name, scene=scene, q_start=tuple(float(v) for v in q_start),
                               q_goal=tuple(float(v) for v in q_goal), allowed_contacts=contacts, name=name,
                               meta=tuple(meta) + info)
    raise PlanningError(f"no valid start/grasp-goal pair found in {max_tries} tries (seed {seed})")
