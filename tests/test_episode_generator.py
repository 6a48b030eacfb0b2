"""Synthetic episode generator: determinism, path geometry, instructions, ground truth, files."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys

import numpy as np
import pytest

from hnr_taichi.world import ROOM_TYPES, World
from vln_policy.episodes import read_episodes, read_ground_truth, write_episodes
from vln_policy.episodes.generator import (
    GeneratorConfig,
    generate_split,
    house_name,
    load_templates,
    world_for_scene,
)

SEED, ROOMS = 1001, 5
CFG = GeneratorConfig(seed=3, paths_per_house=3)


@pytest.fixture(scope="module")
def world() -> World:
    return World.from_seed(SEED, n_rooms=ROOMS, name=house_name(SEED, ROOMS))


@pytest.fixture(scope="module")
def split(world):
    return generate_split([world], CFG, "val_unseen")


def _digest(split) -> list:
    return [
        (e.episode_id, e.instruction_text, [round(c, 9) for p in e.reference_path for c in p])
        for e in split.episodes
    ]


def test_same_seed_same_episodes(world, split):
    again = generate_split([world], CFG, "val_unseen")
    assert _digest(again) == _digest(split)
    other = generate_split([world], GeneratorConfig(seed=4, paths_per_house=3), "val_unseen")
    assert _digest(other) != _digest(split)


def test_deterministic_in_a_subprocess(split):
    code = (
        "import json; from hnr_taichi.world import World;"
        "from vln_policy.episodes.generator import GeneratorConfig, generate_split, house_name;"
        f"w = World.from_seed({SEED}, n_rooms={ROOMS}, name=house_name({SEED}, {ROOMS}));"
        "s = generate_split([w], GeneratorConfig(seed=3, paths_per_house=3), 'val_unseen');"
        "print(json.dumps([[e.episode_id, e.instruction_text,"
        " [round(c, 9) for p in e.reference_path for c in p]] for e in s.episodes]))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert [tuple(x) for x in got] == [(a, b, c) for a, b, c in _digest(split)]


def test_paths_have_4_to_7_nodes_about_2m_apart(world, split):
    assert len(split.paths) == CFG.paths_per_house
    for ep in split.episodes:
        nodes = ep.reference_path_array
        assert 4 <= len(nodes) <= 7
        assert world.is_navigable(nodes).all()
        gaps = [world.geodesic_distance(a, b) for a, b in zip(nodes[:-1], nodes[1:], strict=True)]
        assert all(1.2 <= g <= 2.6 for g in gaps), gaps
        geo = world.geodesic_distance(nodes[0], nodes[-1])
        assert 4.0 <= geo <= 20.0
        assert ep.geodesic_distance == pytest.approx(geo, rel=1e-6)
        np.testing.assert_allclose(ep.goal_position, nodes[-1])


def test_instructions_name_stop_room_and_real_landmarks(world, split):
    spec = world.spec
    room_types = {r.type for r in spec.rooms}
    colours = {(o.colour, o.category) for o in spec.objects}
    for ep, path in zip(split.episodes, np.repeat(split.paths, 3), strict=True):
        text = ep.instruction_text
        words = len(text.split())
        assert 12 <= words <= 45, text
        stop = spec.objects[path.stop_object]
        stop_room = next(r.type for r in spec.rooms if r.id == stop.room)
        assert f"the {stop.colour} {stop.category} in the {stop_room}" in text
        assert int(world.room_at(ep.goal_position[None])[0]) == stop.room
        # every "the <colour> <category>" phrase names an object of that colour in the house
        cats = sorted({c for _, c in colours}, key=len, reverse=True)
        pattern = r"the (\w+) (" + "|".join(map(re.escape, cats)) + r")\b"
        found = re.findall(pattern, text)
        assert found, text
        for colour, cat in found:
            assert (colour, cat) in colours, (colour, cat, text)
        any_room = "|".join(map(re.escape, ROOM_TYPES))
        rooms_named = re.findall(rf"the ({any_room})\b", text)
        assert rooms_named, text
        for room in rooms_named:
            assert room in room_types, (room, text)
    # the three instructions of a path differ and share its trajectory id
    first = [e for e in split.episodes if e.trajectory_id == 1]
    assert len(first) == 3 and len({e.instruction_text for e in first}) == 3


def test_turn_words_follow_the_path_geometry(split):
    templates = load_templates()
    n_checked = 0
    for ep, path in zip(split.episodes, np.repeat(split.paths, 3), strict=True):
        nodes = ep.reference_path_array
        for k, turn in zip(range(1, len(nodes) - 1), path.turns, strict=True):
            u, v = nodes[k] - nodes[k - 1], nodes[k + 1] - nodes[k]
            cross = u[0] * v[1] - u[1] * v[0]
            ang = math.degrees(math.atan2(cross, float(u[:2] @ v[:2])))
            expect = "left" if ang > 35 else "right" if ang < -35 else "straight"
            assert turn == expect, (k, ang, turn)
        if path.events:
            first = path.turns[path.events[0] - 1]
            words = templates.data["turn"][first] + templates.data["turn_plain"][first]
            heads = [w.split(" {")[0] for w in words]
            assert any(h.lower() in ep.instruction_text.lower() for h in heads), ep.instruction_text
            n_checked += 1
        d = nodes[1] - nodes[0]
        rel = math.degrees(math.remainder(math.atan2(d[1], d[0]) - ep.start_yaw, math.tau))
        if path.start_turn == "left":
            assert 35 < rel < 145
        elif path.start_turn == "right":
            assert -145 < rel < -35
        elif path.start_turn == "forward":
            assert abs(rel) <= 35
        else:
            assert abs(rel) >= 145
        start_words = templates.data["start"][path.start_turn]
        assert any(ep.instruction_text.startswith(w) for w in start_words)
    assert n_checked > 0


def test_turn_landmarks_are_mostly_outside_the_previous_view(world):
    # a fraction needs enough landmarks to mean something: 12 paths over two houses
    other = World.from_seed(SEED + 1, n_rooms=ROOMS, name=house_name(SEED + 1, ROOMS))
    stats = generate_split(
        [world, other], GeneratorConfig(seed=3, paths_per_house=6), "val_unseen"
    ).stats()
    assert stats["landmarks"] >= 8
    assert stats["lookahead_landmark_fraction"] >= 0.5


def test_ground_truth_every_quarter_metre(world, split):
    for ep, gt in zip(split.episodes, split.ground_truth, strict=True):
        locs = gt.locations_array
        np.testing.assert_allclose(locs[0], ep.start_position_array)
        steps = np.linalg.norm(np.diff(locs, axis=0), axis=1)
        assert steps.max() <= 0.25 + 1e-6
        assert np.mean(np.abs(steps - 0.25) < 0.01) >= 0.9
        assert gt.actions[-1] == 0 and 0 not in gt.actions[:-1]
        assert gt.forward_steps == len(locs) - 1 == sum(a == 1 for a in gt.actions)
        assert np.linalg.norm(locs[-1, :2] - ep.goal_position[:2]) <= 0.4
        assert world.is_navigable(locs).all()


def test_files_round_trip_and_scene_lookup(tmp_path, world, split):
    from vln_policy.episodes import write_ground_truth

    write_episodes(tmp_path / "val_unseen.json.gz", split.episodes)
    write_ground_truth(tmp_path / "val_unseen_gt.json.gz", split.ground_truth)
    eps = read_episodes(tmp_path / "val_unseen.json.gz")
    gts = read_ground_truth(tmp_path / "val_unseen_gt.json.gz")
    assert eps.ids == tuple(e.episode_id for e in split.episodes)
    ep0 = eps.get(split.episodes[0].episode_id)
    np.testing.assert_allclose(ep0.start_position_array, split.episodes[0].start_position_array)
    assert math.isclose(ep0.start_yaw, split.episodes[0].start_yaw, abs_tol=1e-9)
    assert gts.get(ep0.episode_id).actions == split.ground_truth[0].actions
    spec_dir = tmp_path / "houses"
    spec_dir.mkdir()
    (spec_dir / f"{world.name}.json").write_text(world.spec.to_json())
    w2 = world_for_scene(ep0.scene_id, spec_dir)
    assert w2.occupancy.navigable.sum() == world.occupancy.navigable.sum()


def test_config_and_template_errors(tmp_path):
    with pytest.raises(ValueError, match="min_geodesic"):
        GeneratorConfig(min_geodesic=2.0)
    with pytest.raises(ValueError, match="instructions_per_path"):
        GeneratorConfig(instructions_per_path=4)
    bad = tmp_path / "t.json"
    bad.write_text(json.dumps({"start": {}}))
    with pytest.raises(ValueError, match="leave_room"):
        load_templates(bad)
    with pytest.raises(ValueError, match="scene_id"):
        world_for_scene("not_a_house")


def test_make_dataset_cli_writes_loadable_files(tmp_path):
    from vln_policy.episodes.make_dataset import main

    rc = main(
        [
            "--out", str(tmp_path), "--splits", "val_unseen", "--n-val-unseen-houses", "1",
            "--paths-per-house", "1", "--n-rooms", "4", "--quiet",
        ]
    )  # fmt: skip
    assert rc == 0
    eps = read_episodes(tmp_path / "val_unseen.json.gz")
    gts = read_ground_truth(tmp_path / "val_unseen_gt.json.gz")
    assert len(eps) == 3 and set(eps.ids) == set(gts.records)
    manifest = json.loads((tmp_path / "val_unseen_manifest.json").read_text())
    assert manifest["house_seeds"] == [1000]
    assert (tmp_path / "houses" / "house_s1000_r4.json").is_file()


def test_shipped_val_unseen_loads_and_matches_its_houses():
    from hnr_taichi.world import assets_dir

    d = assets_dir() / "episodes"
    eps = read_episodes(d / "val_unseen.json.gz")
    gts = read_ground_truth(d / "val_unseen_gt.json.gz")
    scenes = {e.scene_id for e in eps}
    assert len(eps) >= 200 and len(scenes) >= 4
    assert set(eps.ids) == set(gts.records)
    manifest = json.loads((d / "val_unseen_manifest.json").read_text())
    train = manifest["dataset_config"]["train_house_seed"]
    n_train = manifest["dataset_config"]["n_train_houses"]
    assert not set(manifest["house_seeds"]) & set(range(train, train + n_train))
    # one episode per house: start navigable, goal reachable, GT ends at the goal
    for scene in sorted(scenes):
        ep = next(e for e in eps if e.scene_id == scene)
        w = world_for_scene(scene, d / "houses")
        assert w.is_navigable(ep.start_position_array[None])[0]
        assert w.geodesic_distance(ep.start_position_array, ep.goal_position) == pytest.approx(
            ep.geodesic_distance, rel=1e-6
        )
        end = gts.get(ep.episode_id).locations_array[-1]
        assert np.linalg.norm(end[:2] - ep.goal_position[:2]) <= 0.4


def test_hidden_targets_are_absent_from_the_previous_panorama(world):
    """With hidden_targets, only the turn node's (lookahead) panorama shows a named landmark,
    and the stop object is out of sight of the node before the goal; re-rendering checks it."""
    from collections import Counter

    cfg = GeneratorConfig(seed=5, paths_per_house=4, hidden_targets=True)
    split = generate_split([world], cfg, "val_unseen")
    stats = split.stats()
    assert stats["paths"] == 4
    assert stats["landmark_in_previous_panorama_fraction"] == 0.0
    assert stats["stop_object_in_last_panorama_fraction"] == 0.0
    res = cfg.visibility_resolution
    for p in split.paths:
        ids = world.render_panorama(p.nodes[-2], 0.0, resolution=res).object_id
        assert Counter(ids.reshape(-1).tolist()).get(p.stop_object, 0) == 0
        for k, lm in zip(p.events, p.landmarks, strict=True):
            if lm is None:
                continue
            before = world.render_panorama(p.nodes[k - 1], 0.0, resolution=res).object_id
            here = world.render_panorama(p.nodes[k], 0.0, resolution=res).object_id
            assert (before == lm).sum() == 0 and (here == lm).sum() >= cfg.min_visible_pixels
    plain = generate_split([world], GeneratorConfig(seed=5, paths_per_house=4), "val_unseen")
    assert plain.stats()["stop_object_in_last_panorama_fraction"] > 0.0  # the check can fail
    with pytest.raises(TypeError, match="hidden_targets"):
        GeneratorConfig(hidden_targets=1)


def test_workers_give_the_same_split(world):
    other = World.from_seed(SEED + 1, n_rooms=ROOMS, name=house_name(SEED + 1, ROOMS))
    cfg = GeneratorConfig(seed=3, paths_per_house=2, instructions_per_path=1)
    one = generate_split([world, other], cfg, "train")
    two = generate_split([world, other], cfg, "train", workers=2)
    assert _digest(two) == _digest(one)
    with pytest.raises(ValueError, match="workers"):
        generate_split([world], cfg, "train", workers=0)


def test_shipped_val_unseen_v2_needs_lookahead_and_matches_its_houses():
    """The 300-path set for the retrained policies: 10 held-out mesh-version-2 houses, targets
    hidden from the previous node's panorama, disjoint from every training house set."""
    from hnr_taichi.pretrain import PretrainConfig
    from hnr_taichi.world import assets_dir

    d = assets_dir() / "episodes_v2"
    eps = read_episodes(d / "val_unseen.json.gz")
    gts = read_ground_truth(d / "val_unseen_gt.json.gz")
    manifest = json.loads((d / "val_unseen_manifest.json").read_text())
    assert len({e.trajectory_id for e in eps}) >= 300 and len({e.scene_id for e in eps}) >= 10
    assert set(eps.ids) == set(gts.records)
    assert manifest["generator_config"]["hidden_targets"] is True
    stats = manifest["stats"]
    assert stats["landmark_in_previous_panorama_fraction"] == 0.0
    assert stats["stop_object_in_last_panorama_fraction"] == 0.0
    seeds = set(manifest["house_seeds"])
    assert not seeds & set(PretrainConfig().house_seeds())
    assert not seeds & set(range(2000, 2080))  # the ten-times-data HNR run's houses
    for scene in sorted({e.scene_id for e in eps})[:3]:
        ep = next(e for e in eps if e.scene_id == scene)
        w = world_for_scene(scene, d / "houses")
        assert w.spec.mesh_version == 2
        assert w.is_navigable(ep.start_position_array[None])[0]
        end = gts.get(ep.episode_id).locations_array[-1]
        assert np.linalg.norm(end[:2] - ep.goal_position[:2]) <= 0.4


