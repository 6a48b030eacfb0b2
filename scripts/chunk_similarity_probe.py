"""How well the CLIP's chunk-view cosines locate an instruction's goal (no policy involved).

For episodes of houses that have a feature-atlas entry, the last chunk of the instruction (its
stop step, `vln_policy.model.instruction_chunks`) is compared with the atlas views at the
lattice point nearest the goal and at a random lattice point more than ``--far`` metres from
it (max cosine over the 24 headings each). The AUC says how often the goal beats the far point;
0.5 is chance. This is the signal `PolicyConfig.text_similarity` hands the policy.

    python scripts/chunk_similarity_probe.py --atlas runs/atlas_nav \
        --episodes assets/episodes_v2/train.json.gz --houses house_s200_r6 house_s201_r6 \
        --out outputs/chunk_probe.json
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class ProbeConfig:
    """Settings of the chunk-similarity probe."""

    atlas: Path = Path("runs/atlas_nav")  # feature-atlas folder (hnr-atlas --stores embedding)
    episodes: Path = Path("assets/episodes_v2/train.json.gz")  # episodes of the atlas's houses
    houses: tuple[str, ...] = field(default=("house_s200_r6", "house_s201_r6"))  # scene ids
    clip: str = "assets/clip/synthetic_clip_v2.pt"  # the CLIP the atlas was built with
    max_episodes: int = 300  # episodes per house at most
    far: float = 4.0  # metres: the negative point's distance to the goal at least
    seed: int = 0  # seed of the negative points
    out: Path = Path("outputs/chunk_probe.json")  # the JSON report

    def __post_init__(self) -> None:
        from hnr_taichi import checks

        checks.integer("max_episodes", self.max_episodes, minimum=1, wrong_type=ValueError)
        checks.number("far", self.far, above=0, wrong_type=ValueError)
        if not self.houses:
            raise ValueError("houses: expected at least one scene id, got none")


def probe(cfg: ProbeConfig) -> dict:
    import torch

    from hnr_taichi.clip import ClipEncoder, load_clip
    from vln_policy.episodes import read_episodes
    from vln_policy.model import instruction_chunks

    torch.set_num_threads(1)
    enc = ClipEncoder(load_clip(cfg.clip, seed=0))
    episodes = list(read_episodes(str(cfg.episodes)))
    rng = np.random.default_rng(cfg.seed)
    goal_s, far_s, per_house = [], [], {}
    for house in cfg.houses:
        entry = cfg.atlas / f"file_{house}"
        if not (entry / "embedding.npy").is_file():
            raise FileNotFoundError(f"atlas: expected {entry / 'embedding.npy'}, not found")
        points = np.load(entry / "points.npy")
        emb = np.load(entry / "embedding.npy").astype(np.float32)
        emb /= np.linalg.norm(emb, axis=-1, keepdims=True)
        eps = [e for e in episodes if e.scene_id == house][: cfg.max_episodes]
        if not eps:
            raise ValueError(f"houses: no episode of {house!r} in {cfg.episodes}")
        last = [instruction_chunks(e.instruction_text, 8)[-1] for e in eps]
        text = enc.text_embeddings(last, normalize=True).float().numpy()
        hg, hf = [], []
        for e, t in zip(eps, text, strict=True):
            goal = np.asarray(e.goals[0].position)
            d = np.linalg.norm(points[:, :2] - goal[None, :2], axis=1)
            far = np.flatnonzero(d > cfg.far)
            if far.size == 0:
                continue
            sims = emb @ t  # [points, headings]
            hg.append(float(sims[int(d.argmin())].max()))
            hf.append(float(sims[int(rng.choice(far))].max()))
        per_house[house] = {"n": len(hg), "auc": _auc(hg, hf)}
        goal_s += hg
        far_s += hf
    return {
        "config": {k: str(v) for k, v in vars(cfg).items()},
        "n_episodes": len(goal_s),
        "auc": _auc(goal_s, far_s),
        "mean_cosine_goal": float(np.mean(goal_s)),
        "mean_cosine_far": float(np.mean(far_s)),
        "houses": per_house,
    }


def _auc(pos: list[float], neg: list[float]) -> float:
    """P(a goal cosine > a far cosine), ties counted half."""
    p, n = np.asarray(pos)[:, None], np.asarray(neg)[None, :]
    return float((p > n).mean() + 0.5 * (p == n).mean())


def main(argv: list[str] | None = None) -> int:
    from hnr_taichi.cli import run_command
    from hnr_taichi.files import atomic_write_json

    def work(cfg: ProbeConfig) -> int:
        report = probe(cfg)
        atomic_write_json(cfg.out, report, indent=2)
        print(
            f"stop chunk vs goal views: AUC {report['auc']:.3f} over {report['n_episodes']} "
            f"episodes (cosine {report['mean_cosine_goal']:.3f} at the goal, "
            f"{report['mean_cosine_far']:.3f} > {cfg.far:g} m away); wrote {cfg.out}"
        )
        return 0

    return run_command("chunk_similarity_probe", ProbeConfig, work, argv)


if __name__ == "__main__":
    sys.exit(main())
