"""Atomic file writes: the one implementation every writer in the project goes through.

A file is written to a temporary file in the target's directory, flushed and fsynced, given the
mode a plain ``open()`` would (or the existing file's mode), then moved over the target with
``os.replace`` and the directory fsynced. A failure at any point leaves an existing target intact
and no temporary file behind, so readers never see half a file.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

_UMASK = os.umask(0)
os.umask(_UMASK)
_DEFAULT_MODE = 0o666 & ~_UMASK


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file that replaces ``path`` atomically when the block exits cleanly.

    Args:
        path: the target file (its directory is created if missing).
        mode: ``"wb"`` or ``"w"`` (text, UTF-8).

    Example:
        >>> with atomic_open("out.json", "w") as f:
        ...     f.write("{}")
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode: expected 'wb' or 'w', got {mode!r}")
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    directory.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    try:
        try:  # mkstemp makes the file 0600
            os.chmod(tmp, target.stat().st_mode & 0o777 if target.exists() else _DEFAULT_MODE)
        except OSError:
            pass
        kwargs = {"encoding": "utf-8"} if mode == "w" else {}
        with os.fdopen(fd, mode, **kwargs) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_directory(directory)


def atomic_write_bytes(path: str | os.PathLike[str], *chunks: bytes) -> Path:
    """Write ``chunks`` to ``path`` atomically; returns the path."""
    with atomic_open(path, "wb") as f:
        for chunk in chunks:
            f.write(chunk)
    return Path(path)


def atomic_write_json(path: str | os.PathLike[str], obj: Any, **dump_kwargs: Any) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically; returns the path."""
    with atomic_open(path, "w") as f:
        json.dump(obj, f, **dump_kwargs)
    return Path(path)


def _fsync_directory(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
