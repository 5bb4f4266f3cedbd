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
