"""Execution of a time-parameterised trajectory in MuJoCo physics (`mj_step`), with contact detection.

The planning MJCF (robots/*.xml) has no actuators: `execution_model` builds a separate model for
execution from it, the robot plus the scene's obstacles (as `gadget_jax.scene.scene_model` places
them: one static body and geom per obstacle, group `OBSTACLE_GROUP`), with

* one position actuator per arm joint (stiffness ``kp``, damping ``kv``, torque limited to the
  joint's effort limit where known), and
* gravity compensation on every robot body (``gravcomp = 1``), as the arms' own controllers do.

`execute` drives it with the setpoint ``ctrl = q_ref + (kv / kp) qd_ref``: a position actuator
applies ``kp (ctrl - q) - kv qd``, so this gives the PD law ``kp (q_ref - q) + kv (qd_ref - qd)``
(velocity feed-forward through the position servo). It starts at rest at the trajectory's first
state, steps the physics over the trajectory's duration plus `settle_s`, and records every
robot-obstacle contact MuJoCo's collision pipeline reports (the robot's collision spheres collide
with obstacles; its visual geoms do not), and the tracking error against the reference.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from gadget_jax.errors import ConfigurationError
from gadget_jax.robot.arm import Robot
from gadget_jax.scene.mjcf import add_obstacle_bodies, obstacle_body_name
from gadget_jax.scene.primitives import OBSTACLE_GROUP, Scene
from gadget_jax.sim.timing import Trajectory

# position-servo gains per joint: the Panda's from mujoco_menagerie's actuators (robot_facts panda.json,
# joint_limits_alternatives.menagerie_actuators); other arms get a stiffness scaled to their effort limits
PANDA_KP = (4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0)
PANDA_KV = (450.0, 450.0, 350.0, 350.0, 200.0, 200.0, 200.0)
EFFORT_LIMITS = {"panda": (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0),
                 "gen3_7dof": (39.0, 39.0, 39.0, 39.0, 9.0, 9.0, 9.0),
                 "gen3_6dof": (39.0, 39.0, 39.0, 9.0, 9.0, 9.0),
                 "ur5": (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)}


@dataclasses.dataclass(frozen=True)
class ExecutionResult:
    """Outcome of one physics execution.

    Attributes:
        contact: True if any robot geom touched any obstacle geom at any step (allowed contacts not counted).
        num_contact_steps: physics steps with at least one robot-obstacle contact.
        first_contact_s: simulated time of the first contact, s (nan if none).
        contact_obstacles: obstacle geom names touched (sorted).
        max_penetration: deepest robot-obstacle contact, m (0 if none).
        tracking_error_max: largest |q - q_ref| over joints and steps during the trajectory, rad.
        tracking_error_rms: RMS over joints and steps, rad.
        tcp_error_max: largest TCP position error against the reference's TCP, m.
        final_error: |q - q_goal| max over joints after settling, rad.
        t, q: (K,) s and (K, dof) rad, the executed states at the trajectory's sample times.
    """

    contact: bool
    num_contact_steps: int
    first_contact_s: float
    contact_obstacles: tuple[str, ...]
    max_penetration: float
    tracking_error_max: float
    tracking_error_rms: float
    tcp_error_max: float
    final_error: float
    t: np.ndarray
    q: np.ndarray


def execution_model(robot: Robot, scene: Scene, kp=None, kv=None,
                    allowed_contacts: tuple[tuple[str, str], ...] = ()) -> mujoco.MjModel:
    """The robot with position actuators and gravity compensation, plus the scene (module docstring).

    Args:
        robot: the arm (its planning MJCF is read, not changed).
        scene: the obstacles (for the true-scene execution).
        kp, kv: (dof,) servo gains; default the Panda's menagerie gains, or for other arms a stiffness of
            50 x the effort limit per rad (kv = kp / 10).
        allowed_contacts: (robot body, obstacle name) pairs excluded from collision (MuJoCo ``<exclude>``): a
            grasp's hand and fingers pass into their target as the planner allows, instead of being stopped by a
            rigid obstacle short of the goal (a real target is grasped, not a wall).

    Raises:
        ConfigurationError: bad gains, or an allowed contact naming a body or obstacle the model lacks.
    """
    dof = robot.dof
    if kp is None:
        kp = PANDA_KP if robot.name == "panda" else tuple(50.0 * e for e in EFFORT_LIMITS.get(robot.name, (100.0,) * dof))
    if kv is None:
        kv = PANDA_KV if robot.name == "panda" else tuple(k / 10.0 for k in kp)
    kp, kv = np.asarray(kp, float), np.asarray(kv, float)
    if kp.shape != (dof,) or kv.shape != (dof,) or np.any(kp <= 0) or np.any(kv < 0):
        raise ConfigurationError(f"execution_model: kp must be ({dof},) > 0 and kv ({dof},) >= 0, got {kp}, {kv}")
    spec = mujoco.MjSpec.from_file(robot.xml_path)
    for body in spec.bodies:
        if body.name and body.name != "world":
            body.gravcomp = 1.0
    effort = EFFORT_LIMITS.get(robot.name)
    for j, name in enumerate(robot.joint_names):
        act = spec.add_actuator(name=f"servo/{name}", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=float(kp[j]), kv=float(kv[j]))
        if effort is not None:
            act.forcelimited = True
            act.forcerange = [-effort[j], effort[j]]
    add_obstacle_bodies(spec, scene)
    bodies, obstacles = set(robot.body_names), set(scene.obstacle_names())
    for body, obstacle in allowed_contacts:
        if body not in bodies or obstacle not in obstacles:
            raise ConfigurationError(f"execution_model: allowed contact ({body!r}, {obstacle!r}) names a body or "
                                     f"obstacle the model lacks")
        exclude = spec.add_exclude()
        exclude.bodyname1, exclude.bodyname2 = body, obstacle_body_name(obstacle)
    return spec.compile()


def joint_qpos_addresses(m: mujoco.MjModel, robot: Robot) -> np.ndarray:
    """(dof,) int: where the robot's joints sit in ``qpos`` of a model built from its MJCF (e.g. with obstacles)."""
    return np.array([m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in robot.joint_names])


