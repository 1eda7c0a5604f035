"""Shared test set-up: one torch thread per test process.

The suite runs on two pytest-xdist workers; with torch's default of one thread per core each small op of one
worker would wait for a core the other worker holds (seen here: tiny training loops 10x slower).
"""

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "slow: a costly end-to-end run (tests/test_quick_modes.py); CI runs it, -m 'not slow' skips it",
    )
