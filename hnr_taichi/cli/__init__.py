"""The console scripts of hnr_taichi (``hnr-*``) and what they share."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any


def exit_status(
    prog: str, run: Callable[[Sequence[str] | None], Any], argv: Sequence[str] | None
) -> int:
    """Run a command's work and turn it into an exit status: 0 when it returns, 1 with one
    line ``<prog>: error: <message>`` on stderr for bad input (ValueError, FileNotFoundError);
    anything else is a bug and keeps its traceback."""
    try:
        run(argv)
    except (ValueError, FileNotFoundError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    return 0
