"""``hnr-pretrain``: HNR pre-training on synthetic training houses (one process or torchrun).

Examples::

    hnr-pretrain --run-dir runs/hnr --clip synthetic --steps 2000 --time-budget-min 60
    hnr-pretrain --run-dir runs/hnr --resume            # continue exactly where it stopped
    torchrun --nproc-per-node 2 -m hnr_taichi.cli.pretrain --run-dir runs/hnr_ddp --n-houses 8
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Sequence
from typing import Any

import torch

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


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point (options generated from :class:`PretrainConfig`); returns the
    exit status (0; 1 with one line for a bad configuration or a missing checkpoint)."""
    from hnr_taichi.cli import exit_status

    return exit_status("hnr-pretrain", run_cli, argv)


def run_cli(argv: Sequence[str] | None = None) -> PretrainResult:
    """`main`'s work; returns the :class:`PretrainResult`."""
    import tyro

    args = list(sys.argv[1:] if argv is None else argv)
    cfg = tyro.cli(PretrainConfig, args=args, description=__doc__)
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


if __name__ == "__main__":
    raise SystemExit(main())
