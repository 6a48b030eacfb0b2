"""Episode files from elsewhere: the nDTW reference built without a ground-truth file equals the
shipped one; scenes load from a folder of meshes; bad scenes and starts fail per episode."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from helpers import save_tiny_models

from hnr_taichi.world import Action, assets_dir
from hnr_taichi.world.up_axis import up_rotation
from vln_policy import metrics as vm
from vln_policy.cli import evaluate
from vln_policy.cli.scenes import References, SceneWorlds, find_ground_truth
from vln_policy.env import EnvConfig, VLNEnv
from vln_policy.episodes import read_episodes, read_ground_truth
from vln_policy.episodes.generator import scene_mesh_path, world_for_scene
from vln_policy.episodes.r2r import Episode, Goal, write_episodes

EPISODES = assets_dir() / "episodes" / "val_unseen.json.gz"
GROUND_TRUTH = assets_dir() / "episodes" / "val_unseen_gt.json.gz"
HOUSES = assets_dir() / "episodes" / "houses"
IDS = ("1", "4", "7")  # three paths of house_s1000_r6 (6, 7 and 4 reference nodes)


@pytest.fixture(scope="module")
def shipped():
    eps = read_episodes(EPISODES)
    gts = read_ground_truth(GROUND_TRUTH)
    world = world_for_scene(eps.get(IDS[0]).scene_id, HOUSES)
    return world, [eps.get(i) for i in IDS], gts, References(None)  # built once per path


def test_reference_reproduces_the_shipped_ground_truth(shipped):
    world, episodes, gts, refs = shipped
    for ep in episodes:
        built = refs.get(ep, world)
        want = gts.get(ep.episode_id)
        assert built.episode_id == ep.episode_id
        assert len(built.locations) == len(want.locations) > 2 * len(ep.reference_path)
        np.testing.assert_allclose(built.locations_array, want.locations_array, atol=1e-9, rtol=0)
        assert built.actions == want.actions and built.forward_steps == want.forward_steps


def _trajectories(env: VLNEnv, gt_locations: np.ndarray, rng: np.random.Generator):
    """Three agent runs in ``env``: the shortest path to the goal, a walk to the middle of the
    reference, a random walk of 40 actions (the env is yielded after each)."""
    env.reset()
    env.move_to(env.episode.goal_position)
    yield env
    env.reset()
    env.move_to(gt_locations[len(gt_locations) // 2])
    yield env
    env.reset()
    for a in rng.integers(1, 4, size=40):
        env.step(Action(int(a)))
    yield env


def _ndtw(env: VLNEnv, reference) -> float:
    """nDTW of the env's trajectory against a reference (a GroundTruth or None: sparse)."""
    env.ground_truth = reference
    m = env.metrics()
    assert isinstance(m, vm.EpisodeMetrics)
    return m.ndtw


def test_same_trajectories_same_ndtw_with_and_without_the_gt_file(shipped):
    world, episodes, gts, built = shipped
    from_file = References(gts)
    cfg = EnvConfig(render=False)
    gaps = []
    for ep in episodes:
        env = VLNEnv(world, ep, cfg)
        rng = np.random.default_rng(int(ep.episode_id))
        for run in _trajectories(env, gts.get(ep.episode_id).locations_array, rng):
            with_file = _ndtw(run, from_file.get(ep, world))
            without = _ndtw(run, built.get(ep, world))
            sparse = _ndtw(run, None)
            assert without == pytest.approx(with_file, abs=1e-12)
            gaps.append(with_file - sparse)
    assert from_file.n_built == 0
    # the sparse reference path (what a missing gt file used to give) scores far lower
    assert np.mean(gaps) > 0.05


def test_ground_truth_file_is_found_beside_the_episodes(tmp_path):
    assert find_ground_truth(EPISODES, None) == GROUND_TRUTH
    other = tmp_path / "other.json.gz"
    shutil.copy(EPISODES, other)
    assert find_ground_truth(other, None) is None
    shutil.copy(GROUND_TRUTH, tmp_path / "other_gt.json.gz")
    assert find_ground_truth(other, None) == tmp_path / "other_gt.json.gz"
    with pytest.raises(FileNotFoundError, match="--ground-truth.*nope"):
        find_ground_truth(other, tmp_path / "nope.json.gz")


