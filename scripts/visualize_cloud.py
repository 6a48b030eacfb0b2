"""Thin shim: ``python scripts/visualize_cloud.py ...`` is ``hnr-viz ...``."""

from hnr_taichi.cli.viz import main

if __name__ == "__main__":
    raise SystemExit(main())
