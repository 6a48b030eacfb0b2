"""One checkpoint format for every model of the project (synthetic CLIP, HNR, the policy).

A checkpoint file holds the model's name, its configuration, its state (state_dicts, optimizer
state, step, RNG states, ...), the package / torch / python versions, the git revision and the
creation time (versions and revision from :mod:`hnr_taichi.provenance`), with a SHA-256 of the
payload so that a truncated or corrupted file is refused.

File layout::

    b"HNRCKPT1"            8 bytes, magic and format version
    sha256(payload)        32 bytes, raw digest
    payload                torch.save of a dict (see ``_pack``)

Writes are atomic: the file is written to a temporary file in the same directory, flushed and
fsynced, then moved over the target with ``os.replace``; a failure mid-write leaves an existing
file untouched.

Example::

    save_checkpoint("run/ckpt.pt", "hnr", cfg, {"model": model.state_dict(), "step": 10})
    ckpt = load_checkpoint("run/ckpt.pt", expected_model="hnr")
    model.load_state_dict(ckpt.state["model"])
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import io
import logging
import os
import pickle
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from .files import atomic_write_bytes
from .provenance import git_revision, read_versions

__all__ = [
    "Checkpoint",
    "save_checkpoint",
    "load_checkpoint",
    "is_checkpoint_file",
]

logger = logging.getLogger(__name__)

_MAGIC = b"HNRCKPT1"
_DIGEST_SIZE = 32
_FORMAT_VERSION = 1


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint.

    Attributes:
        path: the file it was read from.
        model_name: which model the checkpoint belongs to ("clip", "hnr", "policy", ...).
        config: the model's configuration as a plain dict (a dataclass is stored with
            ``dataclasses.asdict``; rebuild it with ``ConfigClass(**ckpt.config)``).
        config_type: ``"module.QualName"`` of the config dataclass, or None for a dict.
        state: what was saved as state (state_dicts, optimizer state, step, RNG states ...).
        extra: optional free-form data saved with it, or None.
        versions: package, torch, python, numpy, ... versions at save time.
        git_revision: ``git rev-parse HEAD`` of the package's repository, or None.
        created: creation time, ISO 8601 in UTC.
    """

    path: Path
    model_name: str
    config: dict[str, Any]
    config_type: str | None
    state: dict[str, Any]
    extra: Any = None
    versions: dict[str, str] = field(default_factory=dict)
    git_revision: str | None = None
    created: str = ""


def _config_to_dict(config: Any) -> tuple[dict[str, Any], str | None]:
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        cls = type(config)
        return dataclasses.asdict(config), f"{cls.__module__}.{cls.__qualname__}"
    if isinstance(config, Mapping):
        return dict(config), None
    raise TypeError(
        f"config must be a dataclass instance or a dict, got {type(config).__name__}: {config!r}"
    )


def save_checkpoint(
    path: str | os.PathLike,
    model_name: str,
    config: Any,
    state: Mapping[str, Any],
    extra: Any = None,
) -> Path:
    """Write a checkpoint atomically.

    Args:
        path: target file; its directory is created if needed.
        model_name: which model this is ("clip", "hnr", "policy", ...); checked on load.
        config: a dataclass instance or a dict (stored as a dict, with the dataclass's name).
        state: dict of what to restore: state_dicts, optimizer state, step, RNG states ...
            Keep to tensors, numbers, strings, lists, tuples and dicts so that the file loads
            with ``torch.load(weights_only=True)`` (for numpy RNG state use
            ``np.random.Generator.bit_generator.state``, a dict, not ``np.random.get_state()``).
        extra: optional free-form data (same restrictions).

    Returns:
        The path written.
    """
    if not isinstance(model_name, str) or not model_name:
        raise TypeError(f"model_name must be a non-empty str, got {model_name!r}")
    if not isinstance(state, Mapping):
        raise TypeError(f"state must be a dict, got {type(state).__name__}")
    config_dict, config_type = _config_to_dict(config)
    path = Path(path)
    payload = _pack(
        {
            "format_version": _FORMAT_VERSION,
            "model_name": model_name,
            "config": config_dict,
            "config_type": config_type,
            "state": dict(state),
            "extra": extra,
            "versions": read_versions(),
            "git_revision": git_revision(),
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        }
    )
    digest = hashlib.sha256(payload).digest()
    atomic_write_bytes(path, _MAGIC, digest, payload)
    logger.info("saved %s checkpoint to %s (%d bytes)", model_name, path, len(payload))
    return path


