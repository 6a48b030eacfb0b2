"""Faults: killed training resumes exactly, writes are atomic, corrupted files and caches are
refused or rebuilt, and an evaluation with failing episodes finishes.

Every fault is injected by the test (a signal to a subprocess, a write that fails halfway, a
truncated or bit-flipped file, NaN depth in an observation) and the test checks that nothing
was lost: the same parameters as an uninterrupted run, the previous file intact, a clear error
naming the file, or the failure reported and left out of the means.
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import logging
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import (
    TINY_PRETRAIN,
    policy_train_config,
    tiny_clip_config,
    tiny_clip_data,
    vln_cli_argv,
)

from hnr_taichi import files
from hnr_taichi.checkpoint import load_checkpoint, save_checkpoint
from hnr_taichi.feature_cloud import FeatureCloud, lift_features
from hnr_taichi.model import HNR, HNRConfig, random_feature_cloud
from vln_policy.checkpoints import load_policy_checkpoint
from vln_policy.train import train_policy

REPO = Path(__file__).resolve().parents[1]
SIGNALS = {"SIGKILL": signal.SIGKILL, "SIGTERM": signal.SIGTERM, "SIGINT": signal.SIGINT}


@pytest.fixture
def one_thread():
    """torch on one thread, as the subprocesses (bitwise-equal results across processes)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "HNR_TAICHI_ARCH": "cpu"}


