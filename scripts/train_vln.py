"""Shim for ``vln-train`` (see vln_policy/cli/train.py)."""

from vln_policy.cli.train import main

if __name__ == "__main__":
    raise SystemExit(main())
