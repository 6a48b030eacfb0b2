"""Pre-train HNR on synthetic training houses; a shim over hnr_taichi.cli.pretrain.

python scripts/pretrain_hnr.py --help
torchrun --nproc-per-node 2 scripts/pretrain_hnr.py --run-dir runs/hnr_ddp
"""

from hnr_taichi.cli.pretrain import main

if __name__ == "__main__":
    raise SystemExit(main())