def robot_obstacle_contacts(m: mujoco.MjModel, d: mujoco.MjData, obstacle_geoms: np.ndarray,
                            robot_geoms: np.ndarray, allowed: frozenset[tuple[int, int]] = frozenset(),
                            ) -> list[tuple[int, float]]:
    """(obstacle geom id, penetration depth m) of every active robot-obstacle contact in `d`, less the
    (obstacle geom, robot geom) pairs in `allowed` (`allowed_geom_pairs`)."""
    out = []
    for c in d.contact[: d.ncon]:
        g1, g2 = int(c.geom1), int(c.geom2)
        if obstacle_geoms[g1] and robot_geoms[g2] and (g1, g2) not in allowed:
            out.append((g1, max(0.0, -float(c.dist))))
        elif obstacle_geoms[g2] and robot_geoms[g1] and (g2, g1) not in allowed:
            out.append((g2, max(0.0, -float(c.dist))))
    return out


def allowed_geom_pairs(m: mujoco.MjModel, allowed_contacts: tuple[tuple[str, str], ...]) -> frozenset[tuple[int, int]]:
    """The (obstacle geom, robot geom) id pairs of (robot body, obstacle name) allowed contacts: every geom of
    the body against the obstacle's geom (named after it, `scene.mjcf.add_obstacle_bodies`).

    Raises:
        ConfigurationError: a body or obstacle the model does not have.
    """
    out = set()
    for body, obstacle in allowed_contacts:
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, obstacle)
        if b < 0 or g < 0:
            raise ConfigurationError(f"allowed contact ({body!r}, {obstacle!r}): the execution model has no "
                                     f"{'body' if b < 0 else 'obstacle geom'} of that name")
        out |= {(g, r) for r in np.flatnonzero(m.geom_bodyid == b)}
    return frozenset((int(a), int(r)) for a, r in out)


def _contact_geoms(m: mujoco.MjModel, allowed_contacts) -> tuple[np.ndarray, np.ndarray, frozenset[tuple[int, int]]]:
    """(obstacle geom mask, robot geom mask, allowed (obstacle geom, robot geom) pairs) of an execution model."""
    obstacle_geoms = (m.geom_group == OBSTACLE_GROUP) & (m.geom_bodyid > 0)
    obstacle_geoms &= np.array([m.body_parentid[b] == 0 and m.body(b).name.startswith("obstacle/") for b in m.geom_bodyid])
    return obstacle_geoms, (m.geom_contype != 0) & ~obstacle_geoms, allowed_geom_pairs(m, allowed_contacts)


