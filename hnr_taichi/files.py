"""Atomic file writes: the one implementation every writer in the project goes through.

A file is written to a temporary file in the target's directory, flushed and fsynced, given the
mode a plain ``open()`` would (or the existing file's mode), then moved over the target with
``os.replace`` and the directory fsynced. A failure at any point leaves an existing target intact
and no temporary file behind, so readers never see half a file.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Iterator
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


def remove_stale_temporaries(path: str | os.PathLike[str]) -> list[Path]:
    """Delete the temporary files that writes of ``path`` left behind when their process was
    killed (SIGKILL leaves no chance to clean up); returns the paths removed.

    Only for a file that one process writes at a time (a run's checkpoint, called when the run
    starts): it would also remove the temporary file of a write in flight elsewhere.
    """
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    removed = []
    for tmp in directory.glob(f".{glob.escape(target.name)}.*.tmp"):
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
            removed.append(tmp)
    return removed


def trim_jsonl(path: str | os.PathLike[str], keep: Callable[[dict[str, Any]], bool]) -> int:
    """Rewrite a JSON-lines log atomically with only its complete records that ``keep`` accepts.

    A run resumed from a checkpoint calls this so that what a killed run logged after its last
    checkpoint (and a half-written last line) is dropped rather than logged twice. Lines that
    are not JSON objects are dropped. A missing file stays missing.

    Returns:
        The number of lines dropped.
    """
    target = Path(path)
    if not target.is_file():
        return 0
    lines = target.read_bytes().split(b"\n")
    kept, dropped = [], 0
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except ValueError:
            record = None
        complete = i < len(lines) - 1  # the last piece has no newline: cut by a kill
        if complete and isinstance(record, dict) and keep(record):
            kept.append(line + b"\n")
        else:
            dropped += 1
    if dropped:
        atomic_write_bytes(target, *kept)
    return dropped


def read_json(path: str | os.PathLike[str], name: str, what: str) -> Any:
    """The parsed JSON file at ``path``; ValueError naming the argument ``name`` when it is not
    an existing file (``what`` says which kind, e.g. "house spec .json") or not valid JSON."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{name}: expected an existing {what}, got {str(p)!r}")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{name}: expected valid JSON in {str(p)!r}: {exc}") from exc


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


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
