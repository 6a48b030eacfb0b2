"""``hnr-eval``: how well HNR predicts the CLIP embeddings of unseen future views.

On held-out houses (seeds disjoint from the checkpoint's training houses) an agent walks a few
random steps, lifting each panorama into its feature cloud; then future views at random
headings are placed at candidates in distance bins from the agent (0-1, 1-2, 2-3, 3-4, 4-5,
5+ m). Per bin: the cosine similarity between the predicted and the real CLIP embedding of the
whole view (the paper's Figure 5) and of regions (crops of grid cells), with two baselines in
the same run:

- ``mean_embedding``: the mean training view (or crop) embedding (stored in the checkpoint);
- ``nearest_view``: the embedding of the observed view whose camera is nearest the future
  camera (then the closest heading among its 12 views): what a no-lookahead agent has.

Ablations in the same run: a model trained without the positional embedding
(``--no-pos-checkpoint``), and K = 1, 2, 4, 6 nearest features at inference. A model trained
with K neighbours runs with K' < K by treating the farther slots as missing (exactly what it
computes when fewer features are within the radius); K' > K needs a model trained with K'
(``--k-checkpoints 6=path``) and is reported as null otherwise.

Other checkpoints on the same future views (``--compare NAME=PATH ...``, e.g. two trainings of
one model): each gets its rows and, in ``comparisons``, its paired difference to
``--checkpoint`` per bin with a 95 % bootstrap interval over episodes (an episode's views share
its observations), for whole views and regions, and per coverage group. ``per_view`` in
``eval.json`` holds every future view's cosines, so runs can be paired later too.

Writes ``eval.json`` and ``eval.png`` (matplotlib) in ``--out``.

Example::

    hnr-eval --checkpoint assets/hnr/hnr_small_v4.pt --n-houses 3 --out runs/hnr_eval
"""

# The evaluation itself (EvalConfig, evaluate, adapt_k, plot_png) is hnr_taichi.hnr_eval; this
# module is the command line: options, the files written, the printed table.

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from hnr_taichi.cli import run_command
from hnr_taichi.files import atomic_write_bytes
from hnr_taichi.hnr_eval import BIN_EDGES, BIN_NAMES, EvalConfig, adapt_k, evaluate, plot_png

__all__ = ["BIN_EDGES", "BIN_NAMES", "EvalConfig", "adapt_k", "evaluate", "main", "plot_png"]


def _table(result: dict[str, Any]) -> str:
    lines = ["bin     " + "  ".join(f"{b:>6}" for b in result["bins"])]
    for key in ("view", "region"):
        for name in ("hnr", "mean_embedding", "nearest_view", "no_pos_embedding"):
            series = result[key].get(name)
            if series is None:
                continue
            cells = "  ".join("   n/a" if v is None else f"{v:6.3f}" for v in series)
            lines.append(f"{key[:3]}:{name[:12]:<12} {cells}")
    for k, series in result["ablations"]["k_view"].items():
        cells = "  ".join("   n/a" if v is None else f"{v:6.3f}" for v in (series or []))
        lines.append(f"view:K={k:<10} {cells or 'n/a (needs a model trained with this K)'}")
    lines.append("count        " + "  ".join(f"{c:6d}" for c in result["view"]["count"]))
    coverage = result.get("coverage")
    if coverage:

        def fmt(series: list) -> str:
            return "  ".join("   n/a" if v is None else f"{v:6.3f}" for v in series)

        lines.append(f"observed     {fmt(coverage['observed_fraction'])}")
        for group in coverage["groups"]:
            lines.append(f"view:hnr {group:<4}  {fmt(coverage['view'][f'hnr {group}'])}")
            counts = coverage["view"][f"count {group}"]
            lines.append(f"  count {group:<4}  " + "  ".join(f"{c:6d}" for c in counts))
    for name, comp in (result.get("comparisons") or {}).items():
        lines.append(f"{name} - {comp['baseline']}, paired on the same views (95 % over episodes):")
        for level in ("view", "region"):
            cells = [
                "n/a"
                if m is None
                else (f"{m:+.3f}" if ci is None else f"{m:+.3f} [{ci[0]:+.3f}, {ci[1]:+.3f}]")
                for m, ci in zip(comp[level]["mean"], comp[level]["ci"], strict=True)
            ]
            for b, cell in zip(result["bins"], cells, strict=True):
                lines.append(f"  {level:<6} {b:>4} m  {cell}")
    return "\n".join(lines)


def _work(cfg: EvalConfig) -> dict[str, Any]:
    """`main`'s work: evaluate, write ``eval.json`` and ``eval.png``, print the table; returns
    the evaluation result (what ``eval.json`` holds)."""
    import hnr_taichi

    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s"
    )
    hnr_taichi.init("cpu" if not torch.cuda.is_available() else None)
    result = evaluate(cfg)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "eval.json", (json.dumps(result, indent=1) + "\n").encode())
    plot_png(result, out / "eval.png")
    print(_table(result))
    print(f"hnr-eval: wrote {out / 'eval.json'} and {out / 'eval.png'}")
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point (options generated from :class:`EvalConfig`): writes
    ``eval.json`` and ``eval.png``; returns the exit status: 0; 2 with one line for a bad
    value; 1 with one line for a checkpoint or file it cannot use."""
    return run_command("hnr-eval", EvalConfig, _work, argv, description=__doc__)


if __name__ == "__main__":
    raise SystemExit(main())
