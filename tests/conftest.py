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
