"""Inverse kinematics for the ``tcp`` site (mink), and the gripper's bodies.
"""

from __future__ import annotations

import numpy as np

from gadget_jax.robot.arm import Robot


def gripper_bodies(robot: Robot) -> tuple[str, ...]:
    """The robot bodies of the gripper: the body carrying the ``tcp`` site and every body below it
    (the Panda: ``hand``, ``left_finger``, ``right_finger``). A grasp allows these to touch the object."""
    m = robot.mj_model
    root = int(m.site_bodyid[robot.tcp_site_id])
    out = []
    for b in range(m.nbody):
        a = b
        while a != 0 and a != root:
            a = int(m.body_parentid[a])
        if a == root:
            out.append(m.body(b).name)
    return tuple(out)


def _frame_from_approach(approach: np.ndarray, roll: float) -> np.ndarray:
    """World-from-TCP rotation whose z axis is `approach`, rolled by `roll` about it."""
    z = approach / np.linalg.norm(approach)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    return np.stack([x, y, z], axis=1)


def solve_ik(robot: Robot, position, rotation, q_init, *, max_iters: int = 150, pos_tol: float = 2e-3,
             rot_tol: float = 2e-2, dt: float = 0.2) -> np.ndarray | None:
    """Differential IK with mink for the ``tcp`` site to reach a pose.

    Args:
        robot: the arm.
        position: (3,) target TCP position in the base frame, m.
        rotation: (3, 3) target world-from-TCP rotation.
        q_init: (dof,) initial configuration, rad.
        max_iters, pos_tol (m), rot_tol (rad), dt: solver settings.

    Returns:
        (dof,) configuration within joint limits reaching the pose within tolerance, or None.
    """
    import mink  # local: mink pulls in qpsolvers, only needed here

    model = robot.mj_model
    config = mink.Configuration(model, np.asarray(q_init, np.float64))
    task = mink.FrameTask("tcp", "site", position_cost=1.0, orientation_cost=0.5, lm_damping=1e-3)
    target = mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(np.asarray(rotation, np.float64)),
                                                    np.asarray(position, np.float64))
    task.set_target(target)
    posture = mink.PostureTask(model, cost=1e-3)
    posture.set_target(np.asarray(q_init, np.float64))
    limits = [mink.ConfigurationLimit(model)]
    for _ in range(max_iters):
        vel = mink.solve_ik(config, [task, posture], dt, solver="daqp", damping=1e-3, limits=limits)
        config.integrate_inplace(vel, dt)
        err = task.compute_error(config)
        if np.linalg.norm(err[:3]) < pos_tol and np.linalg.norm(err[3:]) < rot_tol:
            q = config.q.copy()
            lim = np.asarray(robot.q_limits, np.float64)
            return q if np.all((q >= lim[:, 0]) & (q <= lim[:, 1])) else None
    return None

