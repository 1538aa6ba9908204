"""Compiled engine kernels against their numpy references (bit for bit)."""

from __future__ import annotations

import numpy as np
import pytest

from swarmlink.sim.engine import arrival_order, arrival_order_reference


def _links(rng: np.random.Generator, n_links: int, n_robots: int, ties: bool):
    receiver = rng.integers(0, n_robots, n_links)
    if ties:
        # Few distinct arrival times: many equal keys that must keep input order.
        arrival = rng.integers(0, 4, n_links) * 0.013 + 7.0
    else:
        arrival = 7.0 + rng.random(n_links) * 0.3
    return receiver.astype(np.int64), arrival


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize(
    ("n_links", "n_robots"),
    [(0, 1), (1, 1), (5, 3), (200, 50), (3000, 40), (2000, 2)],  # 2 robots: big buckets
)
@pytest.mark.parametrize("ties", [False, True])
def test_arrival_order_matches_reference(seed, n_links, n_robots, ties):
    rng = np.random.default_rng(seed)
    receiver, arrival = _links(rng, n_links, n_robots, ties)
    got = arrival_order(receiver, arrival, n_robots)
    want = arrival_order_reference(receiver, arrival)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, want)


def test_arrival_order_single_arrival_time_keeps_input_order_per_receiver():
    receiver = np.array([2, 0, 2, 1, 0, 2], dtype=np.int64)
    arrival = np.full(6, 3.5)
    np.testing.assert_array_equal(arrival_order(receiver, arrival, 4), [1, 4, 3, 0, 2, 5])
