"""Shared pytest fixtures. Robots load once per session (parsing + `mjx.put_model` take ~0.1-0.3 s)."""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")  # before jax is imported: tests are CPU-only
os.environ.setdefault("GADGET_COMPILE_CACHE", "off")  # the suite neither writes to nor depends on a user cache

import pytest  # noqa: E402

from gadget_jax.robot.arm import ROBOT_NAMES, Robot, load_robot

# arms for the slow per-arm cross-checks (MJX, MuJoCo's collision verdicts): the Panda and the UR5
# (the two chain types) run in `make test`, the Gen3 arms' cases in `make test-all`; every arm's FK
# against MuJoCo's stays in the default suite (test_robot.test_fk_spheres_equals_mujoco)
ARMS_DEFAULT_SUITE = [pytest.param(n, marks=pytest.mark.slow) if n.startswith("gen3") else n for n in ROBOT_NAMES]


@pytest.fixture(scope="session")
def robots() -> dict[str, Robot]:
    """All four arms by name (`gadget_jax.robot.ROBOT_NAMES`)."""
    return {name: load_robot(name) for name in ROBOT_NAMES}


@pytest.fixture(scope="session")
def panda(robots: dict[str, Robot]) -> Robot:
    """The Franka Panda."""
    return robots["panda"]


ASSETS = os.path.join(os.path.dirname(__file__), "assets")


@pytest.fixture(scope="session")
def arm2() -> Robot:
    """The base fixture: a 2-link planar arm (hinges about z) with 4 collision spheres."""
    return load_robot(os.path.join(ASSETS, "arm2.xml"))


@pytest.fixture(scope="session")
def one_sphere():
    """A scene with one sphere obstacle in the arm2 workspace."""
    from gadget_jax.scene.files import parse_scene

    return parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": [0.35, 0.25, 0.1], "radius": 0.08}]})


@pytest.fixture(scope="session")
def tiny_model():
    """A randomly initialised tiny GADGET network (`ModelConfig.tiny()`: 7 dof, T = 16, 64 points,
    K = 20), as a `gadget_jax.planning.plan.GadgetModel`. Random weights: for sampler plumbing tests only."""
    import jax

    from gadget_jax.model.config import ModelConfig
    from gadget_jax.model.network import init_params
    from gadget_jax.planning.plan import GadgetModel

    cfg = ModelConfig.tiny()
    return GadgetModel(params=init_params(cfg, jax.random.key(0)), cfg=cfg)


@pytest.fixture(scope="session")
def run_on_virtual_devices():
    """(script, n) -> the stdout of `python -c script` in a fresh JAX process with n virtual CPU devices, run from
    the repository root; fails the test with the script's stderr when it exits non-zero."""
    import subprocess
    import sys

    def run(script: str, n: int, timeout: int = 900) -> str:
        env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=f"--xla_force_host_platform_device_count={n}")
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        out = subprocess.run([sys.executable, "-c", script], cwd=root, env=env, capture_output=True, text=True,
                             timeout=timeout)
        assert out.returncode == 0, out.stderr[-3000:]
        return out.stdout

    return run
