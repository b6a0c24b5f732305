"""What machine a run happened on (recorded next to every measured number)."""

from __future__ import annotations

import os
import pathlib
import platform


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo, else what `platform` knows."""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_description() -> str:
    """E.g. ``Intel(R) Xeon(R) Processor, 2 logical cores``."""
    return f"{cpu_model()}, {os.cpu_count()} logical cores"


def device_kind() -> str:
    """The JAX default device's kind (e.g. ``NVIDIA H200``), or ``cpu`` on the CPU backend: the name the benches
    record and file their results under. Imports JAX, so call it after `experiments.cli.enable_compile_cache`."""
    import jax

    return str(jax.devices()[0].device_kind) if jax.default_backend() != "cpu" else "cpu"