def test_scene_meshes_are_found_in_a_folder(tmp_path):
    (tmp_path / "abc").mkdir()
    shutil.copy(assets_dir() / "simple_room.glb", tmp_path / "abc" / "abc.glb")
    shutil.copy(assets_dir() / "simple_room.glb", tmp_path / "room.obj")  # any name resolves
    assert scene_mesh_path("mp3d/abc/abc.glb", tmp_path) == tmp_path / "abc" / "abc.glb"
    assert scene_mesh_path("abc", tmp_path) == tmp_path / "abc" / "abc.glb"
    assert scene_mesh_path("room", tmp_path) == tmp_path / "room.obj"
    with pytest.raises(ValueError, match=r"scene_id 'nowhere'.*nowhere\.glb.*scenes folder"):
        scene_mesh_path("nowhere", tmp_path)
    worlds = SceneWorlds(None, tmp_path, "auto", "mine.json.gz")
    with pytest.raises(ValueError, match=r"scene 'nowhere' \(episode file 'mine\.json\.gz'\)"):
        worlds.get("nowhere")
    with pytest.raises(FileNotFoundError, match="--scenes-dir"):
        SceneWorlds(None, tmp_path / "missing")


# ------------------------------------------------------------------------------ command line
@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("external")
    save_tiny_models(root)
    return {"root": root}


def _eval(models: dict, out: Path, *extra: str) -> dict:
    r = models["root"]
    argv = ["--policy", str(r / "policy.pt"), "--waypoints", str(r / "none.pt")]
    argv += ["--hnr", str(r / "none.pt"), "--max-decisions", "2", "--variants", "single_view"]
    argv += ["--n-bootstrap", "20", "--quiet", "--out", str(out), *extra]
    assert evaluate.main(argv) == 0
    return json.loads((out / "results.json").read_text())


def test_vln_eval_gives_the_same_ndtw_with_and_without_the_gt_file(models, tmp_path, capsys):
    other = tmp_path / "other.json.gz"  # the shipped episodes under another name
    shutil.copy(EPISODES, other)
    common = ["--episodes", str(other), "--houses-dir", str(HOUSES), "--episode-ids", *IDS[:1]]
    without = _eval(models, tmp_path / "without", *common)
    assert "no ground-truth file" in " ".join(without["notes"])
    with_gt = _eval(models, tmp_path / "with", *common, "--ground-truth", str(GROUND_TRUTH))
    a = {e["episode_id"]: e for e in without["configurations"][0]["episodes"]}
    b = {e["episode_id"]: e for e in with_gt["configurations"][0]["episodes"]}
    assert set(a) == set(b) == set(IDS[:1])
    for eid in a:
        assert a[eid]["tl"] == pytest.approx(b[eid]["tl"], abs=1e-12)  # the same trajectory
        assert a[eid]["ndtw"] == pytest.approx(b[eid]["ndtw"], abs=1e-12)
    capsys.readouterr()


def test_vln_eval_on_own_meshes_with_bad_episodes(models, tmp_path, capsys):
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    for up in ("z", "y"):  # the same room written z up and y up (as glTF files are)
        scene = trimesh.load(str(assets_dir() / "simple_room.glb"), force="scene")
        t = np.eye(4)
        t[:3, :3] = up_rotation(up).T
        scene.apply_transform(t)
        scene.export(scenes / f"room_{up}.glb")
    good = Episode(
        episode_id="good",
        trajectory_id=1,
        scene_id="room_y.glb",
        start_position=(-3.0, -3.0, 0.0),
        start_yaw=0.0,
        goals=(Goal((3.0, 3.0, 0.0), 3.0),),
        instruction_text="walk to the far corner of the room past the table",
        reference_path=((-3.0, -3.0, 0.0), (3.0, -3.0, 0.0), (3.0, 3.0, 0.0)),
    )
    eps = [
        good,
        dataclasses.replace(good, episode_id="good_z", trajectory_id=2, scene_id="room_z"),
        dataclasses.replace(good, episode_id="no_scene", trajectory_id=3, scene_id="nowhere"),
        dataclasses.replace(
            good, episode_id="off_floor", trajectory_id=4, start_position=(2.37, -1.39, 0.0)
        ),  # under the table
    ]
    path = write_episodes(tmp_path / "mine.json.gz", eps)
    report = _eval(models, tmp_path / "eval", "--episodes", str(path), "--scenes-dir", str(scenes))
    summary = report["configurations"][0]["summary"]
    assert summary["n_valid"] == 2
    reasons = {f["episode_id"]: f["reason"] for f in summary["excluded"]}
    assert set(reasons) == {"no_scene", "off_floor"}
    assert "nowhere" in reasons["no_scene"] and "mine.json.gz" in reasons["no_scene"]
    assert str(scenes) in reasons["no_scene"]
    assert "off_floor" in reasons["off_floor"] and "room_y.glb" in reasons["off_floor"]
    assert "mine.json.gz" in reasons["off_floor"]
    done = {e["episode_id"]: e for e in report["configurations"][0]["episodes"]}
    assert done["good"]["ndtw"] == pytest.approx(done["good_z"]["ndtw"], abs=1e-9)
    text = capsys.readouterr().out
    assert "no_scene failed" in text and "off_floor failed" in text
