"""The shipped HNR checkpoints: they load, belong to the shipped CLIP, and are what their
notes say (the ablation models differ from the main one in exactly their flag); the default
policies load with their CLIP and HNR and no note about retired or renamed settings."""

from __future__ import annotations

from pathlib import Path

import pytest

from hnr_taichi import load_checkpoint
from hnr_taichi.pretrain import clip_file_sha256

HNR_DIR = Path(__file__).resolve().parents[1] / "assets" / "hnr"
SHIPPED = {
    "hnr_small.pt": {},
    "ablations/hnr_small_no_pos.pt": {"use_pos_embedding": False},
    "ablations/hnr_small_k6.pt": {"k_neighbors": 6},
}


@pytest.fixture(scope="module")
def main_config() -> dict:
    return dict(load_checkpoint(HNR_DIR / "hnr_small.pt", expected_model="hnr").config)


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_hnr_checkpoint(name, main_config):
    path = HNR_DIR / name
    ckpt = load_checkpoint(path, expected_model="hnr")
    assert ckpt.extra["clip_sha256"] == clip_file_sha256("synthetic"), (
        f"{path} was trained against another CLIP file: retrain it (assets/hnr/README.md)"
    )
    assert ckpt.state["step"] == 2093 and ckpt.state["stats"]
    diff = {k: v for k, v in ckpt.config.items() if main_config.get(k) != v}
    assert diff == SHIPPED[name]


def test_shipped_hnr_v3_belongs_to_clip_v2_and_differs_only_as_its_note_says(main_config):
    """hnr_small_v3.pt: the small config with the 16 densest samples per ray, 11,000 steps,
    64,049 future views, against CLIP version 2."""
    clip_v2 = HNR_DIR.parent / "clip" / "synthetic_clip_v2.pt"
    ckpt = load_checkpoint(HNR_DIR / "hnr_small_v3.pt", expected_model="hnr")
    assert ckpt.extra["clip_sha256"] == clip_file_sha256(str(clip_v2))
    assert ckpt.extra["clip_sha256"] != clip_file_sha256("synthetic")
    assert ckpt.state["step"] == 11000 and int(ckpt.state["stats"]["n_views"]) >= 60000
    diff = {k: v for k, v in ckpt.config.items() if main_config.get(k) != v}
    assert diff == {"densest_per_ray": 16}


def test_shipped_hnr_v4_continues_v3_on_reachable_views():
    """hnr_small_v4.pt: v3's config and CLIP, two stages of 1,500 steps on reachable future
    views (stage 2 from stage 1, stage 1 from v3), the chain recorded by SHA-256."""
    import json

    v4 = load_checkpoint(HNR_DIR / "hnr_small_v4.pt", expected_model="hnr")
    v3 = load_checkpoint(HNR_DIR / "hnr_small_v3.pt", expected_model="hnr")
    assert v4.config == v3.config
    assert v4.extra["clip_sha256"] == v3.extra["clip_sha256"]
    stage1 = json.loads((HNR_DIR / "v4" / "stage1.config.json").read_text())["pretrain"]
    stage2 = json.loads((HNR_DIR / "v4" / "stage2.config.json").read_text())["pretrain"]
    assert stage1["init"] == "assets/hnr/hnr_small_v3.pt" and stage1["lr"] == 3e-4
    assert stage2["lr"] == 1e-4 and stage1["future_views"] == stage2["future_views"] == "reachable"
    assert v4.extra["pretrain_config"] == stage2 and v4.state["step"] == stage2["steps"] == 1500
    # stage 1 itself is not shipped: v4 records its SHA-256 and step
    assert len(v4.extra["init_sha256"]) == 64 and v4.extra["init_step"] == 1500


@pytest.mark.parametrize(
    "name, flag",
    [
        ("hnr_small_no_pos_v3.pt", {"use_pos_embedding": False}),
        ("hnr_small_k6_v3.pt", {"k_neighbors": 6}),
    ],
)
def test_shipped_v3_ablations_differ_from_v3_only_in_their_flag(name, flag):
    """The ablations at v3's scale: v3's recipe (CLIP version 2, 11,000 steps, 64,049 future
    views) trained from scratch with one flag changed, its config shipped beside it."""
    import json

    v3 = load_checkpoint(HNR_DIR / "hnr_small_v3.pt", expected_model="hnr")
    ckpt = load_checkpoint(HNR_DIR / "ablations" / name, expected_model="hnr")
    assert ckpt.extra["clip_sha256"] == v3.extra["clip_sha256"]
    assert ckpt.state["step"] == 11000
    assert int(ckpt.state["stats"]["n_views"]) == int(v3.state["stats"]["n_views"])
    diff = {k: v for k, v in ckpt.config.items() if v3.config.get(k) != v}
    assert diff == flag
    arm = name.removeprefix("hnr_small_").removesuffix("_v3.pt")
    shipped = json.loads((HNR_DIR / "ablations" / "v3" / f"{arm}.config.json").read_text())
    assert ckpt.extra["pretrain_config"] == shipped["pretrain"]
    assert shipped["pretrain"]["init"] is None


@pytest.mark.parametrize("variant", ["single_view", "gt_lookahead", "hnr_lookahead"])
def test_default_policies_load_with_their_clip_and_hnr_without_notes_on_settings(variant):
    """vln-navigate's and vln-eval's defaults: the policies at scale, CLIP version 2 (the one
    HNR version 3 predicts), the waypoint predictor; nothing retired, unknown or substituted."""
    from vln_policy.checkpoints import DEFAULT_CLIP, DEFAULT_HNR, load_setup
    from vln_policy.cli.common import DEFAULT_WAYPOINTS

    setup = load_setup(variant, None, DEFAULT_WAYPOINTS, None, None)
    assert Path(setup.clip_spec).resolve() == DEFAULT_CLIP.resolve()
    assert setup.policy_path is not None and setup.policy_path.parent.name == "v2"
    assert setup.config.variant == variant and setup.config.waypoint_source == "predictor"
    assert not [n for n in setup.notes if "MISSING" in n or "ignoring" in n or "note:" in n]
    assert (setup.models.hnr is not None) == (variant == "hnr_lookahead")
    if variant == "hnr_lookahead":
        assert any(str(DEFAULT_HNR) in n for n in setup.notes)


def test_default_clip_spec_is_version_2_and_synthetic_stays_version_1():
    """``synthetic_v2`` (the default spec) names the file HNR version 3 was trained against;
    ``synthetic`` keeps naming version 1, which the version-1 checkpoints record."""
    from hnr_taichi.clip import DEFAULT_CLIP_SPEC, load_clip, synthetic_clip_path

    clip_dir = HNR_DIR.parent / "clip"
    assert DEFAULT_CLIP_SPEC == "synthetic_v2"
    assert synthetic_clip_path("synthetic_v2") == clip_dir / "synthetic_clip_v2.pt"
    assert synthetic_clip_path() == clip_dir / "synthetic_clip.pt"
    v3 = load_checkpoint(HNR_DIR / "hnr_small_v3.pt", expected_model="hnr")
    assert clip_file_sha256(DEFAULT_CLIP_SPEC) == v3.extra["clip_sha256"]
    assert load_clip().spec == "synthetic_v2"
    with pytest.raises(ValueError, match="spec: expected one of"):
        synthetic_clip_path("synthetic_v9")
