"""Fixtures shared by the tests that talk to a MAVLink peer in another process."""

from __future__ import annotations

import pytest
from mav_peer import Peer


@pytest.fixture
def peers():
    """Peers a test started; killed at teardown."""
    started: list[Peer] = []
    yield started
    for p in started:
        p.stop()
