"""A private local Ray for the tests of one module (2 CPUs, no dashboard), started once and shut
down after the module; skips the tests that use it when Ray is not installed."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        yield ray
        return
    ray.init(address="local", num_cpus=2, num_gpus=0, include_dashboard=False,
             object_store_memory=128 * 2**20)
    try:
        yield ray
    finally:
        ray.shutdown()
