"""``hnr-bench``: the project's benchmarks, one subcommand each.

- ``hnr-bench kernels [--only knn|composite|sparse|compile ...]``: the ops against peers on
  HNR-shaped workloads (:mod:`hnr_taichi.cli.bench_kernels`); the default when the first
  argument is an option, so ``hnr-bench --only knn`` runs it.
- ``hnr-bench model ...``: the HNR renderer's time per future view
  (:mod:`hnr_taichi.cli.bench_model`).
- ``hnr-bench decision ...``: one HNR-lookahead decision with its per-stage breakdown
  (:mod:`hnr_taichi.cli.bench_decision`).

``--model`` and ``--decision`` as the first argument are the older spellings of the last two.
"""

from __future__ import annotations

import sys

_COMMANDS = {
    "kernels": "the ops against peers (see hnr-bench kernels --help)",
    "model": "the HNR renderer per future view (see hnr-bench model --help)",
    "decision": "one HNR-lookahead decision (see hnr-bench decision --help)",
}
_ALIASES = {"--model": "model", "--decision": "decision"}


def main(argv: list[str] | None = None) -> int:
    """Dispatch to a benchmark's ``main``; returns its exit status."""
    args = list(sys.argv[1:] if argv is None else argv)
    first = args[0] if args else ""
    command = _ALIASES.get(first, first)
    if command in _COMMANDS:
        args = args[1:]
    elif first in ("-h", "--help"):
        print("usage: hnr-bench {kernels,model,decision} [options]\n")
        print(__doc__.split("\n")[0])
        for name, text in _COMMANDS.items():
            print(f"  {name:<9} {text}")
        return 0
    elif first and not first.startswith("-"):
        print(
            f"hnr-bench: error: expected a subcommand among {sorted(_COMMANDS)}, got {first!r}",
            file=sys.stderr,
        )
        return 2
    else:
        command = "kernels"
    if command == "model":
        from .bench_model import main as run
    elif command == "decision":
        from .bench_decision import main as run
    else:
        from .bench_kernels import main as run
    return run(args)


if __name__ == "__main__":
    raise SystemExit(main())
