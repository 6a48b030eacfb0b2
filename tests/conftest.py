import os

import pytest
import torch
from hypothesis import HealthCheck, settings

os.environ.setdefault("HNR_TAICHI_ARCH", "cpu")

settings.register_profile(
    "ci",
    max_examples=25,
    deadline=None,
    derandomize=True,  # the same examples every run: CI is not flaky
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session", autouse=True)
def _taichi_cpu():
    import hnr_taichi

    torch.set_num_threads(min(2, torch.get_num_threads()))
    hnr_taichi.init("cpu")
    yield


@pytest.fixture
def free_port() -> int:
    """A free TCP port on 127.0.0.1 (the rendezvous of a two-process DDP test)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def tiny_policy_training() -> dict:
    """The `PolicyTrainConfig` settings of the policy-training tests: a tiny model, 56 px
    views, 2 decisions, a fixed teacher mix, a checkpoint every iteration, no progress bar."""
    return dict(
        max_decisions=2,
        resolution=56,
        hidden_size=32,
        n_layers=1,
        n_heads=2,
        ffn_size=32,
        teacher_start=0.5,
        teacher_end=0.5,
        checkpoint_every=1,
        progress=False,
    )
