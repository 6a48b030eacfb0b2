"""Kernel benchmark; a shim over ``hnr-bench`` (hnr_taichi.cli.bench)."""

from hnr_taichi.cli.bench import main

if __name__ == "__main__":
    raise SystemExit(main())
