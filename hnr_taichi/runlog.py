"""Training logs: the JSONL records each run writes, their TensorBoard mirror, and reading
them back for plots.

Every training (the synthetic CLIP, HNR pre-training, the policy and the waypoint predictor)
appends one JSON object per logged step to ``RUN/log.jsonl``; `TensorBoardLog` writes the same
records as TensorBoard scalars to ``RUN/tensorboard/`` (rank 0 only, flushed at checkpoints,
closed at the end or when the process exits). A `LogSchema` per training names the step field
and maps each record field to a tag in a group (``loss/``, ``optim/``, ``throughput/``,
``train/``, ``eval/``), so the live events and those converted afterwards from a JSONL file
(`jsonl_to_tensorboard`, for runs made before) are the same.

A resumed run continues from its checkpoint's step ``s``: its writer purges what an earlier,
killed session logged past ``s`` (``purge_step = s + 1``), as the JSONL is trimmed, so no step
appears twice.

Example::

    tb = TensorBoardLog("runs/hnr/tensorboard", schema=SCHEMAS["hnr"], purge_step=step + 1)
    tb.write({"step": 20, "total": 0.41, "views_per_s": 13.2})
    tb.close()
    # tensorboard --logdir runs/hnr
"""

from __future__ import annotations

import json
import logging
import math
import os
import weakref
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import checks

__all__ = [
    "SCHEMAS",
    "LogSchema",
    "TensorBoardLog",
    "clean_records",
    "detect_schema",
    "jsonl_to_tensorboard",
    "log_series",
    "read_log",
    "record_scalars",
]

logger = logging.getLogger(__name__)

TENSORBOARD_DIR = "tensorboard"


@dataclass(frozen=True)
class LogSchema:
    """How one training's JSONL records become TensorBoard scalars."""

    name: str  # the training ("clip", "hnr", "policy", "waypoints")
    step_key: str  # record field holding the global step
    tags: Mapping[str, str] = field(default_factory=dict)  # record field -> TensorBoard tag
    elapsed_key: str | None = None  # field of the run's elapsed time (for wall times)
    elapsed_scale: float = 1.0  # seconds per unit of elapsed_key
    cumulative_elapsed: bool = False  # elapsed_key holds each record's own duration

    def __post_init__(self) -> None:
        if not self.step_key:
            raise ValueError(f"step_key: expected a record field name, got {self.step_key!r}")


SCHEMAS: dict[str, LogSchema] = {
    "clip": LogSchema(
        "clip",
        "step",
        {
            "loss": "loss/contrastive",
            "lr": "optim/lr",
            "grad_norm": "optim/grad_norm",
            "logit_scale": "optim/logit_scale",
            "images_per_s": "throughput/images_per_s",
            "zero_shot_top1": "eval/zero_shot_top1",
            "zero_shot_top5": "eval/zero_shot_top5",
            "colour_category_top1": "eval/colour_category_top1",
            "room_top1": "eval/room_top1",
        },
        elapsed_key="elapsed_min",
        elapsed_scale=60.0,
    ),
    "hnr": LogSchema(
        "hnr",
        "step",
        {
            "total": "loss/total",
            "region": "loss/region",
            "view": "loss/view",
            "rgb": "loss/rgb",
            "depth": "loss/depth",
            "view_cos": "train/view_cos",
            "lr": "optim/lr",
            "views_per_s": "throughput/views_per_s",
            "steps_per_s": "throughput/steps_per_s",
            "n_points": "data/n_points",
        },
        elapsed_key="elapsed_s",
    ),
    "policy": LogSchema(
        "policy",
        "iteration",
        {
            "loss": "loss/imitation",
            "match_loss": "loss/instruction_match",
            "lr": "optim/lr",
            "grad_norm": "optim/grad_norm",
            "teacher_probability": "optim/teacher_probability",
            "train_sr": "train/sr",
            "train_spl": "train/spl",
            "episodes_per_s": "throughput/episodes_per_s",
            "decisions_per_s": "throughput/decisions_per_s",
            "seconds": "throughput/seconds_per_iteration",
        },
        elapsed_key="seconds",
        cumulative_elapsed=True,
    ),
    "waypoints": LogSchema(
        "waypoints",
        "epoch",
        {
            "loss": "loss/heatmap",
            "lr": "optim/lr",
            "val_recall": "eval/recall",
            "val_candidates_per_panorama": "eval/candidates_per_panorama",
            "val_n_hit": "eval/n_hit",
            "val_n_total": "eval/n_total",
            "samples_per_s": "throughput/panoramas_per_s",
        },
    ),
}


