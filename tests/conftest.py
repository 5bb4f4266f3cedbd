import os

import pytest
import torch

from tests.helpers import torch_threads

torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs CUDA")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)


def pytest_configure(config):
    config.addinivalue_line("markers", "cuda: needs a CUDA device (skipped without one)")


@pytest.fixture
def single_thread():
    """torch single-threaded for one test (modules opt in with
    ``pytestmark = pytest.mark.usefixtures("single_thread")``): many small tensor ops on the
    shared 2-core machine run several times slower with two contending threads."""
    with torch_threads(1):
        yield


@pytest.fixture(scope="session")
def small_world(tmp_path_factory):
    """A tiny plane-world dataset (one train and one val scene of one frame each) for tests
    that run commands on real files (tests/test_engine.py's write_plane_world)."""
    from tests.test_engine import write_plane_world

    root = tmp_path_factory.mktemp("small_world")
    return write_plane_world(root, scenes=(("scene-a", 1), ("scene-v", 1)), val=("scene-v",))


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    """The tiny synthetic dataset of tests/test_synth.py's make_tiny, written once."""
    from tests.test_synth import make_tiny

    return make_tiny(tmp_path_factory.getbasetemp())


@pytest.fixture
def data(tiny, tmp_path):
    """A private copy of :func:`tiny` (the cases corrupt it)."""
    import shutil

    d = tmp_path / "data"
    shutil.copytree(tiny, d)
    return d


@pytest.fixture(scope="session")
def small_ckpt(small_world, tmp_path_factory):
    """An untrained checkpoint of the tiny demo network with :func:`small_world`'s prompts."""
    from gausstr.config import load_config
    from tests.test_cli_failures import _save_ckpt
    from tests.test_engine import tiny_overrides

    cfg = load_config("demo", tiny_overrides(small_world))
    return _save_ckpt(tmp_path_factory.mktemp("small_ckpt") / "model.pt", cfg, small_world)