def test_shipped_train_v2_is_at_scale_and_disjoint_from_every_evaluation_set():
    """The training set of the policies at scale: 20,400 episodes (6,800 paths x 3
    instructions) in 40 fresh houses, targets hidden as in val_unseen v2, no house shared with
    val_unseen (v1, v2), HNR's pre-training or hnr-eval's houses."""
    from hnr_taichi.pretrain import PretrainConfig
    from hnr_taichi.world import assets_dir

    d = assets_dir() / "episodes_v2"
    eps = read_episodes(d / "train.json.gz")
    manifest = json.loads((d / "train_manifest.json").read_text())
    paths = {e.trajectory_id for e in eps}
    scenes = {e.scene_id for e in eps}
    assert len(eps) >= 20_000 and len(paths) == 6800 and len(scenes) == 40
    assert manifest["generator_config"]["hidden_targets"] is True
    assert manifest["stats"]["episodes"] == len(eps) and manifest["stats"]["failed_paths"] == 0
    seeds = set(manifest["house_seeds"])
    held_out = set(json.loads((d / "val_unseen_manifest.json").read_text())["house_seeds"])
    v1 = json.loads((assets_dir() / "episodes" / "val_unseen_manifest.json").read_text())
    assert not seeds & held_out and not seeds & set(v1["house_seeds"])
    assert not seeds & set(PretrainConfig().house_seeds()) and not seeds & set(range(2000, 2080))
    assert not seeds & set(range(5000, 5006))  # hnr-eval's held-out houses
    assert max(seeds) < 1_000_000  # the CLIP's houses are 1,000,000 and up
    assert all((d / "houses" / f"{scene}.json").is_file() for scene in scenes)
    gts = read_ground_truth(d / "train_gt.json.gz")
    assert set(eps.ids) == set(gts.records)


