"""Fixtures shared by the training tests."""

from __future__ import annotations

import pytest


@pytest.fixture
def one_thread():
    """torch on one intra-op thread for the test (xdist runs a test per core already)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
