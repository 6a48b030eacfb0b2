"""Shim for ``vln-navigate`` (see vln_policy/cli/navigate.py)."""

from vln_policy.cli.navigate import main

if __name__ == "__main__":
    raise SystemExit(main())
