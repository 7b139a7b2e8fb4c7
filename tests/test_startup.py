"""The bench's start-up table: a real service process, a real MAVLink peer, a replay."""

from __future__ import annotations

import math
import re

from companion.bench import startup


def test_startup_table_times_real_starts_and_the_replay():
    text = startup.measure(starts=1, frames=20)
    rows = dict(re.findall(r"^\| (file|synthetic) \| ([\d.]+) \|", text, re.M))
    assert set(rows) == {"file", "synthetic"}, text
    for source, median in rows.items():
        # a navigation message arrived, after the process had at least been started
        assert 0.0 < float(median) < 60.0, (source, text)
    m = re.search(r"([\d.]+) s wall = ([\d.]+) s processing \+ (-?[\d.]+) s start-up", text)
    assert m, text
    wall, processing, overhead = map(float, m.groups())
    assert 0.0 < processing < wall and math.isclose(wall - processing, overhead, abs_tol=0.01)
