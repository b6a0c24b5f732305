"""Inverse kinematics for the ``tcp`` site (mink), and the gripper's bodies.
"""

from __future__ import annotations

import numpy as np

from gadget_jax.errors import ConfigurationError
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
        rotation: (3, 3) target world-from-TCP rotation, or a unit quaternion [w, x, y, z] (4,).
        q_init: (dof,) initial configuration, rad.
        max_iters, pos_tol (m), rot_tol (rad), dt: solver settings.

    Returns:
        (dof,) configuration within joint limits reaching the pose within tolerance, or None.
    """
    import mink  # local: mink pulls in qpsolvers, only needed here

    model = robot.mj_model
    config = mink.Configuration(model, np.asarray(q_init, np.float64))
    task = mink.FrameTask("tcp", "site", position_cost=1.0, orientation_cost=0.5, lm_damping=1e-3)
    target = mink.SE3.from_rotation_and_translation(_rotation(rotation, mink), _position(position))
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


def _position(position) -> np.ndarray:
    p = np.asarray(position, np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ConfigurationError(f"solve_ik: position must be a finite (3,) vector, m, got shape {p.shape}")
    return p


def _rotation(rotation, mink):
    """mink's SO3 of a (3, 3) rotation matrix or a unit quaternion [w, x, y, z]."""
    r = np.asarray(rotation, np.float64)
    if not np.all(np.isfinite(r)):
        raise ConfigurationError("solve_ik: rotation has a non-finite value")
    if r.shape == (4,):
        norm = float(np.linalg.norm(r))
        if abs(norm - 1.0) > 1e-3:
            raise ConfigurationError(f"solve_ik: a quaternion rotation must have unit norm, got {norm:.6f}")
        return mink.SO3(wxyz=r / norm)
    if r.shape == (3, 3):
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-5) or np.linalg.det(r) < 0:
            raise ConfigurationError("solve_ik: a (3, 3) rotation must be orthonormal with determinant +1")
        return mink.SO3.from_matrix(r)
    raise ConfigurationError(f"solve_ik: rotation must be a (3, 3) matrix or a quaternion [w, x, y, z] (4,), "
                             f"got shape {r.shape}")
