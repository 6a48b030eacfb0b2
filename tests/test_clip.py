"""Tests for hnr_taichi.clip: grid encoder, embeddings, weights loading (random weights only)."""

from __future__ import annotations

import copy
import threading

import pytest
import torch
import torch.nn.functional as F

from hnr_taichi.checkpoint import save_checkpoint
from hnr_taichi.clip import (
    SYNTHETIC_CLIP_CONFIG,
    ClipEncoder,
    ClipEncoderConfig,
    ClipWeightsUnavailableError,
    bf16_supported,
    build_clip_model,
    clip_parameter_count,
    estimated_file_size,
    grid_cell_boxes,
    infer_clip_config,
    load_clip,
    random_clip,
    save_clip,
    synthetic_clip_config,
)
from hnr_taichi.clip import weights as weights_mod

TINY_CONFIG = {
    "embed_dim": 32,
    "vision_cfg": {
        "image_size": 64,
        "patch_size": 16,
        "width": 64,
        "layers": 1,
        "head_width": 32,
        "pool_type": "avg",
    },
    "text_cfg": {"context_length": 16, "vocab_size": 49408, "width": 32, "heads": 1, "layers": 1},
}


@pytest.fixture(scope="module")
def encoder() -> ClipEncoder:
    return ClipEncoder(random_clip(seed=0))


@pytest.fixture(scope="module")
def views() -> torch.Tensor:
    gen = torch.Generator().manual_seed(1)
    return torch.randint(0, 256, (3, 224, 224, 3), dtype=torch.uint8, generator=gen)


# ----------------------------------------------------------------------------- grid


def test_synthetic_config_gives_7x7x512_grid(encoder, views):
    assert encoder.grid_size == (7, 7)
    assert encoder.patch_size == (32, 32)
    assert encoder.embed_dim == 512
    out = encoder.encode_views(views)
    assert out.grid.shape == (3, 7, 7, 512)
    assert out.embedding.shape == (3, 512)
    assert out.grid.dtype == torch.float32
    assert torch.isfinite(out.grid).all()
    torch.testing.assert_close(encoder.grid_features(views), out.grid, rtol=0, atol=0)


