"""Shim for ``vln-eval`` (see vln_policy/cli/evaluate.py)."""

from vln_policy.cli.evaluate import main

if __name__ == "__main__":
    raise SystemExit(main())
