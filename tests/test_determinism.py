"""Determinism across processes: the same seed gives the same house, episodes, rendered HNR
features and rollout metrics in two separate Python processes.

The two processes differ in ``PYTHONHASHSEED`` (so set / dict-order dependence would show) and
both run torch on one thread (float reductions are only repeatable for a fixed thread count).
Each prints SHA-256 digests of the exact bytes: spec JSON, mesh arrays, episode records,
feature tensors, metrics and trajectories.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent

_SCRIPT = """
import hashlib, json, sys
sys.path.insert(0, {tests!r})
import numpy as np
import torch
torch.set_num_threads(1)
import hnr_taichi
hnr_taichi.init("cpu")

def digest(*arrays):
    m = hashlib.sha256()
    for a in arrays:
        m.update(np.ascontiguousarray(a).tobytes())
    return m.hexdigest()

def digest_json(obj):
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()

out = {{}}
from hnr_taichi.world import World, generate_house
spec = generate_house(7, 4)
out["house_spec"] = hashlib.sha256(spec.to_json().encode()).hexdigest()
mesh = World.from_spec(spec).mesh
out["house_mesh"] = digest(mesh.vertices, mesh.faces, mesh.face_colors, mesh.face_object)

from vln_policy.episodes.generator import GeneratorConfig, generate_split, house_name
world = World.from_seed(1001, n_rooms=4, name=house_name(1001, 4))
split = generate_split([world], GeneratorConfig(seed=3, paths_per_house=2), "val_unseen")
out["episodes"] = digest_json(
    [[e.episode_id, e.instruction_text, e.start_position, e.start_yaw, e.reference_path]
     for e in split.episodes]
)
out["n_episodes"] = len(split.episodes)

from hnr_taichi.model import HNR, HNRConfig, candidate_poses, random_feature_cloud
torch.manual_seed(0)
model = HNR(HNRConfig.small(n_samples=32, dropout=0.0)).eval()
cloud = random_feature_cloud(800, size=(8.0, 8.0, 3.0), n_boxes=4, seed=1)
poses = candidate_poses([[2.0, 2.0, 0.0], [5.0, 3.0, 0.0]], n_views=3)
with torch.no_grad():
    rendered = model.render(cloud, poses)
out["hnr_features"] = digest(rendered.regions.numpy(), rendered.views.numpy())

from helpers import ENV, tiny_clip, tiny_episodes, tiny_policy, tiny_world
from vln_policy.agent import AgentConfig, LookaheadAgent, NavigationModels
from vln_policy.env import VLNEnv
clip = tiny_clip()
world = tiny_world()
agent = LookaheadAgent(
    NavigationModels(clip, tiny_policy(clip), None, None),
    AgentConfig(variant="single_view", waypoint_source="occupancy", gt_resolution=56,
                max_decisions=3),
)
results = agent.run([VLNEnv(world, ep, ENV) for ep in tiny_episodes(world, 2, seed=5)])
out["rollout_metrics"] = digest_json([r.metrics.as_dict() for r in results])
out["rollout_trajectories"] = digest(*[r.trajectory for r in results])
out["metrics"] = [r.metrics.as_dict() for r in results]
print("DIGESTS " + json.dumps(out))
"""


def _run(hash_seed: str) -> dict:
    env = {
        **os.environ,
        "PYTHONHASHSEED": hash_seed,
        "OMP_NUM_THREADS": "1",
        "HNR_TAICHI_ARCH": "cpu",
    }
    out = subprocess.run(
        [sys.executable, "-c", _SCRIPT.format(tests=str(TESTS))],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        env=env,
        cwd=TESTS.parent,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    line = next(x for x in out.stdout.splitlines() if x.startswith("DIGESTS "))
    return json.loads(line[len("DIGESTS ") :])


def test_same_seed_same_results_in_two_processes():
    a = _run("0")
    b = _run("12345")
    assert a.keys() == b.keys()
    for key in a:
        assert a[key] == b[key], key
    assert a["n_episodes"] > 0
    assert all(m["tl"] >= 0 for m in a["metrics"])
