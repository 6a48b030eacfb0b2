"""HNR pre-training: config validation, determinism, exact resume, run files, 2-process DDP."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import pytest
import torch
from helpers import TINY_PRETRAIN, tiny_pretrain_cfg

from hnr_taichi import load_checkpoint
from hnr_taichi.model import HNR
from hnr_taichi.pretrain import (
    CHECKPOINT_NAME,
    PretrainConfig,
    export_model,
    pretrain,
)


@pytest.fixture(scope="module")
def encoder(pretrain_encoder):
    return pretrain_encoder


_cfg = tiny_pretrain_cfg


def _params(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("steps", -1, "steps"),
        ("model", "huge", "model"),
        ("max_move", 0.5, "max_move"),
        ("rgbd_resolution", 5, "rgbd_resolution"),
        ("n_candidates", 0, "n_candidates"),
        ("time_budget_min", -1.0, "time_budget_min"),
        ("lr", float("nan"), "lr"),
        ("max_samples_per_ray", 0, "max_samples_per_ray"),
    ],
)
def test_config_errors_name_the_field(field, value, match):
    with pytest.raises((ValueError, TypeError), match=match):
        PretrainConfig(**{field: value})


def test_sample_cap_reaches_the_model_config():
    assert PretrainConfig().model_config().max_samples_per_ray is None
    assert PretrainConfig(max_samples_per_ray=24).model_config().max_samples_per_ray == 24


def test_training_is_deterministic_and_writes_run_files(tmp_path, encoder):
    a = pretrain(_cfg(tmp_path, "a"), encoder=encoder)
    b = pretrain(_cfg(tmp_path, "b"), encoder=encoder)
    assert a.step == b.step == 3
    _assert_same(_params(a.model), _params(b.model))
    before = HNR(a.model.cfg)
    changed = any(
        not torch.equal(p, before.state_dict()[k]) for k, p in a.model.state_dict().items()
    )
    assert changed
    run = tmp_path / "a"
    config = json.loads((run / "config.json").read_text())
    assert config["pretrain"]["steps"] == 3 and config["model"]["n_samples"] == 24
    versions = json.loads((run / "versions.json").read_text())
    assert "torch" in versions["versions"] and "git_revision" in versions
    records = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3]
    assert all(r["views_per_s"] > 0 and r["total"] > 0 for r in records)
    loaded = HNR.load(run / CHECKPOINT_NAME)
    _assert_same(_params(loaded), _params(a.model))
    small = export_model(run / CHECKPOINT_NAME, tmp_path / "small.pt", note="test")
    assert small.stat().st_size < (run / CHECKPOINT_NAME).stat().st_size
    _assert_same(_params(HNR.load(small)), _params(a.model))
    exported = load_checkpoint(small, expected_model="hnr")
    assert exported.extra["note"] == "test" and exported.extra["clip"] == "random"
    assert exported.state["stats"]["mean_view_embedding"].shape == (512,)
    assert 3 <= exported.state["stats"]["n_views"] <= 6  # 1-2 future views per step


def test_resume_continues_exactly(tmp_path, encoder):
    full = pretrain(_cfg(tmp_path, "full", steps=4), encoder=encoder)
    half = pretrain(_cfg(tmp_path, "half", steps=2), encoder=encoder)
    assert half.step == 2
    resumed = pretrain(_cfg(tmp_path, "half", steps=4, resume=True), encoder=encoder)
    assert resumed.step == 4
    _assert_same(_params(full.model), _params(resumed.model))
    steps = [
        json.loads(line)["step"]
        for line in (tmp_path / "half" / "log.jsonl").read_text().splitlines()
    ]
    assert steps == [1, 2, 3, 4]
    # TensorBoard beside the JSONL: the same steps, once each, with lr and throughput
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "half" / "tensorboard"))
    acc.Reload()
    assert {"loss/total", "loss/region", "optim/lr", "throughput/views_per_s"} <= set(
        acc.Tags()["scalars"]
    )
    assert [e.step for e in acc.Scalars("loss/total")] == [1, 2, 3, 4]
    assert acc.Scalars("optim/lr")[0].value == pytest.approx(1e-3)


def test_resume_without_checkpoint_is_an_error(tmp_path, encoder):
    with pytest.raises(FileNotFoundError, match="resume"):
        pretrain(_cfg(tmp_path, "none", resume=True), encoder=encoder)


def test_time_budget_stops_and_checkpoints(tmp_path, encoder):
    result = pretrain(_cfg(tmp_path, "budget", steps=50, time_budget_min=1e-6), encoder=encoder)
    assert result.stopped_by_budget and result.step == 1
    assert (tmp_path / "budget" / CHECKPOINT_NAME).is_file()


def _ddp_worker(rank: int, world: int, port: int, cfg_dict: dict, out: str) -> None:
    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world)
    )
    import torch.distributed as dist

    import hnr_taichi

    torch.set_num_threads(1)
    hnr_taichi.init("cpu")
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        result = pretrain(PretrainConfig(**cfg_dict))
        torch.save(_params(result.model), Path(out) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_two_process_ddp_stays_in_sync(tmp_path, free_port):
    cfg = _cfg(tmp_path, "ddp", n_houses=2, steps=2)
    torch.multiprocessing.spawn(
        _ddp_worker,
        args=(2, free_port, dataclasses.asdict(cfg), str(tmp_path)),
        nprocs=2,
        join=True,
    )
    p0 = torch.load(tmp_path / "rank0.pt")
    p1 = torch.load(tmp_path / "rank1.pt")
    _assert_same(p0, p1)
    fresh = HNR(HNR.load(tmp_path / "ddp" / CHECKPOINT_NAME).cfg).state_dict()
    assert any(not torch.equal(p0[k], fresh[k]) for k in p0)
    state = load_checkpoint(tmp_path / "ddp" / CHECKPOINT_NAME, expected_model="hnr").state
    assert state["world_size"] == 2 and len(state["rank_states"]) == 2
    seeds = [s["sampler"]["house_seeds"] for s in state["rank_states"]]
    assert seeds == [[cfg.train_seed], [cfg.train_seed + 1]]  # each rank its own houses
    rngs = [s["sampler"]["rng"]["state"]["state"] for s in state["rank_states"]]
    assert rngs[0] != rngs[1]  # and its own episodes


def test_default_house_seeds_are_disjoint_from_every_held_out_set():
    """Houses share the generator's random stream for a seed whatever their room count, so
    HNR must not pretrain on the seeds of the navigation val_unseen houses or of hnr-eval."""
    import json
    from pathlib import Path

    from hnr_taichi.cli.eval_hnr import EvalConfig
    from hnr_taichi.pretrain import PretrainConfig

    train = set(PretrainConfig().house_seeds())
    manifest = Path(__file__).parents[1] / "assets" / "episodes" / "val_unseen_manifest.json"
    val_unseen = set(json.loads(manifest.read_text())["house_seeds"])
    ev = EvalConfig()
    held = set(range(ev.eval_seed, ev.eval_seed + ev.n_houses))
    assert train and not train & val_unseen and not train & held


def test_console_entry_point_exits_0_and_prints_one_summary_line(tmp_path, capsys):
    from hnr_taichi.cli.pretrain import main

    argv = ["--run-dir", str(tmp_path / "cli")]
    for key, value in {**TINY_PRETRAIN, "steps": 1}.items():
        argv += [f"--{key.replace('_', '-')}", str(value)]
    assert main(argv) == 0
    out = capsys.readouterr()
    assert out.out.count("hnr-pretrain: step 1") == 1 and "HNR(" not in out.out + out.err
    # a missing checkpoint to resume is one line and status 1
    assert main([*argv, "--run-dir", str(tmp_path / "none"), "--resume"]) == 1
    assert "hnr-pretrain: error:" in capsys.readouterr().err
