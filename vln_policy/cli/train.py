"""``vln-train``: train the lookahead policy (imitation) or the waypoint predictor.

Examples::

    # episodes for training (not shipped): 480 episodes over 8 train houses, ~2 min
    python -m vln_policy.episodes.make_dataset --out runs/vln_data/episodes --splits train
    vln-train policy --variant single_view --out runs/policy_single_view --iterations 200
    torchrun --nproc-per-node 2 -m vln_policy.cli.train policy --out runs/p2   # DDP (gloo)
    vln-train waypoints --out runs/waypoints

Every field of `PolicyTrainConfig` / `WaypointTrainConfig` is an option (``--field-name``).
Runs continue from ``<out>/checkpoint.pt`` when it exists; ``--resume`` requires it (a missing
checkpoint is an error naming it, exit status 2), ``--no-resume`` starts over.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import typing
from collections.abc import Sequence

from vln_policy.train import PolicyTrainConfig, WaypointTrainConfig

__all__ = ["main", "build_parser"]


def _parse_bool(text: str) -> bool:
    low = text.lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean (true/false), got {text!r}")


def _add_fields(p: argparse.ArgumentParser, cls: type) -> None:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        args = typing.get_args(hint)
        optional = type(None) in args
        base = next((a for a in args if a is not type(None)), hint) if args else hint
        flag = "--" + f.name.replace("_", "-")
        kw: dict = {"dest": f.name, "default": f.default}
        if typing.get_origin(base) is tuple or base is tuple:
            kw.update(nargs="+", type=str)
        elif base is bool:
            if f.name == "resume":  # three states: None (the default) resumes when it can
                p.add_argument("--resume", dest="resume", action="store_true", default=None)
                p.add_argument("--no-resume", dest="resume", action="store_false", default=None)
                continue
            if f.name == "progress":
                p.add_argument("--no-progress", dest="progress", action="store_false")
                continue
            kw.update(type=_parse_bool)
        elif optional:
            conv = base

            def _opt(text: str, conv=conv):
                return None if text.lower() in ("none", "") else conv(text)

            kw.update(type=_opt)
        else:
            kw.update(type=base)
        p.add_argument(flag, **kw)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vln-train", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    pol = sub.add_parser("policy", help="imitation training of the policy")
    _add_fields(pol, PolicyTrainConfig)
    wp = sub.add_parser("waypoints", help="train the depth waypoint predictor")
    _add_fields(wp, WaypointTrainConfig)
    for q in (pol, wp):
        q.add_argument("-v", "--verbose", action="store_true", help="info logging")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    values = vars(args).copy()
    command = values.pop("command")
    values.pop("verbose")
    try:
        if command == "policy":
            from vln_policy.train import train_policy

            cfg = PolicyTrainConfig(**values)
            path = train_policy(cfg)
            print(f"wrote {path}")
        else:
            from vln_policy.train import train_waypoints

            cfg = WaypointTrainConfig(**values)
            path, metrics = train_waypoints(cfg)
            print(f"wrote {path}")
            print(json.dumps(metrics, indent=2))
    except (ValueError, FileNotFoundError, TypeError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"vln-train: error: {msg}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
