"""NeighborCache: latest value per (receiver, sender), ages, hold/drop views, purge."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmlink.estimation.base import MissingPolicy
from swarmlink.graph import EdgeList
from swarmlink.runtime.cache import NeighborCache


def test_merge_then_view_reports_values_and_ages() -> None:
    cache = NeighborCache.empty(2)
    cache = cache.merge([0, 1], [5, 5], [[1.0, 2.0], [3.0, 4.0]], step=3)
    cache = cache.merge([0], [7], [[9.0, 9.5]], step=4)
    view = cache.view(4, [0, 0, 1], [5, 7, 5], [0.5, 0.25, 1.0], n_receivers=2)
    np.testing.assert_array_equal(view.receiver, [0, 0, 1])
    np.testing.assert_array_equal(view.sender, [5, 7, 5])
    np.testing.assert_array_equal(view.values, [[1.0, 2.0], [9.0, 9.5], [3.0, 4.0]])
    np.testing.assert_array_equal(view.age, [1, 0, 1])
    np.testing.assert_array_equal(view.weight, [0.5, 0.25, 1.0])
    assert view.n_receivers == 2


def test_last_delivery_of_a_step_wins_and_later_steps_replace() -> None:
    cache = NeighborCache.empty(1).merge([0, 0, 0], [2, 2, 3], [[1.0], [2.0], [5.0]], step=0)
    view = cache.view(0, [0, 0], [2, 3], n_receivers=1)
    np.testing.assert_array_equal(view.values[:, 0], [2.0, 5.0])
    cache = cache.merge([0], [3], [[6.0]], step=2)
    view = cache.view(2, [0, 0], [2, 3], n_receivers=1)
    np.testing.assert_array_equal(view.values[:, 0], [2.0, 6.0])
    np.testing.assert_array_equal(view.age, [2, 0])


def test_hold_and_drop_policies() -> None:
    cache = NeighborCache.empty(1).merge([0, 0, 0], [1, 2, 3], [[1.0], [2.0], [3.0]], step=0)
    cache = cache.merge([0], [2], [[20.0]], step=5)
    rec, snd = [0, 0, 0], [1, 2, 3]
    hold_all = cache.view(5, rec, snd, n_receivers=1, policy=MissingPolicy.HOLD)
    np.testing.assert_array_equal(hold_all.sender, [1, 2, 3])
    hold_4 = cache.view(5, rec, snd, n_receivers=1, max_age_steps=4)
    np.testing.assert_array_equal(hold_4.sender, [2])
    drop = cache.view(5, rec, snd, n_receivers=1, policy=MissingPolicy.DROP)
    np.testing.assert_array_equal(drop.sender, [2])
    np.testing.assert_array_equal(drop.values[:, 0], [20.0])
    later = cache.view(6, rec, snd, n_receivers=1, policy="drop")
    assert later.sender.size == 0


def test_view_only_believed_links_and_never_heard_links_are_left_out() -> None:
    cache = NeighborCache.empty(1).merge([0, 1], [1, 0], [[1.0], [2.0]], step=0)
    # Link 0←1 is no longer believed (robots moved apart); 0←2 was never heard.
    view = cache.view(1, [0, 1], [2, 0], n_receivers=2)
    np.testing.assert_array_equal(view.receiver, [1])
    np.testing.assert_array_equal(view.sender, [0])


def test_view_edges_sorts_like_an_edge_list() -> None:
    edges = EdgeList.from_pairs([0, 1, 1, 2], [1, 0, 2, 1], 3)
    cache = NeighborCache.empty(1).merge(edges.sender, edges.receiver, [[1.0]] * 4, step=0)
    cache = cache.merge(edges.receiver, edges.sender, edges.sender[:, None] * 1.0, step=1)
    view = cache.view_edges(1, edges, np.arange(4.0))
    np.testing.assert_array_equal(view.receiver, edges.receiver)
    np.testing.assert_array_equal(view.sender, edges.sender)
    np.testing.assert_array_equal(view.values[:, 0], edges.sender)
    np.testing.assert_array_equal(view.weight, np.arange(4.0))


def test_purge_forgets_old_values() -> None:
    cache = NeighborCache.empty(1).merge([0], [1], [[1.0]], step=0)
    cache = cache.merge([0], [2], [[2.0]], step=3)
    purged = cache.purge(2)
    assert purged.size == 1
    np.testing.assert_array_equal(purged.sender, [2])
    assert cache.purge(0) is cache


def test_bad_input_is_rejected() -> None:
    cache = NeighborCache.empty(2)
    with pytest.raises(ValueError, match="values must be"):
        cache.merge([0], [1], [[1.0]], step=0)
    with pytest.raises(ValueError, match="differ in length"):
        cache.merge([0, 1], [1], [[1.0, 2.0]], step=0)
    with pytest.raises(ValueError, match="ids must lie"):
        cache.merge([-1], [1], [[1.0, 2.0]], step=0)
    cache = cache.merge([0], [1], [[1.0, 2.0]], step=5)
    with pytest.raises(ValueError, match="precedes"):
        cache.merge([0], [1], [[1.0, 2.0]], step=4)
    with pytest.raises(ValueError, match="precedes"):
        cache.view(4, [0], [1], n_receivers=1)
    with pytest.raises(ValueError, match="receiver indices"):
        cache.view(5, [1], [1], n_receivers=1)
    with pytest.raises(ValueError, match="max_age_steps"):
        cache.view(5, [0], [1], n_receivers=1, max_age_steps=-1)
    with pytest.raises(ValueError, match="strictly increasing"):
        NeighborCache(np.array([2, 1]), np.zeros((2, 1)), np.zeros(2, dtype=np.int64))


deliveries = st.lists(
    st.lists(
        st.tuples(st.integers(0, 3), st.integers(0, 5), st.floats(-10, 10)),
        max_size=12,
    ),
    min_size=1,
    max_size=6,
)


@settings(max_examples=60, deadline=None)
@given(batches=deliveries, max_age=st.integers(0, 3))
def test_matches_a_dictionary_model(batches, max_age) -> None:
    cache = NeighborCache.empty(1)
    model: dict[tuple[int, int], tuple[float, int]] = {}
    for step, batch in enumerate(batches):
        rec = [b[0] for b in batch]
        snd = [b[1] for b in batch]
        val = [[b[2]] for b in batch]
        cache = cache.merge(rec, snd, np.array(val).reshape(len(batch), 1), step)
        for r, s, v in batch:
            model[(r, s)] = (v, step)
    step = len(batches) - 1
    rec_all = np.repeat(np.arange(4), 6)
    snd_all = np.tile(np.arange(6), 4)
    view = cache.view(step, rec_all, snd_all, n_receivers=4, max_age_steps=max_age)
    expect = sorted((r, s, v, step - t) for (r, s), (v, t) in model.items() if step - t <= max_age)
    got = sorted(
        zip(
            view.receiver.tolist(),
            view.sender.tolist(),
            view.values[:, 0].tolist(),
            view.age.tolist(),
            strict=True,
        )
    )
    assert got == expect


@pytest.mark.parametrize("max_age", [0, 2, np.iinfo(np.int64).max])
def test_view_rows_kernel_matches_reference(max_age):
    from swarmlink.runtime.cache import _view_rows, _view_rows_reference

    rng = np.random.default_rng(11)
    empty = np.zeros(0, dtype=np.int64)
    cases = [(empty, empty), (empty, np.array([3, 3, 9])), (np.array([4]), empty)]
    for _ in range(30):
        key = np.unique(rng.integers(-50, 2**40, rng.integers(1, 300)))
        want = np.sort(
            np.concatenate(
                [
                    rng.choice(key, rng.integers(0, 200)),  # hits, with repeats
                    rng.integers(-100, 2**40 + 100, rng.integers(0, 200)),  # misses
                    [key[0] - 1, key[-1], key[-1] + 1],  # both ends
                ]
            )
        ).astype(np.int64)
        cases.append((key.astype(np.int64), want))
    for n_case, (key, want) in enumerate(cases):
        arrived = rng.integers(0, 6, key.size).astype(np.int64)
        step = 5 if n_case % 4 else 3  # some stored arrivals after the step: early
        got = _view_rows(key, arrived, want, step, max_age)
        expect = _view_rows_reference(key, arrived, want, step, max_age)
        assert got[3] == expect[3]
        for g, e in zip(got[:3], expect[:3], strict=True):
            assert g.dtype == np.int64
            np.testing.assert_array_equal(g, e)


def test_view_link_locates_each_entry_among_the_links_asked_for():
    rng = np.random.default_rng(5)
    cache = NeighborCache.empty(1)
    rec = rng.integers(0, 30, 400)
    snd = rng.integers(0, 50, 400)
    cache = cache.merge(rec, snd, rng.random((400, 1)), 3)
    for shuffled in (False, True):
        q_rec = np.repeat(np.arange(30), 6)
        q_snd = np.tile(np.arange(0, 60, 10), 30)
        if shuffled:
            perm = rng.permutation(q_rec.size)
            q_rec, q_snd = q_rec[perm], q_snd[perm]
        view = cache.view(5, q_rec, q_snd, n_receivers=30, max_age_steps=10)
        assert view.link is not None and view.link.size == view.receiver.size > 0
        np.testing.assert_array_equal(q_rec[view.link], view.receiver)
        np.testing.assert_array_equal(q_snd[view.link], view.sender)
