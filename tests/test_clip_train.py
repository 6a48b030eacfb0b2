"""Tests of the synthetic CLIP's training: captions, shards, fast encoders, exact resume."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from helpers import tiny_clip_data

from hnr_taichi.checkpoint import load_checkpoint
from hnr_taichi.clip import load_clip
from hnr_taichi.clip.configs import build_clip_model
from hnr_taichi.clip.train import (
    KIND_OBJECT,
    KIND_REGION,
    KIND_VIEW,
    DataConfig,
    EvalConfig,
    ObjectInfo,
    SampleShard,
    TrainConfig,
    _colour_category_scores,
    _fill,
    _shard_problem,
    _top1,
    caption_object,
    caption_region,
    caption_view,
    contrastive_loss,
    encode_image_fast,
    encode_text_fast,
    main,
    main_object,
    object_phrase,
    read_shard,
    tiny_clip_config,
    train,
    write_shard,
)

OBJECTS = {
    3: ObjectInfo("sofa", "blue", "living room"),
    5: ObjectInfo("coffee table", "white", "living room"),
    8: ObjectInfo("armchair", "orange", "living room"),
}
ROOMS = {0: "living room", 1: "kitchen"}


def _id_maps() -> tuple[np.ndarray, np.ndarray]:
    object_id = np.full((10, 10), -1, np.int32)
    object_id[:5, :8] = 3  # 40 px sofa
    object_id[6:8, :] = 5  # 20 px table
    object_id[9, 0] = 8  # 1 px armchair: below min_fraction 0.05
    room_id = np.zeros((10, 10), np.int32)
    room_id[9] = 1  # 10 px of the kitchen
    room_id[0, :] = -1
    return object_id, room_id


def test_captions_from_hand_made_id_map():
    object_id, room_id = _id_maps()
    assert main_object(object_id) == 3
    assert main_object(object_id, min_fraction=0.5) is None
    assert main_object(object_id[6:8]) == 5
    assert main_object(np.full((4, 4), -1)) is None
    seen = set()
    for seed in range(40):
        rng = np.random.default_rng(seed)
        text = caption_view(object_id, room_id, OBJECTS, ROOMS, rng, min_fraction=0.05)
        seen.add(text)
        assert "living room" in text  # most pixels with a known room
        assert "a blue sofa" in text  # the largest object is always named first
        assert "armchair" not in text  # too small to be named
        assert "kitchen" not in text
    assert "a view of a living room with a blue sofa and a white coffee table" in seen
    assert "a blue sofa in the living room" in seen
    empty = caption_view(
        np.full((4, 4), -1), np.ones((4, 4)), OBJECTS, ROOMS, np.random.default_rng(0)
    )
    assert empty in ("a view of a kitchen", "an empty kitchen")
    assert object_phrase(OBJECTS[8]) == "an orange armchair"
    assert object_phrase(OBJECTS[8], colour=False) == "an armchair"
    texts = {caption_object(OBJECTS[3], np.random.default_rng(s)) for s in range(60)}
    assert texts == {
        "a blue sofa",
        "a photo of a sofa",
        "a photo of a blue sofa",
        "a blue sofa in the living room",
        "a sofa in the living room",
        "a sofa",
    }
    assert "kitchen" in caption_region(None, "kitchen", np.random.default_rng(0))
    assert "coffee table" in caption_region(OBJECTS[5], "kitchen", np.random.default_rng(0))


def test_shard_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    shard = SampleShard(
        images=rng.integers(0, 256, (3, 8, 8, 3), dtype=np.uint8),
        captions=["a blue sofa", "part of the kitchen", "an orange armchair in the office"],
        kind=np.array([KIND_VIEW, KIND_REGION, KIND_OBJECT], np.int8),
        category=np.array([4, -1, 7], np.int16),
        house=np.array([10, 10, 11], np.int64),
    )
    path = write_shard(tmp_path / "a.npz", shard)
    back = read_shard(path)
    np.testing.assert_array_equal(back.images, shard.images)
    assert back.captions == shard.captions
    for name in ("kind", "category", "house"):
        np.testing.assert_array_equal(getattr(back, name), getattr(shard, name))
        assert getattr(back, name).dtype == getattr(shard, name).dtype
    assert back.boxes is None and back.view_index is None
    assert [p.name for p in tmp_path.iterdir()] == ["a.npz"]  # no temporary file left behind

    with_boxes = dataclasses.replace(
        shard,
        boxes=np.array([[0, 0, 4, 4]] * 3, np.float32),
        view_index=np.array([0, 2, 1]),
        colours=["blue", "white", "orange"],
        view_rooms=["kitchen", "office", "bedroom"],
    )
    back = read_shard(write_shard(tmp_path / "b.npz", with_boxes))
    np.testing.assert_array_equal(back.boxes, with_boxes.boxes)
    np.testing.assert_array_equal(back.view_index, with_boxes.view_index)
    assert back.colours == with_boxes.colours and back.view_rooms == with_boxes.view_rooms
    assert _shard_problem(tmp_path / "b.npz") is None
    # an evaluation shard of an older version (no colours / rooms) is rendered again
    old = tmp_path / "old.npz"
    np.savez(old, **{k: v for k, v in np.load(tmp_path / "b.npz").items() if k != "colours"})
    assert "colours.npy" in _shard_problem(old)

    bad = tmp_path / "bad.npz"
    bad.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="bad.npz"):
        read_shard(bad)
    with pytest.raises(ValueError, match="path"):
        write_shard(tmp_path / "c.txt", shard)


def test_fast_encoders_match_open_clip():
    torch.manual_seed(0)
    model = build_clip_model(tiny_clip_config()).eval()
    x = torch.randn(3, 3, 64, 64)
    tokens = load_clip("random").tokenizer(["a blue sofa", "a photo of a red bed in a room", "x"])
    with torch.no_grad():
        torch.testing.assert_close(
            encode_image_fast(model, x), model.encode_image(x), rtol=1e-5, atol=1e-5
        )
        torch.testing.assert_close(
            encode_text_fast(model, tokens), model.encode_text(tokens), rtol=1e-5, atol=1e-5
        )


def test_contrastive_loss_is_clip_loss_for_distinct_captions():
    import open_clip

    gen = torch.Generator().manual_seed(0)
    img = torch.nn.functional.normalize(torch.randn(6, 8, generator=gen), dim=-1)
    txt = torch.nn.functional.normalize(torch.randn(6, 8, generator=gen), dim=-1)
    scale = torch.tensor(14.0)
    expected = open_clip.ClipLoss()(img, txt, scale)
    torch.testing.assert_close(contrastive_loss(img, txt, scale), expected, rtol=1e-6, atol=1e-6)
    ids = torch.arange(6) * 3
    torch.testing.assert_close(
        contrastive_loss(img, txt, scale, ids), expected, rtol=1e-6, atol=1e-6
    )
    # two samples with the same caption: swapping their texts leaves the loss unchanged
    ids = torch.tensor([0, 1, 1, 2, 3, 4])
    swapped = txt[[0, 2, 1, 3, 4, 5]]
    torch.testing.assert_close(
        contrastive_loss(img, swapped, scale, ids),
        contrastive_loss(img, txt, scale, ids),
        rtol=1e-6,
        atol=1e-6,
    )
    assert not torch.allclose(contrastive_loss(img, swapped, scale), expected)


def test_config_errors_name_the_argument():
    with pytest.raises(ValueError, match="n_train_houses"):
        DataConfig(n_train_houses=0)
    with pytest.raises(ValueError, match="heldout_seed_start"):
        DataConfig(train_seed_start=0, n_train_houses=10, heldout_seed_start=5)
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=1)
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(precision="fp16")
    with pytest.raises(ValueError, match="prompt"):
        EvalConfig(prompt="a photo")


class _Interrupt(Exception):
    pass


def test_train_resume_is_exact(tmp_path):
    data = tiny_clip_data(tmp_path / "cache")
    base = TrainConfig(
        data=data,
        model="tiny",
        steps=6,
        batch_size=8,
        warmup_steps=2,
        checkpoint_every=3,
        log_every=1,
        precision="fp32",
        evaluate=False,
    )
    full = dataclasses.replace(base, run_dir=str(tmp_path / "full"), evaluate=True)
    summary = train(full)
    assert summary["steps_done"] == 6 and np.isfinite(summary["final_loss"])
    assert 0.0 <= summary["zero_shot"]["top1"] <= summary["zero_shot"]["top5"] <= 1.0
    assert 0.0 <= summary["zero_shot"]["colour_category"]["top1"] <= 1.0
    assert (
        summary["zero_shot"]["room"]["n"] > 0 and 0.0 <= summary["zero_shot"]["room"]["top1"] <= 1.0
    )
    for name in ("config.json", "versions.json", "log.jsonl", "eval.json", "checkpoint.pt"):
        assert (tmp_path / "full" / name).is_file(), name
    exported = load_clip(summary["output"])  # the exported model loads as a CLIP
    assert exported.config == tiny_clip_config()

    def stop_at_3(record):
        if record["step"] == 3:
            raise _Interrupt

    split = dataclasses.replace(base, run_dir=str(tmp_path / "split"))
    with pytest.raises(_Interrupt):
        train(split, progress=stop_at_3)
    assert load_checkpoint(tmp_path / "split" / "checkpoint.pt").state["step"] == 3
    resumed = train(dataclasses.replace(split, resume=True))
    assert resumed["steps_done"] == 6
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    for run, evaluated in (("split", False), ("full", True)):
        acc = EventAccumulator(str(tmp_path / run / "tensorboard"))
        acc.Reload()
        tags = set(acc.Tags()["scalars"])
        assert {"loss/contrastive", "optim/lr", "throughput/images_per_s"} <= tags
        assert [e.step for e in acc.Scalars("loss/contrastive")] == [1, 2, 3, 4, 5, 6]
        assert ("eval/zero_shot_top1" in tags) == evaluated
    a = load_checkpoint(tmp_path / "full" / "checkpoint.pt").state
    b = load_checkpoint(tmp_path / "split" / "checkpoint.pt").state
    assert a["loss"] == b["loss"]
    for key, value in a["model"].items():
        torch.testing.assert_close(b["model"][key], value, rtol=0, atol=0, msg=key)

    with pytest.raises(FileNotFoundError, match="resume"):
        train(dataclasses.replace(base, run_dir=str(tmp_path / "none"), resume=True))


def test_cli_help(capsys):
    assert main(["train", "--help"]) == 0
    out = capsys.readouterr().out
    assert "--max-minutes" in out and "--resume" in out


def test_cli_bad_value_is_one_line_and_status_2(capsys):
    assert main(["export", "--checkpoint", "/nonexistent/checkpoint.pt"]) == 1
    assert capsys.readouterr().err.startswith("hnr-train-clip: error:")
    assert main(["train", "--steps", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hnr-train-clip: error:") and "steps" in err and "\n" not in err


def test_prompts_take_the_right_article():
    assert _fill(
        "a photo of a {colour} {category}", "colour", colour="orange", category="sofa"
    ) == ("a photo of an orange sofa")
    assert _fill("a photo of a {colour} {category}", "colour", colour="red", category="oven") == (
        "a photo of a red oven"
    )
    assert _fill("a view of a {room}", "room", room="office") == "a view of an office"


def test_top1_counts_hits_per_class():
    scores = torch.tensor([[0.9, 0.1], [0.2, 0.8], [0.7, 0.3]])
    report = _top1(scores, torch.tensor([0, 1, 1]), ["a", "b"])
    assert report["top1"] == pytest.approx(2 / 3)
    assert report["per_class"] == {"a": {"n": 1, "top1": 1.0}, "b": {"n": 2, "top1": 0.5}}


class _OneHotText:
    """A stand-in encoder: prompt i embeds as the i-th unit vector."""

    def __init__(self):
        self.prompts: list[str] = []

    def text_embeddings(self, prompts, normalize=True):
        self.prompts = list(prompts)
        return torch.eye(len(prompts))


def test_colour_category_scores_name_pair_and_colour():
    from hnr_taichi.world import load_catalog

    catalog = load_catalog()
    names = list(catalog.categories)
    enc = _OneHotText()
    pairs = [(c, col) for c in names for col in catalog.categories[c].colours]
    sofa = names.index("sofa")
    # crop 0: the exact pair (blue sofa); crop 1: right category, wrong colour (grey for red)
    i_blue, i_grey = pairs.index(("sofa", "blue")), pairs.index(("sofa", "grey"))
    emb = torch.zeros(2, len(pairs))
    emb[0, i_blue] = 1.0
    emb[1, i_grey] = 1.0
    labels = torch.tensor([sofa, sofa])
    report = _colour_category_scores(enc, emb, labels, ["blue", "red"], "a {colour} {category}")
    assert enc.prompts[i_blue] == "a blue sofa" and len(enc.prompts) == len(pairs)
    assert report["top1"] == 0.5 and report["n"] == 2
    assert report["colour_given_category_top1"] == 0.5
    n_sofa = len(catalog.categories["sofa"].colours)
    assert report["colour_given_category_chance"] == pytest.approx(1 / n_sofa)
