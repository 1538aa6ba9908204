"""Message batches, the payload store and the neighbour table's geometry."""

from __future__ import annotations

import numpy as np
import pytest

from swarmlink.runtime.messages import MessageBatch, MessageKind, PayloadStore
from swarmlink.runtime.neighbors import NeighborTable, relative_geometry


def _batch(n: int, width: int, kind=MessageKind.ESTIMATE) -> MessageBatch:
    return MessageBatch.build(
        sender=np.arange(n),
        kind=kind,
        origin=np.arange(n) + 10,
        values=np.arange(n * width, dtype=float).reshape(n, width),
        size=np.full(n, 20),
    )


def test_concat_pads_narrower_batches_with_nan():
    merged = MessageBatch.concat([_batch(2, 1), _batch(3, 4), MessageBatch.empty()])
    assert merged.count == 5 and merged.values.shape == (5, 4)
    assert np.isnan(merged.values[:2, 1:]).all()
    np.testing.assert_array_equal(merged.values[2:], np.arange(12.0).reshape(3, 4))
    np.testing.assert_array_equal(merged.n_values, [1, 1, 4, 4, 4])


def test_payload_store_returns_payloads_in_requested_order_and_releases():
    store = PayloadStore()
    a = store.add(_batch(3, 2))
    b = store.add(_batch(2, 2, MessageKind.FLOOD))
    assert a.ref.tolist() == [0, 1, 2] and b.ref.tolist() == [3, 4]
    got = store.get(np.array([4, 0, 2]))
    assert got.ref.tolist() == [4, 0, 2]
    assert got.kind.tolist() == [MessageKind.FLOOD, MessageKind.ESTIMATE, MessageKind.ESTIMATE]
    store.release_below(3)
    assert store.stored == 2 and store.next_ref == 5
    with pytest.raises(KeyError):
        store.get(np.array([1]))
    with pytest.raises(KeyError):
        store.get(np.array([7]))


def test_azimuth_is_from_north_toward_east():
    geo = relative_geometry(np.array([[0.0, 10, 0], [10, 0, 0], [0, -10, 0], [-3, 0, 4]]), True)
    np.testing.assert_allclose(geo[:, 0], [10, 10, 10, 3])
    np.testing.assert_allclose(geo[:, 1], [0, np.pi / 2, np.pi, -np.pi / 2])
    np.testing.assert_array_equal(geo[:, 2], 0.0)
    spatial = relative_geometry(np.array([[3.0, 0, 4]]), False)
    np.testing.assert_allclose(spatial[0, :3], [5, np.pi / 2, np.arctan2(4, 3)])


def test_periodic_table_keeps_silent_neighbour_until_purge():
    table = NeighborTable(purge="periodic", purge_period_steps=5)
    cache = table.empty()
    here = np.zeros((1, 3))
    cache = table.receive(cache, 0, np.array([0]), np.array([7]), here, np.array([[3.0, 4, 0]]))
    for step in range(1, 5):
        cache = table.receive(
            cache,
            step,
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
            np.zeros((0, 3)),
            np.zeros((0, 3)),
        )
        entries = table.entries(cache, step)
        assert entries.sender.tolist() == [7] and entries.age.tolist() == [step]
        assert entries.range_m[0] == pytest.approx(5.0)
    cache = table.receive(
        cache, 5, np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    )
    assert table.entries(cache, 5).count == 0


def test_take_gathers_values_lazily_with_the_same_rows():
    src = MessageBatch.concat([_batch(4, 2), _batch(3, 6, MessageKind.NEIGHBORS)])
    rows = np.array([6, 0, 0, 5, -1, 3])
    taken = src.take(rows)
    again = taken.take(np.array([5, 1, 0]))
    # value_columns reads the source without materialising the (n, w) values.
    for width in (0, 1, 2, 6, 9):
        sel = np.array([3, 0, 5])
        got = taken.value_columns(sel, width)
        assert got.dtype == np.float64 and got.flags.c_contiguous
        np.testing.assert_array_equal(got, src.values[rows][sel, :width])
        mask = np.zeros(rows.size, dtype=bool)
        mask[[1, 4]] = True
        np.testing.assert_array_equal(
            taken.value_columns(mask, width), src.values[rows][mask, :width]
        )
    np.testing.assert_array_equal(
        again.value_columns(np.array([0, 2]), 4), src.values[[3, 6]][:, :4]
    )
    assert taken.width == 6 and taken.values.shape == (6, 6)
    np.testing.assert_array_equal(taken.values, src.values.take(rows, axis=0))
    np.testing.assert_array_equal(again.values, src.values[[3, 0, 6]])
    np.testing.assert_array_equal(taken.ref, src.ref[rows])
    # Materialised once, then the same array (and value_columns reads it).
    assert taken.values is taken.values
    np.testing.assert_array_equal(taken.value_columns(np.array([2]), 3), src.values[[0], :3])
    # Masks gather eagerly; empty selections keep the width.
    masked = src.take(src.kind == MessageKind.NEIGHBORS)
    np.testing.assert_array_equal(masked.values, src.values[4:])
    none = src.take(np.zeros(0, dtype=np.int64))
    assert none.count == 0 and none.values.shape == (0, 6)
    assert none.value_columns(np.zeros(0, dtype=np.int64), 3).shape == (0, 3)
    with pytest.raises(IndexError):
        src.take(np.array([7]))


