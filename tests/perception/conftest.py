"""Fixtures shared by the perception tests."""

import pytest
import torch


@pytest.fixture(scope="module")
def one_torch_thread():
    """Run torch single-threaded for a module: tiny tensors gain nothing from 2 threads, and a busy core
    stalls them."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