def test_pooled_cls_path_equals_encode_image(encoder, views):
    out = encoder.encode_views(views)
    with torch.no_grad():
        reference = encoder.model.encode_image(encoder.preprocess(views))
    torch.testing.assert_close(out.embedding, reference, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(encoder.image_embeddings(views), reference, rtol=1e-5, atol=1e-5)


def test_grid_equals_open_clip_output_tokens_projected(encoder, views):
    grid = encoder.grid_features(views)
    visual = encoder.visual
    visual.output_tokens = True
    try:
        with torch.no_grad():
            _, tokens = visual(encoder.preprocess(views))
    finally:
        visual.output_tokens = False
    expected = (tokens @ visual.proj).reshape(3, 7, 7, 512)
    torch.testing.assert_close(grid, expected, rtol=1e-5, atol=1e-5)


def test_grid_matches_hand_computation_with_identity_blocks(views):
    """With every residual branch zeroed, a cell's feature is a function of its own patch only:
    ln_post(ln_pre(conv(patch) + pos)) @ proj, which pins the row-major H x W ordering."""
    clip = random_clip(seed=3)
    with torch.no_grad():
        for block in clip.model.visual.transformer.resblocks:
            for linear in (block.attn.out_proj, block.mlp.c_proj):
                linear.weight.zero_()
                linear.bias.zero_()
    enc = ClipEncoder(clip)
    grid = enc.grid_features(views[:1])
    visual = enc.visual
    x = enc.preprocess(views[:1])[0]
    width = visual.conv1.weight.shape[0]
    for h, w in [(0, 0), (0, 6), (6, 0), (2, 5), (6, 6)]:
        patch = x[:, h * 32 : (h + 1) * 32, w * 32 : (w + 1) * 32]
        token = torch.einsum("cij,ocij->o", patch, visual.conv1.weight)
        token = token + visual.positional_embedding[1 + h * 7 + w]
        token = F.layer_norm(token, (width,), visual.ln_pre.weight, visual.ln_pre.bias)
        token = F.layer_norm(token, (width,), visual.ln_post.weight, visual.ln_post.bias)
        torch.testing.assert_close(grid[0, h, w], token @ visual.proj, rtol=1e-4, atol=1e-4)


def test_grid_size_follows_patch_and_image_size_and_avg_pool_is_grid_mean():
    enc = ClipEncoder(random_clip(TINY_CONFIG, seed=0))
    assert enc.grid_size == (4, 4) and enc.embed_dim == 32
    gen = torch.Generator().manual_seed(2)
    images = torch.rand(2, 100, 80, 3, generator=gen)  # resized to 64 x 64
    out = enc.encode_views(images)
    assert out.grid.shape == (2, 4, 4, 32)
    torch.testing.assert_close(out.grid.mean(dim=(1, 2)), out.embedding, rtol=1e-5, atol=1e-5)


def test_uint8_and_float_inputs_agree_and_resize_is_torch_bicubic(encoder, views):
    small = views[:, ::2, ::2].contiguous()  # 112 x 112
    as_float = small.float() / 255.0
    torch.testing.assert_close(
        encoder.preprocess(small), encoder.preprocess(as_float), rtol=0, atol=1e-6
    )
    manual = F.interpolate(
        as_float.permute(0, 3, 1, 2), size=(224, 224), mode="bicubic", antialias=True
    ).clamp(0, 1)
    mean = torch.tensor(SYNTHETIC_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(SYNTHETIC_STD).view(1, 3, 1, 1)
    torch.testing.assert_close(encoder.preprocess(small), (manual - mean) / std, rtol=0, atol=1e-5)


SYNTHETIC_MEAN = (0.48145466, 0.4578275, 0.40821073)
SYNTHETIC_STD = (0.26862954, 0.26130258, 0.27577711)


def test_batching_does_not_change_results(views):
    one = ClipEncoder(random_clip(seed=0), batch_size=1).encode_views(views)
    many = ClipEncoder(random_clip(seed=0), batch_size=64).encode_views(views)
    torch.testing.assert_close(one.grid, many.grid, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(one.embedding, many.embedding, rtol=1e-4, atol=1e-4)


def test_empty_batch_gives_empty_outputs(encoder):
    out = encoder.encode_views(torch.zeros(0, 224, 224, 3, dtype=torch.uint8))
    assert out.grid.shape == (0, 7, 7, 512) and out.embedding.shape == (0, 512)
    assert encoder.text_embeddings([]).shape == (0, 512)


def test_normalize_gives_unit_vectors(encoder, views):
    out = encoder.encode_views(views, normalize=True)
    torch.testing.assert_close(out.embedding.norm(dim=-1), torch.ones(3), rtol=0, atol=1e-5)
    torch.testing.assert_close(out.grid.norm(dim=-1), torch.ones(3, 7, 7), rtol=0, atol=1e-5)


@pytest.mark.skipif(not bf16_supported("cpu"), reason="CPU without bf16 matrix instructions")
def test_bf16_autocast_is_close_to_fp32(views):
    fp32 = ClipEncoder(random_clip(seed=0)).encode_views(views)
    bf16 = ClipEncoder(random_clip(seed=0), precision="bf16").encode_views(views)
    assert bf16.grid.dtype == torch.float32
    cos = F.cosine_similarity(bf16.grid.reshape(-1, 512), fp32.grid.reshape(-1, 512), dim=-1)
    assert cos.min() > 0.99
    assert not torch.equal(bf16.grid, fp32.grid)  # autocast really ran in bf16


# ----------------------------------------------------------------------------- crops


def test_crop_embedding_equals_embedding_of_cropped_resized_image(encoder, views):
    boxes = torch.tensor([[10, 20, 74, 100], [0, 0, 224, 224], [100.4, 50.0, 131.2, 81.9]])
    view_index = torch.tensor([1, 2, 0])
    crops = encoder.crop_embeddings(views, boxes, view_index)
    assert crops.shape == (3, 512)
    first = encoder.image_embeddings(views[1:2, 20:100, 10:74])
    whole = encoder.image_embeddings(views[2:3])
    rounded = encoder.image_embeddings(views[0:1, 50:82, 100:132])  # rounded outward
    torch.testing.assert_close(crops[0], first[0], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(crops[1], whole[0], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(crops[2], rounded[0], rtol=1e-4, atol=1e-4)
    assert not torch.allclose(crops[0], crops[1], atol=1e-3)


def test_grid_cell_boxes_are_row_major_cells():
    boxes = grid_cell_boxes(224, 224, 7, 7)
    assert boxes.shape == (49, 4)
    torch.testing.assert_close(boxes[0], torch.tensor([0.0, 0.0, 32.0, 32.0]))
    torch.testing.assert_close(boxes[1], torch.tensor([32.0, 0.0, 64.0, 32.0]))  # next column
    torch.testing.assert_close(boxes[7], torch.tensor([0.0, 32.0, 32.0, 64.0]))  # next row
    torch.testing.assert_close(boxes[48], torch.tensor([192.0, 192.0, 224.0, 224.0]))


def test_bad_boxes_are_refused(encoder, views):
    with pytest.raises(ValueError, match="inside"):
        encoder.crop_embeddings(views, torch.tensor([[0, 0, 300, 10]]), torch.tensor([0]))
    with pytest.raises(ValueError, match="non-empty"):
        encoder.crop_embeddings(views, torch.tensor([[5, 5, 5, 10]]), torch.tensor([0]))
    with pytest.raises(ValueError, match="view_index"):
        encoder.crop_embeddings(views, torch.tensor([[0, 0, 10, 10]]))
    with pytest.raises(ValueError, match=r"\[0, 3\)"):
        encoder.crop_embeddings(views, torch.tensor([[0, 0, 10, 10]]), torch.tensor([3]))
    with pytest.raises(ValueError, match=r"\[n_boxes, 4\]"):
        encoder.crop_embeddings(views, torch.tensor([[0, 0, 10]]), torch.tensor([0]))


# ----------------------------------------------------------------------------- text


def test_text_embeddings_shape_and_token_features_consistency(encoder):
    texts = ["walk past the blue sofa in the living room", "stop", "turn left at the door"]
    emb = encoder.text_embeddings(texts)
    assert emb.shape == (3, 512)
    feats = encoder.text_token_features(texts)
    n_tokens = feats.tokens.shape[1]
    assert feats.features.shape == (3, n_tokens, 128)  # D_text = text width
    assert feats.mask.shape == (3, n_tokens) and feats.mask.dtype == torch.bool
    lengths = feats.mask.sum(dim=1)
    assert int(lengths.max()) == n_tokens and int(lengths[1]) == 3  # <sot> stop <eot>
    assert n_tokens < encoder.context_length
    projected = encoder.text_token_features(texts, project=True)
    eot = projected.tokens.argmax(dim=-1)
    torch.testing.assert_close(projected.features[torch.arange(3), eot], emb, rtol=1e-4, atol=1e-4)


def test_token_features_do_not_depend_on_the_batch(encoder):
    alone = encoder.text_token_features(["stop"])
    together = encoder.text_token_features(["stop", "walk down the long hallway to the kitchen"])
    torch.testing.assert_close(
        together.features[0, :3], alone.features[0, :3], rtol=1e-4, atol=1e-4
    )


def test_bad_texts_are_refused(encoder):
    with pytest.raises(TypeError, match="single str"):
        encoder.text_embeddings("a sofa")
    with pytest.raises(TypeError, match="sequence of str"):
        encoder.text_embeddings(["a sofa", 3])


# ----------------------------------------------------------------------------- bad images


@pytest.mark.parametrize(
    ("images", "error", "match"),
    [
        (torch.zeros(2, 224, 224, 3, dtype=torch.int64), TypeError, "uint8"),
        (torch.zeros(2, 224, 224, 3, dtype=torch.bool), TypeError, "dtype"),
        (torch.zeros(224, 224, 3, dtype=torch.uint8), ValueError, r"images\[None\]"),
        (torch.zeros(2, 3, 224, 224, dtype=torch.uint8), ValueError, r"\[n_views, H, W, 3\]"),
        (torch.full((1, 224, 224, 3), 255.0), ValueError, r"\[0, 1\]"),
        (torch.full((1, 224, 224, 3), float("nan")), ValueError, r"\[0, 1\]"),
        ([[1, 2, 3]], TypeError, "torch.Tensor"),
    ],
)
def test_bad_images_are_refused(encoder, images, error, match):
    with pytest.raises(error, match=match):
        encoder.encode_views(images)


def test_encoder_config_is_validated():
    with pytest.raises(ValueError, match="precision"):
        ClipEncoderConfig(precision="fp16")
    with pytest.raises(ValueError, match="batch_size"):
        ClipEncoderConfig(batch_size=0)
    with pytest.raises(ValueError, match="spec"):
        ClipEncoderConfig(spec="")
    with pytest.raises(TypeError, match="LoadedClip"):
        ClipEncoder(object())


def test_encoder_from_config_with_random_weights():
    enc = ClipEncoder.from_config(ClipEncoderConfig(spec="random", seed=5, batch_size=2))
    assert enc.batch_size == 2 and enc.spec == "random" and enc.grid_size == (7, 7)


# ----------------------------------------------------------------------------- weights


def test_random_weights_are_seeded_and_leave_global_rng_alone():
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a = random_clip(seed=7).model.visual.proj
    b = random_clip(seed=7).model.visual.proj
    c = random_clip(seed=8).model.visual.proj
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert torch.equal(torch.get_rng_state(), before)


def test_parameter_count_and_file_size_of_synthetic_config():
    counts = clip_parameter_count()
    model = build_clip_model(synthetic_clip_config())
    assert counts["total"] == sum(p.numel() for p in model.parameters())
    assert counts["visual"] == sum(p.numel() for p in model.visual.parameters())
    assert estimated_file_size(half=True) <= 40e6
    assert (
        SYNTHETIC_CLIP_CONFIG["vision_cfg"]["image_size"]
        // (SYNTHETIC_CLIP_CONFIG["vision_cfg"]["patch_size"])
        == 7
    )


def test_save_clip_round_trip_through_load_clip(tmp_path, views):
    clip = random_clip(seed=4)
    path = tmp_path / "clip.ckpt"
    save_clip(path, clip.model, clip.config, half=True, extra={"note": "test"})
    loaded = load_clip(str(path))
    assert loaded.source == str(path) and loaded.config == clip.config
    own = clip.model.state_dict()
    for key, value in loaded.model.state_dict().items():
        assert value.dtype == own[key].dtype
        torch.testing.assert_close(value, own[key].half().to(own[key].dtype), rtol=0, atol=0)
    a = ClipEncoder(clip).image_embeddings(views[:1])
    b = ClipEncoder(loaded).image_embeddings(views[:1])
    assert F.cosine_similarity(a, b).item() > 0.999


@pytest.mark.parametrize("wrap", ["plain", "state_dict_key", "module_prefix"])
def test_raw_open_clip_state_dict_loads_with_inferred_config(tmp_path, views, wrap):
    clip = random_clip(seed=6)
    state = clip.model.state_dict()
    if wrap == "state_dict_key":
        state = {"state_dict": state, "epoch": 3}
    elif wrap == "module_prefix":
        state = {f"module.{k}": v for k, v in state.items()}
    path = tmp_path / "raw.pt"
    torch.save(state, path)
    loaded = load_clip(str(path))
    assert loaded.config == synthetic_clip_config()
    torch.testing.assert_close(
        ClipEncoder(loaded).encode_views(views[:1]).grid,
        ClipEncoder(clip).encode_views(views[:1]).grid,
        rtol=0,
        atol=0,
    )


def test_infer_config_of_another_shape():
    model = build_clip_model(TINY_CONFIG)
    cfg = infer_clip_config(model.state_dict())
    assert cfg["vision_cfg"]["image_size"] == 64 and cfg["vision_cfg"]["patch_size"] == 16
    assert cfg["vision_cfg"]["width"] == 64 and cfg["vision_cfg"]["layers"] == 1
    assert cfg["text_cfg"]["context_length"] == 16 and cfg["embed_dim"] == 32
    with pytest.raises(ValueError, match="missing"):
        infer_clip_config({"foo": torch.zeros(1)})


def test_missing_checkpoint_file_names_it(tmp_path):
    missing = tmp_path / "no_such_clip.pt"
    with pytest.raises(FileNotFoundError, match="no_such_clip.pt"):
        load_clip(str(missing))
    with pytest.raises(FileNotFoundError, match="no_such_clip.pt"):
        load_clip(f"ViT-B-32:{missing}")


def test_unreadable_or_foreign_checkpoint_is_a_clear_error(tmp_path):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"this is not a checkpoint at all")
    with pytest.raises(ValueError, match="unreadable") as info:
        load_clip(str(garbage))
    assert str(garbage) in str(info.value)
    other = tmp_path / "hnr.ckpt"
    save_checkpoint(other, "hnr", {}, {"model": {}})
    with pytest.raises(ValueError, match="'hnr'") as info:
        load_clip(str(other))
    assert "'clip'" in str(info.value) and str(other) in str(info.value)
    wrong = tmp_path / "wrong.pt"
    torch.save({"weight": torch.zeros(3)}, wrong)
    with pytest.raises(ValueError, match="not an open_clip ViT CLIP") as info:
        load_clip(str(wrong))
    assert str(wrong) in str(info.value)


def test_checkpoint_that_does_not_fit_names_the_file(tmp_path):
    clip = random_clip(seed=0)
    state = clip.model.state_dict()
    bad_cfg = copy.deepcopy(clip.config)
    bad_cfg["text_cfg"]["layers"] = 2
    path = tmp_path / "mismatch.ckpt"
    save_checkpoint(path, "clip", {"open_clip_config": bad_cfg}, {"model": state})
    with pytest.raises(ValueError, match="does not fit") as info:
        load_clip(str(path))
    assert str(path) in str(info.value)


def test_unknown_tag_arch_and_spec_are_value_errors():
    with pytest.raises(ValueError, match="openai"):  # lists the known tags
        load_clip("ViT-B-32:no_such_tag")
    with pytest.raises(ValueError, match="unknown open_clip architecture"):
        load_clip("ViT-Q-99:openai")
    with pytest.raises(ValueError, match="spec must be"):
        load_clip("no-such-thing")
    with pytest.raises(ValueError, match="random:ViT-B-32"):
        load_clip("ViT-B-32")
    with pytest.raises(TypeError, match="spec"):
        load_clip(3)


def test_missing_synthetic_checkpoint_says_how_to_create_it(tmp_path, monkeypatch):
    monkeypatch.setenv("HNR_TAICHI_ASSETS", str(tmp_path))
    with pytest.raises(FileNotFoundError) as info:
        load_clip("synthetic")
    message = str(info.value)
    assert str(tmp_path / "clip" / "synthetic_clip.pt") in message
    assert "train" in message and "save_clip" in message


def test_synthetic_spec_loads_a_shipped_file(tmp_path, monkeypatch, views):
    clip = random_clip(seed=9)
    save_clip(tmp_path / "clip" / "synthetic_clip.pt", clip.model, clip.config)
    monkeypatch.setenv("HNR_TAICHI_ASSETS", str(tmp_path))
    loaded = load_clip("synthetic")
    assert loaded.spec == "synthetic"
    assert ClipEncoder(loaded).encode_views(views[:1]).grid.shape == (1, 7, 7, 512)


def test_uncached_pretrained_tag_fails_fast_offline(monkeypatch):
    """Offline, an uncached tag is an error at once: no reachability probe, no download."""
    monkeypatch.setattr(weights_mod, "_cached_pretrained_file", lambda cfg: (None, ["cache"]))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    network = []
    monkeypatch.setattr(weights_mod, "_reachable", lambda host, *a, **k: network.append(host))
    monkeypatch.setattr(
        weights_mod.open_clip, "create_model", lambda *a, **k: network.append("download")
    )
    with pytest.raises(ClipWeightsUnavailableError, match="offline") as info:
        load_clip("ViT-B-32:openai")
    assert network == []
    assert "ViT-B-32:openai" in str(info.value)


def test_uncached_pretrained_tag_fails_fast_without_network(monkeypatch):
    monkeypatch.setattr(weights_mod, "_cached_pretrained_file", lambda cfg: (None, ["cache"]))
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("HNR_TAICHI_OFFLINE", raising=False)
    for proxy in ("HTTPS_PROXY", "https_proxy", "ALL_PROXY"):
        monkeypatch.delenv(proxy, raising=False)
    probed = []
    monkeypatch.setattr(weights_mod, "_reachable", lambda host, *a, **k: probed.append(host))
    with pytest.raises(ClipWeightsUnavailableError, match="cannot be reached"):
        load_clip("ViT-B-32:openai")
    assert probed == ["huggingface.co"]


def test_reachable_probe_is_bounded_in_time(monkeypatch):
    """A connection that never answers: the probe passes its timeout to the connection, gives
    up waiting for it and says unreachable while the attempt is still pending."""
    release, attempts, finished = threading.Event(), [], []

    def hanging(address, timeout=None):
        attempts.append((address, timeout))
        release.wait(60)
        finished.append(address)
        raise OSError("no answer")

    monkeypatch.setattr(weights_mod.socket, "create_connection", hanging)
    try:
        assert weights_mod._reachable("example.org", timeout=0.05) is False
        assert attempts == [(("example.org", 443), 0.05)]
        assert finished == []  # it did not wait for the connection attempt to end
    finally:
        release.set()