def _pack(obj: dict[str, Any]) -> bytes:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


def _last_line(error: BaseException) -> str:
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    unsupported = [line for line in lines if "Unsupported" in line or "GLOBAL" in line]
    return (unsupported or lines or [type(error).__name__])[0]


def is_checkpoint_file(path: str | os.PathLike) -> bool:
    """True when ``path`` is a file that starts with this format's magic bytes."""
    try:
        with open(path, "rb") as handle:
            return handle.read(len(_MAGIC)) == _MAGIC
    except OSError:
        return False


def load_checkpoint(
    path: str | os.PathLike,
    expected_model: str | None = None,
    *,
    map_location: str | torch.device | None = "cpu",
    weights_only: bool = True,
) -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: the checkpoint file.
        expected_model: if given, the model name the checkpoint must have.
        map_location: passed to ``torch.load`` (default: tensors on the CPU).
        weights_only: use ``torch.load(weights_only=True)`` (safe: no arbitrary objects);
            set False only for a file you trust that holds other objects.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: not a checkpoint of this format; truncated or corrupted (checksum
            mismatch); another model's checkpoint (``expected_model`` differs); or contents
            that ``weights_only`` loading refuses. Each message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint file {str(path)!r} does not exist")
    try:
        data = path.read_bytes()
    except OSError as error:
        raise ValueError(f"checkpoint file {str(path)!r} cannot be read: {error}") from error
    header = len(_MAGIC) + _DIGEST_SIZE
    if not data.startswith(_MAGIC):
        if len(data) < len(_MAGIC) and _MAGIC.startswith(data):
            raise ValueError(
                f"checkpoint file {str(path)!r} is truncated or corrupted ({len(data)} bytes)"
            )
        raise ValueError(
            f"{str(path)!r} is not an hnr_taichi checkpoint (expected the magic bytes "
            f"{_MAGIC!r} at its start, got {data[: len(_MAGIC)]!r})"
        )
    payload = data[header:]
    if len(data) < header or hashlib.sha256(payload).digest() != data[len(_MAGIC) : header]:
        raise ValueError(
            f"checkpoint file {str(path)!r} is truncated or corrupted "
            f"(SHA-256 of its {len(payload)}-byte payload does not match the stored one)"
        )
    try:
        obj = torch.load(io.BytesIO(payload), map_location=map_location, weights_only=weights_only)
    except pickle.UnpicklingError as error:
        raise ValueError(
            f"checkpoint file {str(path)!r} holds objects that torch.load(weights_only=True) "
            f"refuses; load it with weights_only=False only if you trust it "
            f"({_last_line(error)})"
        ) from error
    except Exception as error:  # noqa: BLE001 - any failure here means an unreadable payload
        raise ValueError(
            f"checkpoint file {str(path)!r} is corrupted: its payload cannot be unpickled "
            f"({type(error).__name__}: {error})"
        ) from error
    if (  # the layout save_checkpoint writes: a str model name, a dict state and config
        not isinstance(obj, dict)
        or not isinstance(obj.get("model_name"), str)
        or not isinstance(obj.get("state"), dict)
        or not isinstance(obj.get("config", {}), dict)
    ):
        raise ValueError(f"checkpoint file {str(path)!r} has an unexpected payload layout")
    if obj.get("format_version", 0) > _FORMAT_VERSION:
        raise ValueError(
            f"checkpoint file {str(path)!r} has format version {obj['format_version']}, newer "
            f"than this package reads ({_FORMAT_VERSION}); upgrade hnr_taichi"
        )
    model_name = obj["model_name"]
    if expected_model is not None and model_name != expected_model:
        raise ValueError(
            f"checkpoint file {str(path)!r} is a {model_name!r} checkpoint, "
            f"expected a {expected_model!r} checkpoint"
        )
    return Checkpoint(
        path=path,
        model_name=model_name,
        config=obj.get("config", {}),
        config_type=obj.get("config_type"),
        state=obj["state"],
        extra=obj.get("extra"),
        versions=obj.get("versions", {}),
        git_revision=obj.get("git_revision"),
        created=obj.get("created", ""),
    )
