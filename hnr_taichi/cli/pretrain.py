"""``hnr-pretrain``: HNR pre-training on synthetic training houses (one process or torchrun).

Examples::

    hnr-pretrain --run-dir runs/hnr --clip synthetic --steps 2000 --time-budget-min 60
    hnr-pretrain --run-dir runs/hnr --resume            # continue exactly where it stopped
    torchrun --nproc-per-node 2 -m hnr_taichi.cli.pretrain --run-dir runs/hnr_ddp --n-houses 8
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from typing import Any

import torch

from hnr_taichi.cli import run_command
from hnr_taichi.pretrain import PretrainConfig, PretrainResult, pretrain

__all__ = ["main", "run"]


def _init_distributed() -> bool:
    """Join the torchrun process group (gloo on CPU, nccl on GPU) when launched by torchrun."""
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return False
    import torch.distributed as dist

    if int(os.environ["WORLD_SIZE"]) <= 1:
        return False
    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend=backend)
    return True


def run(cfg: PretrainConfig) -> PretrainResult:
    """Run :func:`hnr_taichi.pretrain.pretrain` with a tqdm bar on rank 0."""
    import hnr_taichi

    hnr_taichi.init("cpu" if not torch.cuda.is_available() else None)
    rank = int(os.environ.get("RANK", "0"))
    bar = None
    if cfg.progress and rank == 0:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, desc="hnr-pretrain", unit="step", dynamic_ncols=True)

    def progress(record: dict[str, Any]) -> None:
        if bar is None:
            return
        bar.n = record["step"]
        bar.set_postfix(
            loss=f"{record['loss']:.4f}",
            cos=f"{record['view_cos']:.3f}",
            views_s=f"{record['views_per_s']:.2f}",
            refresh=False,
        )
        bar.refresh()

    try:
        return pretrain(cfg, progress=progress)
    finally:
        if bar is not None:
            bar.close()


def _work(cfg: PretrainConfig) -> PretrainResult:
    """`main`'s work: join the torchrun group (if any), pre-train, print the summary line on
    rank 0; returns the :class:`PretrainResult`."""
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s"
    )
    distributed = _init_distributed()
    try:
        result = run(cfg)
    finally:
        if distributed:
            import torch.distributed as dist

            dist.destroy_process_group()
    if int(os.environ.get("RANK", "0")) == 0:
        print(
            f"hnr-pretrain: step {result.step}, {result.minutes:.1f} min, "
            f"losses {result.losses}, checkpoint {result.checkpoint}"
        )
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point (options generated from :class:`PretrainConfig`); returns the
    exit status: 0; 2 with one line for a bad value; 1 with one line for a job that could not
    run (a missing checkpoint to resume, ...)."""
    return run_command("hnr-pretrain", PretrainConfig, _work, argv, description=__doc__)


if __name__ == "__main__":
    raise SystemExit(main())
