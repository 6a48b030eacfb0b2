"""Train, evaluate or export the shipped synthetic CLIP; a shim over hnr_taichi.clip.train.

python scripts/train_synthetic_clip.py train --help
python scripts/train_synthetic_clip.py eval --weights synthetic
"""

from hnr_taichi.clip.train import main

if __name__ == "__main__":
    raise SystemExit(main())
