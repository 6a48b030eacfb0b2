"""Generate the synthetic episode splits (shim over vln_policy.episodes.make_dataset)."""

from vln_policy.episodes.make_dataset import main

if __name__ == "__main__":
    raise SystemExit(main())
