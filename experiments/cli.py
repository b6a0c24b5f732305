"""The entry-point guard of the command-line modules: a `GadgetError` (typed, explained) becomes one line on
stderr and exit status 2 instead of a traceback."""

from __future__ import annotations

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