def execute(m: mujoco.MjModel, robot: Robot, traj: Trajectory, settle_s: float = 0.3,
            record_every: int = 1, allowed_contacts: tuple[tuple[str, str], ...] = ()) -> ExecutionResult:
    """Run the trajectory on an `execution_model` in physics (module docstring).

    Args:
        m: the execution model (robot joints first, as `execution_model` builds it).
        robot: the arm (joint names, TCP site).
        traj: the reference; q_ref between samples is linearly interpolated.
        settle_s: extra simulated time holding the last state.
        record_every: keep every this many trajectory samples in the result's `t`, `q`.
        allowed_contacts: (robot body, obstacle name) pairs whose contacts are not counted (a grasp's hand and
            fingers on its target, as the problem allows).

    Raises:
        ConfigurationError: a trajectory of the wrong dof, or a model without one actuator per joint.
    """
    dof = robot.dof
    if traj.q.shape[1:] != (dof,):
        raise ConfigurationError(f"execute: trajectory has shape {traj.q.shape}, robot dof {dof}")
    if m.nu != dof:
        raise ConfigurationError(f"execute: the model has {m.nu} actuators, the robot {dof} joints (use execution_model)")
    qadr = joint_qpos_addresses(m, robot)
    gain = m.actuator_gainprm[:, 0]
    kv_over_kp = -m.actuator_biasprm[:, 2] / gain  # position actuator: biasprm = (0, -kp, -kv)
    obstacle_geoms, robot_geoms, allowed = _contact_geoms(m, allowed_contacts)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    d = mujoco.MjData(m)
    d.qpos[qadr] = traj.q[0]
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    ref = mujoco.MjData(m)
    dt = m.opt.timestep
    n_steps = int(np.ceil((traj.duration + settle_s) / dt))
    times = np.arange(n_steps + 1) * dt
    moving = times <= traj.duration
    # the reference at every physics step (linear between the trajectory's samples), then held at the goal
    q_ref = np.stack([np.interp(times, traj.t, traj.q[:, j]) for j in range(dof)], axis=1)
    qd_ref = np.stack([np.interp(times, traj.t, traj.qd[:, j]) for j in range(dof)], axis=1)
    q_ref[~moving], qd_ref[~moving] = traj.q[-1], 0.0
    ctrl = q_ref + kv_over_kp[None] * qd_ref
    # the executed state at each trajectory sample time: the physics step at or just after it
    rec_steps = np.minimum(np.ceil(traj.t[::record_every] / dt - 1e-9).astype(int), n_steps)
    rec_at = np.zeros(n_steps + 1, bool)
    rec_at[rec_steps] = True
    tcp_every = max(1, int(round(0.01 / dt)))  # the TCP error every 10 ms (a forward-kinematics call each)
    contact_steps, first, touched, depth = 0, float("nan"), set(), 0.0
    err_sq, err_max, tcp_max, n_err = 0.0, 0.0, 0.0, 0
    rec_q = []
    for k in range(n_steps + 1):
        q = d.qpos[qadr]
        if moving[k]:
            e = np.abs(q - q_ref[k])
            err_sq += float(e @ e)
            n_err += dof
            err_max = max(err_max, float(e.max()))
            if k % tcp_every == 0:
                ref.qpos[qadr] = q_ref[k]
                mujoco.mj_kinematics(m, ref)
                mujoco.mj_kinematics(m, d)  # after mj_step, d's site poses are those of the previous state
                tcp_max = max(tcp_max, float(np.linalg.norm(d.site_xpos[site] - ref.site_xpos[site])))
        if rec_at[k]:
            rec_q.append(q.copy())
        if d.ncon:
            hits = robot_obstacle_contacts(m, d, obstacle_geoms, robot_geoms, allowed)
            if hits:
                contact_steps += 1
                if np.isnan(first):
                    first = float(times[k])
                for g, p in hits:
                    touched.add(m.geom(g).name)
                    depth = max(depth, p)
        if k == n_steps:
            break
        d.ctrl[:] = ctrl[k]
        mujoco.mj_step(m, d)
    final = float(np.abs(d.qpos[qadr] - traj.q[-1]).max())
    return ExecutionResult(contact=contact_steps > 0, num_contact_steps=contact_steps, first_contact_s=first,
                           contact_obstacles=tuple(sorted(touched)), max_penetration=depth,
                           tracking_error_max=err_max, tracking_error_rms=float(np.sqrt(err_sq / max(n_err, 1))),
                           tcp_error_max=tcp_max, final_error=final, t=times[np.flatnonzero(rec_at)], q=np.asarray(rec_q))