def test_house_cache_resumes_and_regenerates_what_changed(
    tmp_path, world, split, monkeypatch, caplog
):
    """A killed run resumes from the houses it finished; an entry whose bytes or inputs changed
    is generated again, with a warning naming it."""
    import vln_policy.episodes.generator as gen

    first = generate_split([world], CFG, "val_unseen", cache_dir=tmp_path)
    assert _digest(first) == _digest(split)
    entries = sorted(tmp_path.glob("*.pkl"))
    assert len(entries) == 1

    def boom(*args, **kwargs):
        raise AssertionError("generated again")

    with monkeypatch.context() as m:  # a cached house is read, not generated
        m.setattr(gen, "generate_house_episodes", boom)
        again = generate_split([world], CFG, "val_unseen", cache_dir=tmp_path)
    assert _digest(again) == _digest(split)

    blob = bytearray(entries[0].read_bytes())
    blob[-2] ^= 0xFF  # corrupt the entry
    entries[0].write_bytes(bytes(blob))
    with caplog.at_level("WARNING"):
        fixed = generate_split([world], CFG, "val_unseen", cache_dir=tmp_path)
    assert "checksum" in caplog.text and entries[0].name in caplog.text
    assert _digest(fixed) == _digest(split)

    caplog.clear()  # another config is another entry's inputs: not read from this one
    other = GeneratorConfig(seed=4, paths_per_house=3)
    with caplog.at_level("WARNING"):
        changed = generate_split([world], other, "val_unseen", cache_dir=tmp_path)
    assert "other inputs" in caplog.text
    assert _digest(changed) == _digest(generate_split([world], other, "val_unseen"))
