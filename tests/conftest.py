"""Fixtures every test module gets (issue 12: one definition instead of a copy per file)."""

from __future__ import annotations

import pytest
import torch as th


@pytest.fixture(autouse=True, scope="module")
def single_thread():
    """Tiny nets on shared cores: one intra-op thread is faster and keeps runs bit-reproducible."""
    previous = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(previous)
