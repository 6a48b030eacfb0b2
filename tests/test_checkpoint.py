"""Tests for hnr_taichi.checkpoint: round trip, integrity, model-name check, atomic writes
(versions and git revision: tests/test_provenance.py)."""

from __future__ import annotations

import dataclasses
import random

import numpy as np
import pytest
import torch

from hnr_taichi import checkpoint as ckpt_mod
from hnr_taichi.checkpoint import (
    Checkpoint,
    is_checkpoint_file,
    load_checkpoint,
    save_checkpoint,
)


@dataclasses.dataclass(frozen=True)
class _TinyConfig:
    width: int = 8  # hidden width
    sizes: tuple[int, ...] = (2, 3)  # a tuple field survives the round trip as a tuple
    name: str = "tiny"  # a label


def _state(seed: int = 0) -> dict:
    gen = torch.Generator().manual_seed(seed)
    model = torch.nn.Linear(4, 3)
    with torch.no_grad():
        model.weight.copy_(torch.randn(3, 4, generator=gen))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model(torch.randn(2, 4, generator=gen)).sum().backward()
    opt.step()
    return {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "step": 17,
        "torch_rng": torch.get_rng_state(),
        "python_rng": random.getstate(),
        "numpy_rng": np.random.default_rng(seed).bit_generator.state,
    }


def test_round_trip_keeps_config_state_and_metadata(tmp_path):
    path = tmp_path / "sub" / "model.ckpt"
    state = _state()
    save_checkpoint(path, "hnr", _TinyConfig(), state, extra={"note": "hello"})
    loaded = load_checkpoint(path, expected_model="hnr")
    assert isinstance(loaded, Checkpoint)
    assert loaded.model_name == "hnr"
    assert loaded.config == {"width": 8, "sizes": (2, 3), "name": "tiny"}
    assert _TinyConfig(**loaded.config) == _TinyConfig()
    assert loaded.config_type.endswith("_TinyConfig")
    assert loaded.extra == {"note": "hello"}
    assert loaded.state["step"] == 17
    for key, value in state["model"].items():
        torch.testing.assert_close(loaded.state["model"][key], value, rtol=0, atol=0)
    torch.testing.assert_close(loaded.state["torch_rng"], state["torch_rng"], rtol=0, atol=0)
    assert loaded.state["python_rng"] == state["python_rng"]
    assert loaded.state["numpy_rng"] == state["numpy_rng"]
    exp_avg = state["optimizer"]["state"][0]["exp_avg"]
    torch.testing.assert_close(
        loaded.state["optimizer"]["state"][0]["exp_avg"], exp_avg, rtol=0, atol=0
    )
    assert loaded.versions["torch"] == torch.__version__
    assert "python" in loaded.versions and "hnr_taichi" in loaded.versions
    assert loaded.created.startswith("20")
    assert loaded.git_revision is None or len(loaded.git_revision) >= 7
    assert is_checkpoint_file(path)


def test_dict_config_and_no_expected_model(tmp_path):
    path = tmp_path / "c.pt"
    save_checkpoint(path, "clip", {"a": 1, "b": [1, 2]}, {"x": torch.arange(3)})
    loaded = load_checkpoint(path)
    assert loaded.config == {"a": 1, "b": [1, 2]}
    assert loaded.config_type is None
    assert torch.equal(loaded.state["x"], torch.arange(3))


@pytest.mark.parametrize("keep_fraction", [0.0, 0.001, 0.5, 0.999])
def test_truncated_file_is_refused_with_its_name(tmp_path, keep_fraction):
    path = tmp_path / "trunc.ckpt"
    save_checkpoint(path, "hnr", _TinyConfig(), _state())
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep_fraction)])
    with pytest.raises(ValueError, match="truncated or corrupted") as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("where", [10, 45, 200, -5])
def test_flipped_byte_is_detected(tmp_path, where):
    path = tmp_path / "flip.ckpt"
    save_checkpoint(path, "hnr", _TinyConfig(), _state())
    data = bytearray(path.read_bytes())
    data[where] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="truncated or corrupted") as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)


def test_wrong_model_name_names_file_and_both_models(tmp_path):
    path = tmp_path / "policy.ckpt"
    save_checkpoint(path, "policy", {}, {"step": 1})
    with pytest.raises(ValueError) as info:
        load_checkpoint(path, expected_model="hnr")
    message = str(info.value)
    assert str(path) in message and "'policy'" in message and "'hnr'" in message


def test_missing_file_and_foreign_file(tmp_path):
    missing = tmp_path / "nope.ckpt"
    with pytest.raises(FileNotFoundError, match="nope.ckpt"):
        load_checkpoint(missing)
    foreign = tmp_path / "raw.pt"
    torch.save({"weight": torch.zeros(2)}, foreign)
    with pytest.raises(ValueError, match="not an hnr_taichi checkpoint") as info:
        load_checkpoint(foreign)
    assert str(foreign) in str(info.value)
    assert not is_checkpoint_file(foreign)


def test_failure_mid_write_leaves_old_file_intact(tmp_path, monkeypatch):
    path = tmp_path / "model.ckpt"
    save_checkpoint(path, "hnr", _TinyConfig(), {"step": 1})
    before = path.read_bytes()

    def broken_save(*args, **kwargs):
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="simulated"):
        save_checkpoint(path, "hnr", _TinyConfig(), {"step": 2})
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert load_checkpoint(path).state["step"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.ckpt"]


def test_failure_while_writing_bytes_removes_temp_file(tmp_path, monkeypatch):
    path = tmp_path / "model.ckpt"
    save_checkpoint(path, "hnr", _TinyConfig(), {"step": 1})
    before = path.read_bytes()

    def broken_fsync(fd):
        raise OSError("fsync failed (simulated)")

    monkeypatch.setattr(ckpt_mod.os, "fsync", broken_fsync)
    with pytest.raises(OSError, match="simulated"):
        save_checkpoint(path, "hnr", _TinyConfig(), {"step": 2})
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.ckpt"]


def test_bad_arguments_raise_type_errors(tmp_path):
    with pytest.raises(TypeError, match="config"):
        save_checkpoint(tmp_path / "a.ckpt", "hnr", 3, {})
    with pytest.raises(TypeError, match="model_name"):
        save_checkpoint(tmp_path / "a.ckpt", "", {}, {})
    with pytest.raises(TypeError, match="state"):
        save_checkpoint(tmp_path / "a.ckpt", "hnr", {}, [1, 2])
    assert not (tmp_path / "a.ckpt").exists()


def test_untrusted_objects_need_weights_only_false(tmp_path):
    path = tmp_path / "np.ckpt"
    save_checkpoint(path, "hnr", {}, {"array": np.arange(3)})
    with pytest.raises(ValueError, match="weights_only") as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)
    loaded = load_checkpoint(path, weights_only=False)
    np.testing.assert_array_equal(loaded.state["array"], np.arange(3))


def test_written_file_is_not_private_to_the_temp_file_mode(tmp_path):
    path = tmp_path / "mode.ckpt"
    save_checkpoint(path, "hnr", {}, {})
    from hnr_taichi import files

    assert path.stat().st_mode & 0o777 == files._DEFAULT_MODE
