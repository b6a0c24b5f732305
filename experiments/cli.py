"""What every command-line module shares: the entry-point guard (a `GadgetError`, typed and explained,
becomes one line on stderr and exit status 2 instead of a traceback) and the persistent compilation cache
(`enable_compile_cache`: compile once per machine, not once per process)."""

from __future__ import annotations

import os
import pathlib
import sys
from collections.abc import Callable
from typing import Any

from gadget_jax.errors import GadgetError


def run_main(main: Callable[[], Any]) -> None:
    """Call `main()`; on a GadgetError print ``error: <type>: <message>`` to stderr and exit with status 2."""
    try:
        main()
    except GadgetError as e:
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        sys.exit(2)


CACHE_ENV = "GADGET_COMPILE_CACHE"  # a folder for the persistent compilation cache, or "off"


def compile_cache_folder() -> pathlib.Path | None:
    """Where the CLIs keep compiled programs: $GADGET_COMPILE_CACHE, else $JAX_COMPILATION_CACHE_DIR, else
    $XDG_CACHE_HOME/gadget_jax/jax (~/.cache/gadget_jax/jax); None when $GADGET_COMPILE_CACHE is "off"."""
    setting = os.environ.get(CACHE_ENV, "").strip()
    if setting.lower() == "off":
        return None
    if setting:
        return pathlib.Path(setting).expanduser()
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return pathlib.Path(os.environ["JAX_COMPILATION_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "gadget_jax" / "jax"


def enable_compile_cache() -> pathlib.Path | None:
    """Turn on JAX's persistent compilation cache for this process (entry points only: library code never
    changes `jax.config`). A second process then loads the compiled sampler and checker instead of
    compiling them again. Returns the folder, or None when switched off (``GADGET_COMPILE_CACHE=off``)."""
    folder = compile_cache_folder()
    if folder is None:
        return None
    import jax

    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)  # the checker's small programs too
    return folder

