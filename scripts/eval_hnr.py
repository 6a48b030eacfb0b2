"""Evaluate HNR's future-view predictions on held-out houses; a shim over hnr_taichi.cli.eval_hnr.

python scripts/eval_hnr.py --checkpoint assets/hnr/hnr_small_v4.pt --out runs/hnr_eval
"""

from hnr_taichi.cli.eval_hnr import main

if __name__ == "__main__":
    raise SystemExit(main())
