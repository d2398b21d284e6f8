"""Shared test fixtures."""

import pytest
import torch

# The abstraction tests' box auto-encoder run (built once per session, only read).
from abstraction_runs import vae_run  # noqa: F401


@pytest.fixture(scope="module")
def one_torch_thread():
    """Many tiny ops: on a 2-core machine one torch thread is several times faster."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