def read_log(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The records of a JSONL log, in order; a half-written last line (a killed run) and lines
    that are not JSON objects are skipped."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"path: expected a log.jsonl file, got {str(p)!r}")
    out: list[dict[str, Any]] = []
    with p.open(encoding="utf-8") as fh:
        for n, line in enumerate(fh, 1):
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                logger.warning("%s: line %d is not JSON (a half-written line?), skipped", p, n)
                continue
            if isinstance(rec, dict):
                out.append(rec)
    return out


def detect_schema(records: Iterable[Mapping[str, Any]]) -> LogSchema:
    """The `LogSchema` whose fields the records have (by their step field and signature
    fields); ValueError when none fits."""
    keys: set[str] = set()
    for r in records:
        if "event" not in r:
            keys.update(r)
    if "iteration" in keys:
        return SCHEMAS["policy"]
    if "epoch" in keys:
        return SCHEMAS["waypoints"]
    if "step" in keys and ("views_per_s" in keys or "total" in keys):
        return SCHEMAS["hnr"]
    if "step" in keys and ("images_per_s" in keys or "logit_scale" in keys):
        return SCHEMAS["clip"]
    raise ValueError(
        f"records: expected the fields of one of the trainings {sorted(SCHEMAS)}, got fields "
        f"{sorted(keys)}"
    )


def clean_records(
    records: Iterable[Mapping[str, Any]], schema: LogSchema
) -> tuple[list[dict[str, Any]], list[int]]:
    """The records a TensorBoard reader should see, and the steps the run resumed at.

    Event lines (``{"event": "resume", ...}``) and records without a step are dropped; a
    record whose step is not past the previous one (a resumed run repeating what a killed
    session logged after its checkpoint) replaces every earlier record from that step on.
    """
    kept: list[dict[str, Any]] = []
    resumes: list[int] = []
    for r in records:
        if "event" in r:
            if r.get("event") == "resume" and isinstance(r.get(schema.step_key), (int, float)):
                resumes.append(int(r[schema.step_key]))
            continue
        s = r.get(schema.step_key)
        if isinstance(s, bool) or not isinstance(s, (int, float)):
            continue
        s = int(s)
        if kept and s <= int(kept[-1][schema.step_key]):
            kept = [k for k in kept if int(k[schema.step_key]) < s]
            resumes.append(s - 1)
        kept.append(dict(r))
    return kept, sorted(set(resumes))


def record_scalars(record: Mapping[str, Any], schema: LogSchema) -> dict[str, float]:
    """TensorBoard tag -> value of a record's numeric fields (non-finite values left out;
    fields the schema does not name go to ``other/<field>``)."""
    out: dict[str, float] = {}
    skip = {schema.step_key, "steps", "rank", "event", "elapsed_s", "elapsed_min"}
    for key, value in record.items():
        if key in skip or isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        v = float(value)
        if math.isfinite(v):
            out[schema.tags.get(key, f"other/{key}")] = v
    return out


def log_series(
    records: Iterable[Mapping[str, Any]], schema: LogSchema
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Tag -> ``(steps [n], values [n])`` of already cleaned records (`clean_records`)."""
    acc: dict[str, tuple[list[float], list[float]]] = {}
    for r in records:
        step = float(r[schema.step_key])
        for tag, v in record_scalars(r, schema).items():
            xs, ys = acc.setdefault(tag, ([], []))
            xs.append(step)
            ys.append(v)
    return {t: (np.asarray(xs), np.asarray(ys)) for t, (xs, ys) in acc.items()}


class TensorBoardLog:
    """TensorBoard scalars beside a run's ``log.jsonl`` (``torch.utils.tensorboard``).

    Args:
        log_dir: the events folder (``RUN/tensorboard``).
        schema: how `write` maps records to tags (None: `scalars` only).
        enabled: False (ranks other than 0, or turned off): every call does nothing.
        purge_step: the first step this session logs; events an earlier session wrote at or
            after it are hidden by TensorBoard (a resumed run: ``checkpoint step + 1``).
        flush_secs: how often the writer flushes on its own.

    The writer is closed by `close`, on leaving a ``with`` block, or when the object is
    collected or the interpreter exits (a training that raised).
    """

    def __init__(
        self,
        log_dir: str | os.PathLike,
        schema: LogSchema | None = None,
        *,
        enabled: bool = True,
        purge_step: int | None = None,
        flush_secs: int = 30,
    ) -> None:
        self.log_dir = Path(log_dir)
        self.schema = schema
        self._writer = None
        self._finalizer = None
        if not enabled:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as exc:  # pragma: no cover (tensorboard is a dependency)
            logger.warning("TensorBoard logging off: %s", exc)
            return
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._writer = SummaryWriter(
            log_dir=str(self.log_dir), purge_step=purge_step, flush_secs=flush_secs
        )
        self._finalizer = weakref.finalize(self, self._writer.close)

    @property
    def enabled(self) -> bool:
        """Whether events are written."""
        return self._writer is not None

    def scalars(self, step: int, values: Mapping[str, float], walltime: float | None = None):
        """Write ``tag -> value`` at ``step`` (non-finite values are left out)."""
        if self._writer is None:
            return
        for tag, v in values.items():
            v = float(v)
            if math.isfinite(v):
                self._writer.add_scalar(tag, v, global_step=int(step), walltime=walltime)

    def write(self, record: Mapping[str, Any], walltime: float | None = None) -> None:
        """Write a JSONL record through the schema (its step field is the global step)."""
        if self._writer is None:
            return
        if self.schema is None:
            raise ValueError("schema: write() needs a LogSchema, this log has none")
        if "event" in record:
            return
        step = record[self.schema.step_key]
        self.scalars(int(step), record_scalars(record, self.schema), walltime)

    def flush(self) -> None:
        """Write pending events to disk."""
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        """Flush and close the writer (further calls do nothing)."""
        if self._finalizer is not None:
            self._finalizer()
        self._writer = None

    def __enter__(self) -> TensorBoardLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def jsonl_to_tensorboard(
    run_dir: str | os.PathLike,
    log_dir: str | os.PathLike | None = None,
    schema: LogSchema | str | None = None,
    overwrite: bool = False,
) -> tuple[Path, int]:
    """Convert a run's ``log.jsonl`` into TensorBoard events (runs made before the trainings
    wrote them, or a copy elsewhere).

    Args:
        run_dir: the run folder (with ``log.jsonl``) or the JSONL file itself.
        log_dir: the events folder (default ``<run folder>/tensorboard``).
        schema: a `LogSchema` or its name (default: detected from the records).
        overwrite: remove the event files already in ``log_dir`` first (otherwise their
            presence is an error: converting twice would show every step twice).

    Returns:
        ``(log_dir, number of records written)``. Wall times follow the records' elapsed
        time, ending at the log file's modification time.
    """
    src = Path(run_dir)
    path = src if src.is_file() else src / "log.jsonl"
    run = path.parent
    records = read_log(path)
    if isinstance(schema, str):
        checks.one_of("schema", schema, sorted(SCHEMAS))
        schema = SCHEMAS[schema]
    schema = schema or detect_schema(records)
    kept, _ = clean_records(records, schema)
    out = Path(log_dir) if log_dir is not None else run / TENSORBOARD_DIR
    existing = sorted(out.glob("events.out.tfevents.*")) if out.is_dir() else []
    if existing and not overwrite:
        raise ValueError(
            f"log_dir: {str(out)!r} already holds {len(existing)} event files (pass "
            "overwrite=True / --overwrite to replace them)"
        )
    for f in existing:
        f.unlink()
    walltimes = _walltimes(kept, schema, path.stat().st_mtime)
    extra = _summary_scalars(run, schema, kept)
    with TensorBoardLog(out, schema) as tb:
        for rec, wt in zip(kept, walltimes, strict=True):
            tb.write(rec, walltime=wt)
        if extra is not None:
            tb.scalars(extra[0], extra[1], walltime=walltimes[-1] if walltimes else None)
    return out, len(kept)


def _walltimes(records: list[dict[str, Any]], schema: LogSchema, end: float) -> list[float | None]:
    key = schema.elapsed_key
    if key is None or not records or not all(isinstance(r.get(key), (int, float)) for r in records):
        return [None] * len(records)
    e = np.asarray([float(r[key]) for r in records]) * schema.elapsed_scale
    if schema.cumulative_elapsed:
        e = np.cumsum(e)
    return [float(end - e[-1] + v) for v in e]


def clip_eval_scalars(zero_shot: Mapping[str, Any]) -> dict[str, float]:
    """The synthetic CLIP's zero-shot evaluation (``summary["zero_shot"]`` of its training)
    as ``eval/`` scalars."""
    schema = SCHEMAS["clip"]
    values = {
        "zero_shot_top1": zero_shot.get("top1"),
        "zero_shot_top5": zero_shot.get("top5"),
        "colour_category_top1": (zero_shot.get("colour_category") or {}).get("top1"),
        "room_top1": (zero_shot.get("room") or {}).get("top1"),
    }
    return {
        schema.tags[k]: float(v)
        for k, v in values.items()
        if isinstance(v, (int, float)) and math.isfinite(float(v))
    }


def _summary_scalars(
    run: Path, schema: LogSchema, records: list[dict[str, Any]]
) -> tuple[int, dict[str, float]] | None:
    """The end-of-training evaluation a run's ``summary.json`` holds (the CLIP's zero-shot
    scores), at its last step; None when there is none."""
    if schema.name != "clip" or not (run / "summary.json").is_file():
        return None
    try:
        summary = json.loads((run / "summary.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    zero_shot = summary.get("zero_shot") if isinstance(summary, dict) else None
    if not isinstance(zero_shot, dict):
        return None
    step = summary.get("steps_done")
    if not isinstance(step, int):
        step = int(records[-1][schema.step_key]) if records else 0
    values = clip_eval_scalars(zero_shot)
    return (step, values) if values else None
