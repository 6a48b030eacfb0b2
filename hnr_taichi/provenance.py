"""Provenance of a run: versions, git revision, the run folder's files and the resume rule.

- :func:`read_versions`: python, platform, hnr_taichi and the dependencies' versions;
  :func:`machine_versions` adds the CPU (and GPU) and the benchmarks' peer libraries.
- :func:`git_revision`: ``git rev-parse HEAD`` of the checkout the package runs from, or None.
- :func:`write_run_files`: a run folder's ``config.json`` (what the run was configured with)
  and ``versions.json`` (versions, git revision, command line, threads and run-specific
  extras), written atomically.
- :func:`resume_checkpoint`: the one resume rule of every training loop: an explicit resume
  with a missing checkpoint is an error naming the file.

Example::

    write_run_files(run_dir, cfg, world_size=2)
    ckpt_path = resume_checkpoint(run_dir / "checkpoint.pt", cfg.resume)  # Path or None
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

import torch

from .files import atomic_write_bytes

__all__ = [
    "cpu_name",
    "git_revision",
    "machine_versions",
    "read_versions",
    "resume_checkpoint",
    "write_run_files",
]

_PACKAGE_DIR = Path(__file__).resolve().parent
_VERSIONED = ("numpy", "open_clip_torch", "taichi", "open3d", "trimesh")


def read_versions() -> dict[str, str]:
    """Versions of python, the platform and the packages the project depends on."""
    versions = {"python": platform.python_version(), "platform": platform.platform()}
    package = sys.modules.get("hnr_taichi")
    versions["hnr_taichi"] = str(
        getattr(package, "__version__", None) or _dist_version("hnr-taichi")
    )
    versions["torch"] = str(torch.__version__)
    for dist in _VERSIONED:
        found = _dist_version(dist)
        if found is not None:
            versions[dist] = found
    return versions


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else ``platform.processor()``."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_versions() -> dict[str, str]:
    """:func:`read_versions` plus what a benchmark row needs: the CPU, the GPU when torch sees
    one, and the peer libraries (scipy, scikit-learn; "missing" when not installed)."""
    versions = read_versions()
    versions["cpu"] = cpu_name()
    for dist in ("scipy", "scikit-learn"):
        versions[dist] = _dist_version(dist) or "missing"
    if torch.cuda.is_available():
        versions["cuda_device"] = torch.cuda.get_device_name(0)
    return versions


def _dist_version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def git_revision(directory: str | os.PathLike | None = None) -> str | None:
    """``git rev-parse HEAD`` in ``directory`` (default: the package's own directory).

    Returns None, quietly, when git is missing, the directory is not a repository or git fails.
    """
    cwd = Path(directory) if directory is not None else _PACKAGE_DIR
    try:
        result = subprocess.run(
            ["git", "rev-parse", "--show-toplevel", "HEAD"],
            cwd=cwd,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    lines = result.stdout.split()
    if result.returncode != 0 or len(lines) != 2:
        return None
    toplevel, revision = lines
    if directory is None and Path(toplevel).resolve() / "hnr_taichi" != _PACKAGE_DIR:
        return None  # installed inside some other repository: its revision is not ours
    return revision


def write_run_files(run_dir: str | os.PathLike, config: Any, **extra: Any) -> tuple[Path, Path]:
    """Write a run folder's ``config.json`` and ``versions.json``, atomically.

    Args:
        run_dir: the run folder (created if missing).
        config: what the run was configured with: a dataclass instance (written as
            ``dataclasses.asdict``) or a dict.
        **extra: more of what the run ran with, added to ``versions.json`` (``world_size``,
            ...).

    ``versions.json`` holds ``{"versions": read_versions(), "git_revision": ..., "argv":
    sys.argv, "torch_threads": torch.get_num_threads(), **extra}``. Values JSON cannot hold are
    written as their ``str``.

    Returns:
        The two paths written, ``(config.json, versions.json)``.

    Raises:
        TypeError: ``config`` is neither a dataclass instance nor a dict.
    """
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = dataclasses.asdict(config)
    if not isinstance(config, dict):
        raise TypeError(
            f"config: expected a dataclass instance or a dict, got {type(config).__name__}"
        )
    run = Path(run_dir)
    info = {
        "versions": read_versions(),
        "git_revision": git_revision(),
        "argv": list(sys.argv),
        "torch_threads": torch.get_num_threads(),
        **extra,
    }
    return _write_json(run / "config.json", config), _write_json(run / "versions.json", info)


def _write_json(path: Path, data: Any) -> Path:
    return atomic_write_bytes(path, (json.dumps(data, indent=1, default=str) + "\n").encode())


def resume_checkpoint(path: str | os.PathLike, resume: bool | None) -> Path | None:
    """The checkpoint a run continues from, by the project's one resume rule.

    Args:
        path: the run's checkpoint file.
        resume: True (an explicit resume): ``path`` must exist; None (resume when possible):
            ``path`` when it exists, else a fresh start; False: a fresh start.

    Returns:
        ``path`` to continue from, or None to start afresh.

    Raises:
        TypeError: ``resume`` is not a bool or None.
        FileNotFoundError: ``resume`` is True and there is no file at ``path`` (the message
            names it).
    """
    if resume is not None and not isinstance(resume, bool):
        raise TypeError(f"resume: expected True, False or None, got {resume!r}")
    p = Path(path)
    if resume is True and not p.is_file():
        raise FileNotFoundError(f"resume: there is no checkpoint {str(p)!r} to resume from")
    if resume is False or not p.is_file():
        return None
    return p