def _assert_same_tree(a, b, where: str = "") -> None:
    """Exact equality of nested dicts / lists of tensors and plain values."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for key in a:
            _assert_same_tree(a[key], b[key], f"{where}/{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same_tree(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def _logged(run_log: Path, key: str) -> int:
    """The last ``key`` in a JSON-lines log (0 when empty; a half-written line is skipped)."""
    last = 0
    if run_log.is_file():
        for line in run_log.read_text().splitlines():
            try:
                last = max(last, int(json.loads(line)[key]))
            except (ValueError, KeyError):
                pass
    return last


def _kill_at_checkpoint(
    cmd: list[str],
    ckpt: Path,
    key: str,
    k: int,
    sig: int,
    log: Path,
    run_log: Path,
    timeout: float = 180,
) -> tuple[int, int]:
    """Start ``cmd``, poll ``ckpt`` until ``state[key] >= k`` and the run's log is at least two
    rows past it (work that the resumed run must redo without logging it twice), send ``sig``;
    returns ``(state[key] of the checkpoint left behind, exit status)``. Every read of the
    checkpoint while the process writes it must succeed (atomic replace)."""
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, cwd=REPO, env=_env(), stdout=out, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + timeout
    try:
        while True:
            if proc.poll() is not None:
                pytest.fail(f"exited ({proc.returncode}) before {key} {k}:\n{log.read_text()}")
            if time.monotonic() > deadline:
                pytest.fail(f"no checkpoint with {key} >= {k} in {timeout} s:\n{log.read_text()}")
            if ckpt.is_file():
                at = int(load_checkpoint(ckpt).state[key])
                if at >= k and _logged(run_log, key) >= at + 2:
                    break
            time.sleep(0.02)
        proc.send_signal(sig)
        status = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return int(load_checkpoint(ckpt).state[key]), status


def _check_status(status: int, sig: int) -> None:
    # SIGKILL / SIGTERM: killed by the signal; SIGINT: KeyboardInterrupt, then Python exits
    # with -SIGINT (or 1 when something catches and re-raises differently): never success
    assert status != 0
    if sig in (signal.SIGKILL, signal.SIGTERM):
        assert status == -sig


# ----------------------------------------------------------------------------- vln-train


def _policy_argv(cfg) -> list[str]:
    """``vln-train policy`` options for the fields of ``cfg`` that differ from the defaults."""
    argv = [sys.executable, "-m", "vln_policy.cli.train", "policy"]
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if value == f.default:
            continue
        if f.name == "resume":
            argv.append("--resume" if value else "--no-resume")
        elif f.name == "progress":
            argv.append("--no-progress")
        else:
            argv += ["--" + f.name.replace("_", "-"), str(value)]
    return argv


POLICY_ITERATIONS = 12


@pytest.mark.parametrize(
    "sig",
    [
        "SIGKILL",
        pytest.param("SIGTERM", marks=pytest.mark.slow),
        pytest.param("SIGINT", marks=pytest.mark.slow),
    ],
)
def test_killed_policy_training_resumes_to_the_same_parameters(
    policy_train_files, tmp_path, one_thread, sig
):
    n, k = POLICY_ITERATIONS, 4
    cfg = policy_train_config(policy_train_files, tmp_path / "killed", n)
    cfg = dataclasses.replace(cfg, checkpoint_every=4)
    ckpt, run_log = tmp_path / "killed" / "checkpoint.pt", tmp_path / "killed" / "log.jsonl"
    at, status = _kill_at_checkpoint(
        _policy_argv(cfg), ckpt, "iteration", k, SIGNALS[sig], tmp_path / "train.log", run_log
    )
    _check_status(status, SIGNALS[sig])
    assert k <= at < n, "the kill must land mid-run"
    assert _logged(run_log, "iteration") > at  # the killed run got past its checkpoint
    assert not (tmp_path / "killed" / "policy.pt").exists()

    resumed = train_policy(cfg)  # resume=None, the default: from the checkpoint that is there
    straight = train_policy(dataclasses.replace(cfg, out=str(tmp_path / "straight")))
    a, meta_a = load_policy_checkpoint(straight)
    b, meta_b = load_policy_checkpoint(resumed)
    assert meta_a["iteration"] == meta_b["iteration"] == n
    _assert_same_tree(a.state_dict(), b.state_dict(), "model")
    _assert_same_tree(
        load_checkpoint(straight).state["optimizer"],
        load_checkpoint(resumed).state["optimizer"],
        "optimizer",
    )
    # the log holds every iteration exactly once (rows past the checkpoint were dropped)
    rows = (tmp_path / "killed" / "log.jsonl").read_text().splitlines()
    assert [json.loads(r)["iteration"] for r in rows] == list(range(1, n + 1))
    assert not list((tmp_path / "killed").glob(".checkpoint.pt.*.tmp"))


# ----------------------------------------------------------------------------- HNR pretraining


@pytest.fixture(scope="module")
def encoder():
    from hnr_taichi.pretrain import build_clip_encoder

    return build_clip_encoder("random", seed=0)


def _pretrain_argv(cfg) -> list[str]:
    argv = [sys.executable, "scripts/pretrain_hnr.py"]
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if value == f.default:
            continue
        flag = "--" + f.name.replace("_", "-")
        if isinstance(value, bool):
            argv.append(flag if value else "--no-" + f.name.replace("_", "-"))
        else:
            argv += [flag, str(value)]
    return argv


@pytest.mark.parametrize(
    "sig",
    [
        "SIGKILL",
        pytest.param("SIGTERM", marks=pytest.mark.slow),
        pytest.param("SIGINT", marks=pytest.mark.slow),
    ],
)
def test_killed_pretraining_resumes_to_the_same_parameters(tmp_path, encoder, one_thread, sig):
    from hnr_taichi.pretrain import CHECKPOINT_NAME, PretrainConfig, pretrain

    n, k = 12, 4
    cfg = PretrainConfig(
        run_dir=str(tmp_path / "killed"),
        **{**TINY_PRETRAIN, "steps": n, "checkpoint_every": 4, "progress": False},
    )
    ckpt, run_log = tmp_path / "killed" / CHECKPOINT_NAME, tmp_path / "killed" / "log.jsonl"
    at, status = _kill_at_checkpoint(
        _pretrain_argv(cfg), ckpt, "step", k, SIGNALS[sig], tmp_path / "pretrain.log", run_log
    )
    _check_status(status, SIGNALS[sig])
    assert k <= at < n
    assert _logged(run_log, "step") > at

    resumed = pretrain(dataclasses.replace(cfg, resume=True), encoder=encoder)
    straight = pretrain(
        dataclasses.replace(cfg, run_dir=str(tmp_path / "straight")), encoder=encoder
    )
    assert resumed.step == straight.step == n
    _assert_same_tree(straight.model.state_dict(), resumed.model.state_dict(), "model")
    sa = load_checkpoint(straight.checkpoint).state
    sb = load_checkpoint(resumed.checkpoint).state
    _assert_same_tree(sa["optimizer"], sb["optimizer"], "optimizer")
    _assert_same_tree(sa["rank_states"], sb["rank_states"], "rank_states")
    steps = [
        json.loads(r)["step"] for r in (tmp_path / "killed" / "log.jsonl").read_text().splitlines()
    ]
    assert steps == list(range(1, n + 1))


# ----------------------------------------------------------------------------- atomic writes

_WRITER = textwrap.dedent(
    """
    import json, os, random, signal, sys, time
    import torch
    torch.set_num_threads(1)
    from hnr_taichi import checkpoint as c
    c.git_revision = lambda directory=None: None  # no git process per write
    path, rounds, seed = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    rng = random.Random(seed)
    big = torch.zeros(4 * 1024 * 1024)  # 16 MB of payload
    c.save_checkpoint(path, "stress", {}, {"v": 0, "big": big})
    report, v = [], 1
    for r in range(rounds):
        pid = os.fork()
        if pid == 0:  # the writer: rewrite the checkpoint with a new version forever
            while True:
                big.fill_(float(v))
                c.save_checkpoint(path, "stress", {}, {"v": v, "big": big})
                v += 1
        if r % 2:  # at a random moment
            time.sleep(rng.uniform(0.05, 0.6))
        else:  # while a temporary file is being written (a new one appears)
            old = set(os.listdir(os.path.dirname(path)))
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                if any(p.endswith(".tmp") for p in set(os.listdir(os.path.dirname(path))) - old):
                    break
                time.sleep(0.0005)
            time.sleep(rng.uniform(0.0, 0.01))
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        tmp = [p for p in os.listdir(os.path.dirname(path)) if p.endswith(".tmp")]
        state = c.load_checkpoint(path).state  # must never be half-written
        ok = bool((state["big"] == float(state["v"])).all())
        report.append({"v": int(state["v"]), "consistent": ok, "temporaries": len(tmp)})
        v = int(state["v"]) + 1000 * (r + 1)
    print(json.dumps(report))
    """
)


@pytest.mark.parametrize("rounds", [8, pytest.param(40, marks=pytest.mark.slow)])
def test_checkpoint_killed_mid_write_is_never_half_written(tmp_path, rounds):
    path = tmp_path / "ckpt.pt"
    out = subprocess.run(
        [sys.executable, "-c", _WRITER, str(path), str(rounds), "0"],
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    report = json.loads(out.stdout.strip().splitlines()[-1])
    mid = sum(
        r["temporaries"] > (report[i - 1]["temporaries"] if i else 0) for i, r in enumerate(report)
    )
    print(f"{rounds} kills, {mid} of them mid-write, checkpoint intact after every one")
    assert len(report) == rounds and all(r["consistent"] for r in report)
    # a kill mid-write leaves its temporary file (nothing can clean up after SIGKILL) but the
    # checkpoint itself is always the last complete version
    assert any(r["temporaries"] > 0 for r in report), "no kill landed mid-write"
    assert load_checkpoint(path).state["v"] == report[-1]["v"]
    removed = files.remove_stale_temporaries(path)
    assert len(removed) == report[-1]["temporaries"]
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]


class _HalfWrites:
    """A file handle that writes half of the first large chunk, then fails (disk full)."""

    def __init__(self, handle):
        self._handle = handle
        self.written = 0

    def write(self, chunk):
        if len(chunk) > 8:
            self._handle.write(chunk[: len(chunk) // 2])
            self._handle.flush()
            raise OSError(28, "No space left on device (injected)")
        self.written += len(chunk)
        return self._handle.write(chunk)

    def __getattr__(self, name):
        return getattr(self._handle, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._handle.close()


def _writers():
    from vln_policy.episodes import read_episodes, write_episodes
    from vln_policy.episodes.r2r import Episode, Goal

    def episodes(v):
        return [
            Episode(str(v), v, "house_s0_r3", (0.0, 0.0, 0.0), 0.0, (Goal((1.0, 0.0, 0.0)),), "go")
        ]

    def cloud(v):
        g = torch.Generator().manual_seed(v)
        return FeatureCloud(
            torch.randn(64, 8, generator=g), torch.rand(64, 3), torch.zeros(64), torch.ones(64)
        )

    return {
        "checkpoint": (
            "c.pt",
            lambda p, v: save_checkpoint(p, "hnr", {}, {"v": v, "w": torch.full((1000,), v)}),
            lambda p: load_checkpoint(p).state["v"],
        ),
        "json": (
            "c.json",
            lambda p, v: files.atomic_write_json(p, {"v": v, "pad": "x" * 100}),
            lambda p: json.loads(p.read_text())["v"],
        ),
        "episodes": (
            "e.json.gz",
            lambda p, v: write_episodes(p, episodes(v)),
            lambda p: int(read_episodes(p).ids[0]),
        ),
        "feature_cloud": (
            "f.npz",
            lambda p, v: cloud(v).save(p),
            lambda p: next(
                v for v in range(3) if torch.equal(FeatureCloud.load(p).features, cloud(v).features)
            ),
        ),
    }


@pytest.mark.parametrize("kind", ["checkpoint", "json", "episodes", "feature_cloud"])
def test_write_failing_halfway_keeps_the_previous_file(tmp_path, monkeypatch, kind):
    name, write, read = _writers()[kind]
    path = tmp_path / name
    write(path, 1)
    before = path.read_bytes()
    real_fdopen = os.fdopen
    proxy = types.SimpleNamespace(**{k: getattr(os, k) for k in dir(os) if not k.startswith("__")})
    proxy.fdopen = lambda *a, **kw: _HalfWrites(real_fdopen(*a, **kw))
    monkeypatch.setattr(files, "os", proxy)
    with pytest.raises(OSError, match="injected"):
        write(path, 2)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert read(path) == 1
    assert [p.name for p in tmp_path.iterdir()] == [name]  # no temporary file left


def test_trim_jsonl_drops_rows_past_the_checkpoint_and_a_cut_last_line(tmp_path):
    log = tmp_path / "log.jsonl"
    log.write_text("".join(json.dumps({"iteration": i}) + "\n" for i in range(1, 6)) + '{"itera')
    dropped = files.trim_jsonl(log, lambda row: row["iteration"] <= 3)
    assert dropped == 3
    assert [json.loads(x)["iteration"] for x in log.read_text().splitlines()] == [1, 2, 3]
    assert files.trim_jsonl(log, lambda row: True) == 0
    assert files.trim_jsonl(tmp_path / "missing.jsonl", lambda row: True) == 0


# ----------------------------------------------------------------------------- corrupted files


def _loaders(tmp_path: Path):
    """name -> (path of a freshly written file, loader)."""
    from hnr_taichi.clip import load_clip, random_clip, save_clip
    from vln_policy.model import PolicyConfig, PolicyModel, save_policy
    from vln_policy.waypoints import (
        WaypointPredictor,
        WaypointPredictorConfig,
        load_waypoint_predictor,
        save_waypoint_predictor,
    )

    out = {}
    torch.manual_seed(0)
    p = tmp_path / "hnr.pt"
    HNR(HNRConfig.small(feature_dim=16, n_samples=8)).save(p)
    out["HNR.load"] = (p, HNR.load)
    p = tmp_path / "policy.pt"
    cfg = PolicyConfig(hidden_size=16, n_layers=1, n_heads=2, ffn_size=16, text_dim=16, view_dim=16)
    save_policy(p, PolicyModel(cfg), {"iteration": 0})
    out["load_policy_checkpoint"] = (p, load_policy_checkpoint)
    p = tmp_path / "waypoints.pt"
    save_waypoint_predictor(p, WaypointPredictor(WaypointPredictorConfig(hidden_size=16)))
    out["load_waypoint_predictor"] = (p, load_waypoint_predictor)
    p = tmp_path / "clip.pt"
    clip = random_clip(tiny_clip_config(), seed=0)
    save_clip(p, clip.model, clip.config)
    out["load_clip"] = (p, lambda path: load_clip(str(path)))
    p = tmp_path / "cloud.npz"
    random_feature_cloud(50, dim=8).save(p)
    out["FeatureCloud.load"] = (p, FeatureCloud.load)
    return out


LOADERS = [
    "HNR.load",
    "load_policy_checkpoint",
    "load_waypoint_predictor",
    "load_clip",
    "FeatureCloud.load",
]


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    return _loaders(tmp_path_factory.mktemp("loaders"))


@pytest.mark.parametrize("damage", ["truncate_half", "truncate_10_bytes", "flip_bit", "empty"])
@pytest.mark.parametrize("loader", LOADERS)
def test_corrupted_file_is_a_clear_error_naming_it(written, tmp_path, loader, damage):
    src, load = written[loader]
    raw = bytearray(src.read_bytes())
    if damage == "truncate_half":
        raw = raw[: len(raw) // 2]
    elif damage == "truncate_10_bytes":
        raw = raw[:10]
    elif damage == "flip_bit":
        raw[int(len(raw) * 0.6)] ^= 0x10
    else:
        raw = bytearray()
    path = tmp_path / src.name
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError) as info:
        load(path)
    assert str(path) in str(info.value)


def test_waypoint_checkpoint_with_foreign_weights_names_the_file(tmp_path):
    from vln_policy.waypoints import WAYPOINT_MODEL_NAME, load_waypoint_predictor

    path = tmp_path / "wp.pt"
    save_checkpoint(
        path, WAYPOINT_MODEL_NAME, {"hidden_size": 16}, {"model": {"x": torch.zeros(1)}}
    )
    with pytest.raises(ValueError, match="not a loadable waypoint predictor") as info:
        load_waypoint_predictor(path)
    assert str(path) in str(info.value)


def test_hnr_checkpoint_with_foreign_weights_names_the_file(tmp_path):
    path = tmp_path / "hnr.pt"
    save_checkpoint(path, "hnr", HNRConfig.small(feature_dim=16).to_dict(), {"model": {}})
    with pytest.raises(ValueError) as info:
        HNR.load(path)
    assert str(path) in str(info.value)


# ----------------------------------------------------------------------------- corrupted caches


def _damage(path: Path, how: str) -> None:
    raw = bytearray(path.read_bytes())
    if how == "truncate":
        path.write_bytes(bytes(raw[: len(raw) // 3]))
    elif how == "flip":
        raw[len(raw) // 2] ^= 0x04
        path.write_bytes(bytes(raw))
    elif how == "garble":
        path.write_bytes(b'{"seed": 4, "rooms": [')
    elif how == "delete":
        path.unlink()


@pytest.mark.parametrize(
    ("which", "how"),
    [
        (".glb", "truncate"),
        (".glb", "flip"),
        (".json", "garble"),
        (".json", "flip"),
        (".sha256", "garble"),
        (".sha256", "delete"),
        (".glb", "delete"),
    ],
)
def test_corrupted_house_cache_is_detected_and_rebuilt(tmp_path, caplog, which, how):
    from hnr_taichi.world import World, cached_house

    glb, js = cached_house(4, 2, cache_dir=tmp_path)
    stem = glb.with_suffix("")
    good = {s: stem.with_suffix(s).read_bytes() for s in (".glb", ".json", ".sha256")}
    _damage(stem.with_suffix(which), how)
    with caplog.at_level(logging.WARNING, logger="hnr_taichi.world.houses"):
        world = World.from_seed(4, 2, cache=True, cache_dir=tmp_path)
    assert "rebuilding" in caplog.text and stem.name in caplog.text
    for suffix, content in good.items():  # generation is deterministic: the same bytes again
        assert stem.with_suffix(suffix).read_bytes() == content, suffix
    assert world.spec is not None and world.spec.seed == 4
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="hnr_taichi.world.houses"):
        cached_house(4, 2, cache_dir=tmp_path)  # intact now: reused without a warning
    assert "rebuilding" not in caplog.text


@pytest.mark.parametrize("how", ["truncate", "flip"])
def test_corrupted_clip_data_shard_is_rendered_again(tmp_path, caplog, how):
    from hnr_taichi.clip.train import build_dataset, read_shard

    cfg = tiny_clip_data(tmp_path / "cache")
    (shard,) = build_dataset(cfg)
    good = read_shard(shard)
    _damage(shard, how)
    with caplog.at_level(logging.WARNING, logger="hnr_taichi.clip.train"):
        (again,) = build_dataset(cfg)
    assert again == shard and "rendering it again" in caplog.text
    rebuilt = read_shard(again)
    np.testing.assert_array_equal(rebuilt.images, good.images)
    assert rebuilt.captions == good.captions


# ----------------------------------------------------------------------------- NaN depth


def test_nan_and_inf_depth_count_as_no_return():
    from hnr_taichi import geometry
    from vln_policy.waypoints import WaypointPredictor, WaypointPredictorConfig

    g = torch.Generator().manual_seed(0)
    depth = 0.5 + 3.0 * torch.rand(12, 28, 28, generator=g)
    bad = depth.clone()
    bad[:, :7] = math.nan
    bad[:, 7:9] = math.inf
    bad[3] = math.nan  # one whole view
    cleared = torch.where(torch.isfinite(bad), bad, torch.zeros_like(bad))
    torch.manual_seed(0)
    wp = WaypointPredictor(WaypointPredictorConfig(hidden_size=16)).eval()
    with torch.no_grad():
        logits = wp(bad[None])
        assert torch.isfinite(logits).all()
        torch.testing.assert_close(logits, wp(cleared[None]), rtol=0, atol=0)
    for mode in ("median", "mean", "center"):
        small = geometry.downsize_depth(bad, 7, 7, mode=mode)
        assert torch.isfinite(small).all() and (small >= 0).all(), mode
        torch.testing.assert_close(small, geometry.downsize_depth(cleared, 7, 7, mode=mode))
    poses = geometry.panorama_poses(
        torch.zeros(3, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64)
    )
    feats = torch.randn(12, 7, 7, 16, generator=g)
    cloud = lift_features(feats, bad, poses.float())
    assert len(cloud) > 0 and torch.isfinite(cloud.positions).all()
    assert torch.isfinite(cloud.size).all()
    # the HNR renderer on that cloud: defined (finite) output
    torch.manual_seed(0)
    model = HNR(HNRConfig.small(feature_dim=16, n_samples=16, dropout=0.0)).eval()
    with torch.no_grad():
        regions, views, d = model.render_views(cloud, poses[:2].float())
    assert torch.isfinite(regions).all() and torch.isfinite(views).all() and torch.isfinite(d).all()


# ----------------------------------------------------------------------------- evaluation


def test_evaluation_with_failing_episodes_finishes_and_excludes_them(
    vln_cli_files, tmp_path, monkeypatch, capsys
):
    from hnr_taichi.world import World, load_house_spec
    from vln_policy.cli import evaluate
    from vln_policy.env import VLNEnv
    from vln_policy.episodes import read_episodes, write_episodes

    root = vln_cli_files["root"]
    good = [e for e in read_episodes(root / "eps.json.gz") if e.episode_id != "broken"]
    broken = read_episodes(root / "eps.json.gz").get("broken")
    spec = load_house_spec(Path(vln_cli_files["houses"]) / f"{good[0].scene_id}.json")
    _, hi = World.from_spec(spec).mesh.bounds
    far = (float(hi[0]) + 20.0, float(hi[1]) + 20.0, 0.0)
    unreachable = dataclasses.replace(
        good[0],
        episode_id="unreachable",
        goals=(dataclasses.replace(good[0].goals[0], position=far),),
    )
    injected = {
        "nan-depth": dataclasses.replace(good[0], episode_id="nan-depth"),
        "nan-depth-all": dataclasses.replace(good[1], episode_id="nan-depth-all"),
        "render-crash": dataclasses.replace(good[1], episode_id="render-crash"),
    }
    eps = tmp_path / "eps.json.gz"
    write_episodes(eps, [*good, broken, unreachable, *injected.values()])

    real_observe = VLNEnv.observe
    seen = set()

    def observe(self):
        obs = real_observe(self)
        eid = self.episode.episode_id
        if obs.depth is not None and eid.startswith("nan-depth"):
            depth = obs.depth.copy()
            if eid == "nan-depth":
                depth[:, ::2] = np.nan  # every other row of every view
            else:
                depth[:] = np.nan
            seen.add(eid)
            return dataclasses.replace(obs, depth=depth)
        if eid == "render-crash" and obs.step > 0:
            raise RuntimeError("renderer failed (injected)")
        return obs

    monkeypatch.setattr(VLNEnv, "observe", observe)
    common = vln_cli_argv(vln_cli_files)
    common[common.index("--episodes") + 1] = str(eps)
    common[common.index("--waypoints") + 1] = str(root / "waypoints.pt")  # uses depth
    out = tmp_path / "eval"
    argv = [
        *common,
        "--variants",
        "single_view",
        "--out",
        str(out),
        "--quiet",
        "--n-bootstrap",
        "50",
    ]
    ids = [e.episode_id for e in good] + ["broken", "unreachable", *injected, "missing-id"]
    assert evaluate.main([*argv, "--episode-ids", *ids]) == 0
    assert seen == {"nan-depth", "nan-depth-all"}
    text = capsys.readouterr().out
    row = json.loads((out / "results.json").read_text())["configurations"][0]
    summary = row["summary"]
    failed = {f["episode_id"]: f["reason"] for f in summary["excluded"]}
    assert set(failed) == {"broken", "unreachable", "render-crash", "missing-id"}
    assert "injected" in failed["render-crash"] and "reachable" in failed["unreachable"]
    for eid in failed:
        assert f"episode {eid} failed" in text
    # NaN depth is read as "no return": those episodes run to the end with finite metrics
    ran = {e["episode_id"]: e for e in row["episodes"]}
    assert set(ran) == {e.episode_id for e in good} | {"nan-depth", "nan-depth-all"}
    assert summary["n_valid"] == len(ran)
    for e in ran.values():
        assert all(math.isfinite(e[m]) for m in summary["mean"])
    for m, v in summary["mean"].items():
        expect = float(np.mean([e[m] for e in ran.values()]))
        assert math.isfinite(v) and v == pytest.approx(expect, abs=1e-12), m
    assert gzip.decompress(eps.read_bytes())  # the input file is untouched and readable