def test_message_batch_is_immutable_and_keeps_its_constructor():
    b = _batch(3, 2)
    with pytest.raises(AttributeError):
        b.values = np.zeros((3, 2))
    with pytest.raises(AttributeError):
        b.sender = np.zeros(3, dtype=np.int64)
    rebuilt = MessageBatch(
        sender=b.sender,
        kind=b.kind,
        origin=b.origin,
        epoch=b.epoch,
        values=b.values,
        n_values=b.n_values,
        size=b.size,
        ref=b.ref,
    )
    assert rebuilt.values is b.values and rebuilt.count == 3
    refs = b.take(np.array([2, 1])).with_refs(10)
    assert refs.ref.tolist() == [10, 11]
    np.testing.assert_array_equal(refs.values, b.values[[2, 1]])


_BATCH_FIELDS = ("sender", "kind", "origin", "epoch", "values", "n_values", "size", "ref")


def _assert_same_batch(a: MessageBatch, b: MessageBatch) -> None:
    for f in _BATCH_FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and x.shape == y.shape, f
        np.testing.assert_array_equal(x, y, err_msg=f)


@pytest.mark.parametrize("n", [0, 1, 4])
def test_owned_batch_is_build_without_the_copies(n):
    # The law program hands its fresh arrays to MessageBatch._owned; it must give what
    # build() gives, scalar or per-message n_values and size alike.
    rng = np.random.default_rng(n)
    sender = np.arange(n, dtype=np.int64)
    origin = sender * 3 + 1
    values = rng.normal(size=(n, 5))
    for n_values, size in ((5, np.int64(33)), (np.arange(n, dtype=np.int64) + 1, 7)):
        ref = MessageBatch.build(
            sender=sender,
            kind=MessageKind.FLOOD,
            origin=origin,
            values=values,
            size=size,
            n_values=n_values,
        )
        got = MessageBatch._owned(sender, MessageKind.FLOOD, origin, values, n_values, size)
        _assert_same_batch(got, ref)
    with pytest.raises(ValueError):
        MessageBatch._owned(sender, 4, origin, np.zeros((n, 97)), 1, 1)


def test_concat_of_equal_widths_matches_the_padded_path():
    parts = [_batch(2, 3), _batch(1, 3, MessageKind.FLOOD), _batch(3, 3)]
    merged = MessageBatch.concat(parts)
    # The padded path (one narrower batch) on the same rows, then the narrow one cut.
    padded = MessageBatch.concat([*parts, _batch(1, 1)]).take(np.arange(6))
    _assert_same_batch(merged, padded)


def test_payload_store_get_of_the_whole_last_batch_is_that_batch():
    store = PayloadStore()
    store.add(_batch(2, 2))
    last = store.add(_batch(3, 4, MessageKind.FLOOD))
    got = store.get(last.ref)
    _assert_same_batch(got, last)
    # Any other selection of it still goes through take().
    _assert_same_batch(store.get(last.ref[::-1]), last.take(np.array([2, 1, 0])))
    _assert_same_batch(store.get(last.ref[:2]), last.take(np.array([0, 1])))


def test_concat_of_lazily_taken_batches_gathers_their_rows():
    # Taken batches (values not gathered yet, negative indices too) concatenate to the
    # rows their values would read, with and without padding.
    a = _batch(5, 3).take(np.array([4, -1, 0, 2]))
    b = _batch(3, 3, MessageKind.FLOOD).take(np.array([1, -3]))
    c = _batch(4, 1).take(np.array([3, 0]))
    for parts in ([a, b], [a, c, b], [c, a]):
        merged = MessageBatch.concat(parts)
        want = np.full((merged.count, merged.width), np.nan)
        row = 0
        for p in parts:
            want[row : row + p.count, : p.width] = _batch(1, 1).concat([p]).values
            row += p.count
        np.testing.assert_array_equal(merged.values, want)
        np.testing.assert_array_equal(merged.ref, np.concatenate([p.ref for p in parts]))
