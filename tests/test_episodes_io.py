"""Tests for vln_policy.episodes: Habitat frame conversion and R2R-CE file I/O."""

from __future__ import annotations

import gzip
import json
import math
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vln_policy.episodes import (
    Episode,
    EpisodeFileError,
    EpisodeSet,
    Goal,
    GroundTruth,
    read_episodes,
    read_ground_truth,
    write_episodes,
    write_ground_truth,
)
from vln_policy.episodes import habitat_frame as hf

# ----------------------------------------------------------------------------- frame convention


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate v by unit quaternion q = [x, y, z, w] (independent of the code under test)."""
    x, y, z, w = q
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    return r @ v


def test_position_convention_known_values():
    np.testing.assert_allclose(hf.habitat_to_world_position([1.0, 2.0, 3.0]), [1.0, -3.0, 2.0])
    np.testing.assert_allclose(hf.world_to_habitat_position([1.0, -3.0, 2.0]), [1.0, 2.0, 3.0])
    # habitat up (+y) is world up (+z); habitat -z is world +y
    np.testing.assert_allclose(hf.habitat_to_world_position([0, 1, 0]), [0, 0, 1])
    np.testing.assert_allclose(hf.habitat_to_world_position([0, 0, -1]), [0, 1, 0])
    batch = np.arange(12.0).reshape(2, 2, 3)
    assert hf.habitat_to_world_position(batch).shape == (2, 2, 3)


def test_yaw_convention_known_values():
    # identity: agent faces habitat -z = world +y, yaw pi/2
    assert hf.habitat_quaternion_to_world_yaw([0, 0, 0, 1]) == pytest.approx(math.pi / 2)
    s = math.sin(math.pi / 4)
    # +90 deg about habitat +y turns -z into -x: world yaw pi (wrapped to -pi)
    assert abs(hf.habitat_quaternion_to_world_yaw([0, s, 0, s])) == pytest.approx(math.pi)
    # -90 deg about +y turns -z into +x: world yaw 0
    assert hf.habitat_quaternion_to_world_yaw([0, -s, 0, s]) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(hf.world_yaw_to_habitat_quaternion(math.pi / 2), [0, 0, 0, 1])
    np.testing.assert_allclose(hf.yaw_to_world_quaternion(math.pi / 2), [0, 0, s, s])


@settings(max_examples=50, deadline=None)
@given(st.floats(-math.pi, math.pi, allow_nan=False))
def test_yaw_matches_rotated_forward_vector(angle):
    q = np.array([0.0, math.sin(angle / 2), 0.0, math.cos(angle / 2)])
    forward_h = quat_rotate(q, np.array([0.0, 0.0, -1.0]))
    forward_w = hf.habitat_to_world_position(forward_h)
    yaw = hf.habitat_quaternion_to_world_yaw(q)
    np.testing.assert_allclose(forward_w, [math.cos(yaw), math.sin(yaw), 0.0], atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(st.floats(-10, 10, allow_nan=False), st.floats(-10, 10, allow_nan=False))
def test_round_trips(yaw, x):
    p = np.array([x, 2.0 * x - 1.0, -x / 3.0])
    np.testing.assert_allclose(hf.habitat_to_world_position(hf.world_to_habitat_position(p)), p)
    np.testing.assert_allclose(hf.world_to_habitat_position(hf.habitat_to_world_position(p)), p)
    back = hf.habitat_quaternion_to_world_yaw(hf.world_yaw_to_habitat_quaternion(yaw))
    assert math.cos(back - yaw) == pytest.approx(1.0)
    assert -math.pi <= back < math.pi
    back_w = hf.world_quaternion_to_yaw(hf.yaw_to_world_quaternion(yaw))
    assert math.cos(back_w - yaw) == pytest.approx(1.0)
    q = hf.world_yaw_to_habitat_quaternion(yaw)
    q2 = hf.world_yaw_to_habitat_quaternion(hf.habitat_quaternion_to_world_yaw(-q))
    assert abs(float(np.dot(q, q2))) == pytest.approx(1.0)  # same rotation up to sign


def test_non_yaw_and_bad_quaternions_rejected():
    with pytest.raises(ValueError, match="yaw"):
        hf.habitat_quaternion_to_world_yaw([0.3, 0.0, 0.0, math.sqrt(1 - 0.09)])
    with pytest.raises(ValueError, match="unit"):
        hf.habitat_quaternion_to_world_yaw([0.0, 0.5, 0.0, 0.5])
    with pytest.raises(ValueError, match="shape"):
        hf.habitat_quaternion_to_world_yaw([0.0, 1.0, 0.0])


# ----------------------------------------------------------------------------- R2R-CE sample

# Two episodes written the way real R2R-CE val_unseen files are (habitat frame, y up).
R2R_CE_SAMPLE = {
    "episodes": [
        {
            "episode_id": 71,
            "trajectory_id": 4,
            "scene_id": "mp3d/2azQ1b91cZZ/2azQ1b91cZZ.glb",
            "start_position": [-16.267200469970703, 0.17669875919818878, 0.8129900097846985],
            "start_rotation": [0, 0.9659258262890683, 0, -0.25881904510252074],
            "info": {"geodesic_distance": 6.425095558166504},
            "goals": [
                {
                    "position": [-12.337400436401367, 0.17669875919818878, -0.5669500231742859],
                    "radius": 3.0,
                }
            ],
            "instruction": {
                "instruction_text": "Walk past the sofa and stop next to the glass door.",
                "instruction_tokens": [2384, 1582, 2202, 2035, 103, 2150, 2376, 1537, 2202, 942]
                + [0] * 190,
            },
            "reference_path": [
                [-16.267200469970703, 0.17669875919818878, 0.8129900097846985],
                [-14.1, 0.17669875919818878, 0.2],
                [-12.337400436401367, 0.17669875919818878, -0.5669500231742859],
            ],
        },
        {
            "episode_id": 72,
            "trajectory_id": 4,
            "scene_id": "mp3d/2azQ1b91cZZ/2azQ1b91cZZ.glb",
            "start_position": [-16.267200469970703, 0.17669875919818878, 0.8129900097846985],
            "start_rotation": [-0.0, 0.0, -0.0, 1.0],
            "info": {"geodesic_distance": 6.425095558166504},
            "goals": [
                {"position": [-12.337400436401367, 0.17669875919818878, -0.5669500231742859]}
            ],
            "instruction": {
                "instruction_text": "Go forward, pass the couch, wait by the door.",
                "instruction_tokens": [],
            },
            "reference_path": [[-16.2672, 0.1767, 0.8130], [-12.3374, 0.1767, -0.5670]],
        },
    ],
    "instruction_vocab": {
        "word_list": ["<PAD>", "<UNK>", "walk"],
        "word2idx_dict": {"<PAD>": 0, "<UNK>": 1, "walk": 2},
        "num_vocab": 3,
        "UNK_INDEX": 1,
        "PAD_INDEX": 0,
    },
}

GT_SAMPLE = {
    "71": {
        "locations": [[-16.2672, 0.1767, 0.8130], [-16.0, 0.1767, 0.7], [-15.8, 0.1767, 0.6]],
        "forward_steps": 2,
        "actions": [2, 1, 1, 0],
    }
}


def write_gz(path, obj) -> None:
    with gzip.open(path, "wt", encoding="utf-8") as fh:
        json.dump(obj, fh)


@pytest.fixture
def sample_file(tmp_path):
    p = tmp_path / "val_unseen.json.gz"
    write_gz(p, R2R_CE_SAMPLE)
    return p


def test_real_format_sample_loads_in_world_frame(sample_file):
    eps = read_episodes(sample_file)  # no recorded frame: habitat
    assert len(eps) == 2 and eps.ids == ("71", "72")
    ep = eps.get(71)
    assert ep is eps["71"]
    # habitat (x, y, z) -> world (x, -z, y): the floor height becomes z
    np.testing.assert_allclose(ep.start_position, [-16.2672004699, -0.8129900097, 0.1766987591])
    np.testing.assert_allclose(ep.goal_position, [-12.3374004363, 0.5669500231, 0.1766987591])
    assert ep.goal.radius == 3.0
    assert eps.get(72).goal.radius == 3.0  # missing radius: R2R-CE default
    # 210 deg about habitat +y: world yaw = 210 deg + 90 deg = 300 deg = -60 deg
    assert ep.start_yaw == pytest.approx(math.radians(-60.0))
    assert eps.get(72).start_yaw == pytest.approx(math.pi / 2)
    assert ep.reference_path_array.shape == (3, 3)
    np.testing.assert_allclose(ep.reference_path_array[1], [-14.1, -0.2, 0.1766987591])
    assert ep.geodesic_distance == pytest.approx(6.4250955)
    assert len(ep.instruction_tokens) == 200
    assert ep.instruction_text.startswith("Walk past the sofa")
    assert eps.instruction_vocab["num_vocab"] == 3
    # the start heading points along the converted forward vector
    q = np.array(R2R_CE_SAMPLE["episodes"][0]["start_rotation"])
    fwd = hf.habitat_to_world_position(quat_rotate(q, np.array([0.0, 0.0, -1.0])))
    np.testing.assert_allclose(fwd[:2], [math.cos(ep.start_yaw), math.sin(ep.start_yaw)])


def test_ground_truth_sample_loads(tmp_path):
    p = tmp_path / "val_unseen_gt.json.gz"
    write_gz(p, GT_SAMPLE)
    gt = read_ground_truth(p)
    rec = gt.get(71)
    assert rec.forward_steps == 2 and rec.actions == (2, 1, 1, 0)
    np.testing.assert_allclose(rec.locations_array[0], [-16.2672, -0.8130, 0.1767])
    with pytest.raises(KeyError, match="no ground truth for episode_id '5'"):
        gt.get(5)


@pytest.mark.parametrize("frame", ["world", "habitat"])
def test_write_read_round_trip(sample_file, tmp_path, frame):
    eps = read_episodes(sample_file)
    out = write_episodes(tmp_path / "sub" / f"{frame}.json.gz", eps, frame=frame)
    with gzip.open(out, "rt") as fh:
        raw = json.load(fh)
    assert raw["frame"] == frame
    assert raw["episodes"][0]["episode_id"] == 71  # numeric ids stay JSON integers
    again = read_episodes(out)
    assert again.instruction_vocab == eps.instruction_vocab
    for a, b in zip(eps, again, strict=True):
        assert a.episode_id == b.episode_id and a.instruction_text == b.instruction_text
        np.testing.assert_allclose(a.start_position, b.start_position, atol=1e-12)
        np.testing.assert_allclose(a.reference_path_array, b.reference_path_array, atol=1e-12)
        assert math.cos(a.start_yaw - b.start_yaw) == pytest.approx(1.0)
    if frame == "habitat":  # habitat output reproduces the original coordinates
        np.testing.assert_allclose(
            raw["episodes"][0]["start_position"], R2R_CE_SAMPLE["episodes"][0]["start_position"]
        )
    assert not [f for f in os.listdir(out.parent) if f.endswith(".tmp")]  # atomic: no leftovers


def test_ground_truth_round_trip(tmp_path):
    rec = GroundTruth("3", ((0.0, 0.0, 0.0), (0.25, 0.0, 0.0)), 1, (1, 0))
    out = write_ground_truth(tmp_path / "gt.json.gz", [rec])
    back = read_ground_truth(out)
    assert back.get("3") == rec
    with pytest.raises(EpisodeFileError, match="frame"):
        read_ground_truth(out, frame="habitat")


def test_recorded_frame_conflict_rejected(sample_file, tmp_path):
    out = write_episodes(tmp_path / "w.json.gz", read_episodes(sample_file), frame="world")
    assert read_episodes(out, frame="world").ids == ("71", "72")
    with pytest.raises(EpisodeFileError, match="records frame 'world'"):
        read_episodes(out, frame="habitat")
    with pytest.raises(ValueError, match="frame: expected one of"):
        read_episodes(out, frame="opengl")  # type: ignore[arg-type]


def test_atomic_write_keeps_old_file_on_failure(sample_file, tmp_path):
    target = tmp_path / "keep.json.gz"
    write_episodes(target, read_episodes(sample_file))
    before = target.read_bytes()
    with pytest.raises(TypeError):
        write_episodes(target, [object()])  # type: ignore[list-item]
    with pytest.raises(TypeError, match="JSON serializable"):  # fails while writing the temp file
        write_episodes(target, read_episodes(sample_file), instruction_vocab={"x": object()})
    assert target.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == sorted(["keep.json.gz", "val_unseen.json.gz"])


# ----------------------------------------------------------------------------- bad input


def test_missing_file(tmp_path):
    missing = tmp_path / "nope.json.gz"
    with pytest.raises(ValueError, match="nope.json.gz"):
        read_episodes(missing)
    with pytest.raises(FileNotFoundError):
        read_ground_truth(missing)


def test_bad_gzip_and_bad_json(tmp_path):
    plain = tmp_path / "plain.json.gz"
    plain.write_text(json.dumps(R2R_CE_SAMPLE))
    with pytest.raises(EpisodeFileError, match="plain.json.gz: not a valid gzip"):
        read_episodes(plain)
    broken = tmp_path / "broken.json.gz"
    with gzip.open(broken, "wt") as fh:
        fh.write('{"episodes": [')
    with pytest.raises(EpisodeFileError, match="broken.json.gz: invalid JSON"):
        read_episodes(broken)
    nokey = tmp_path / "nokey.json.gz"
    write_gz(nokey, {"instruction_vocab": {}})
    with pytest.raises(EpisodeFileError, match="missing top-level key 'episodes'"):
        read_episodes(nokey)


def mutated(tmp_path, name, change):
    data = json.loads(json.dumps(R2R_CE_SAMPLE))
    change(data["episodes"][1])
    p = tmp_path / f"{name}.json.gz"
    write_gz(p, data)
    return p


@pytest.mark.parametrize(
    ("name", "change", "message"),
    [
        ("nogoals", lambda e: e.pop("goals"), "episode 72: missing key 'goals'"),
        ("nostart", lambda e: e.pop("start_position"), "missing key 'start_position'"),
        ("empty", lambda e: e["instruction"].update(instruction_text="  "), "empty instruction"),
        (
            "long",
            lambda e: e["instruction"].update(instruction_text="go " * 201),
            "at most 200 words, got 201",
        ),
        ("tilted", lambda e: e.update(start_rotation=[0.2, 0.0, 0.0, 0.98]), "yaw"),
        ("badpos", lambda e: e.update(start_position=[1.0, 2.0]), "start_position"),
    ],
)
def test_bad_episode_names_file_and_episode(tmp_path, name, change, message):
    p = mutated(tmp_path, name, change)
    with pytest.raises(EpisodeFileError, match=message) as info:
        read_episodes(p)
    assert f"{name}.json.gz" in str(info.value) and "72" in str(info.value)
    lenient = read_episodes(p, strict=False)  # the rest of the file still loads
    assert lenient.ids == ("71",)
    assert lenient.rejected[0][0] == "72"


def test_missing_episode_id_lookup(sample_file):
    eps = read_episodes(sample_file)
    with pytest.raises(KeyError, match="val_unseen.json.gz: no episode with episode_id '999'"):
        eps.get(999)
    assert 71 in eps and 999 not in eps


def test_episode_record_validation():
    goal = (Goal((1.0, 2.0, 0.0)),)
    ep = Episode("a", 1, "house_0", (0, 0, 0), 7.0, goal, "walk to the red chair")
    assert -math.pi <= ep.start_yaw < math.pi and ep.start_yaw == pytest.approx(7.0 - 2 * math.pi)
    assert ep.start_position == (0.0, 0.0, 0.0) and ep.reference_path == ()
    with pytest.raises(ValueError, match="goals"):
        Episode("a", 1, "house_0", (0, 0, 0), 0.0, (), "walk")
    with pytest.raises(ValueError, match="radius: expected > 0"):
        Goal((0, 0, 0), radius=0.0)
    with pytest.raises(ValueError, match="duplicate episode_id 'a'"):
        EpisodeSet((ep, ep))
    with pytest.raises(ValueError, match="actions"):
        GroundTruth("a", ((0, 0, 0),), 0, (7,))
