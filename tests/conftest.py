import os

import pytest

# One torch/BLAS thread per test process keeps CI timings stable on the 2-core machine.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

# `pytest -n auto --dist loadgroup` (the README's test command) runs one group per worker. A group is a
# test file, so each module-scoped fixture (a trained run, a collected dataset) is built once. The two
# tests that start a local Ray instance both run in test_data.py's group, so that two instances never
# run side by side (test_data.py's Ray test needs that file's `unsharded` fixture).
_RAY_GROUP = "test_data.py"
_RAY_TESTS = {"test_sweep_ray_backend", "test_ray_backend_on_a_local_instance_gives_the_same_dataset"}


def pytest_configure(config):  # known with xdist disabled too (`-p no:xdist`), where xdist does not register it
    config.addinivalue_line("markers", "xdist_group(name): tests of one group run on one xdist worker")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            group = _RAY_GROUP if item.originalname in _RAY_TESTS else item.path.name
            item.add_marker(pytest.mark.xdist_group(group))
