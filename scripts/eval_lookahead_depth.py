"""Waypoint recall on HNR's predicted depth; a shim over vln_policy.cli.lookahead_depth.

python scripts/eval_lookahead_depth.py --limit 40 --out outputs/lookahead_depth.json
"""

from vln_policy.cli.lookahead_depth import main

if __name__ == "__main__":
    raise SystemExit(main())
