"""Packet stack: budget, strict FIFO prefix, oversize rejection, drops, pacing, framing."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmlink.radio import codec
from swarmlink.radio import stack as sk

FLOATCOUNTER = 27  # "24floatcounter" + float


def run_steps(state, offers, steps, now_fn=None):
    """Enqueue `offers[t]` = (owner, size) arrays at step t, then pack; collect results."""
    results = []
    next_ref = 0
    for t in range(steps):
        owner, size = offers(t) if callable(offers) else offers[t]
        refs = np.arange(next_ref, next_ref + len(owner))
        next_ref += len(owner)
        state, _ = sk.enqueue(state, owner, size, refs, step=t)
        now = None if now_fn is None else now_fn(t)
        state, res = sk.pack(state, step=t, now_s=now)
        results.append(res)
    return state, results


def check_counters(state):
    c = state.counters
    queued = state.queue_length()
    assert np.array_equal(c.enqueued, c.sent + c.rejected_oversize + c.dropped_queue_full + queued)


# --- budget and FIFO ---------------------------------------------------------------------

offer_lists = st.lists(
    st.lists(st.tuples(st.integers(0, 3), st.integers(1, 260)), max_size=12),
    min_size=1,
    max_size=12,
)


@settings(max_examples=150, deadline=None)
@given(offer_lists, st.sampled_from([60, 190, 250]), st.sampled_from([None, 4]))
def test_never_over_budget_fifo_and_counters(offers, budget, bound):
    cfg = sk.StackConfig(payload_budget_bytes=budget, max_queue_messages=bound)
    state = sk.init_stack(4, cfg)
    arrays = [
        (np.array([o for o, _ in step], dtype=np.int64), np.array([s for _, s in step], np.int64))
        for step in offers
    ]
    state, results = run_steps(state, arrays, len(arrays))
    sent_refs: dict[int, list[int]] = {r: [] for r in range(4)}
    for res in results:
        assert np.all(res.payload_bytes <= cfg.effective_budget_bytes)
        want = np.bincount(res.sent_owner, weights=res.sent_size_bytes + 2, minlength=4) + 4
        assert np.array_equal(res.payload_bytes, want.astype(np.int64))
        assert np.array_equal(res.frame_bytes, res.payload_bytes + codec.PACKET_HEADER_BYTES)
        for r in range(4):
            sl = slice(res.message_offsets[r], res.message_offsets[r + 1])
            assert np.all(res.sent_owner[sl] == r)
            sent_refs[r].extend(res.sent_ref[sl].tolist())
    for r in range(4):
        # refs were assigned in enqueue order, so FIFO means increasing refs per robot.
        assert sent_refs[r] == sorted(sent_refs[r])
    check_counters(state)


def test_packet_is_the_longest_prefix_and_stops_at_first_misfit():
    state = sk.init_stack(1)
    state, _ = sk.enqueue(state, [0, 0, 0], [100, 100, 10], [1, 2, 3])
    state, res = sk.pack(state, step=0)
    # 4 + 102 = 106 fits; +102 = 208 > 190; the 10-byte message behind it must wait.
    assert res.sent_ref.tolist() == [1]
    assert res.payload_bytes.tolist() == [106]
    state, res = sk.pack(state, step=1)
    assert res.sent_ref.tolist() == [2, 3]
    assert res.sent_wait_steps.tolist() == [1, 1]


def test_exact_fit_is_accepted():
    state = sk.init_stack(1)
    # 4 + (27 + 2) * 6 = 178; + (6 + 2) = 186; + 4 more bytes: one of size 2 -> 190 exactly.
    state, _ = sk.enqueue(state, [0] * 8, [27] * 6 + [6, 2], np.arange(8))
    state, res = sk.pack(state, step=0)
    assert res.payload_bytes.tolist() == [190]
    assert res.n_messages.tolist() == [8]


def test_oversized_message_is_rejected_and_does_not_block():
    state = sk.init_stack(2)
    cfg = state.config
    assert cfg.max_message_bytes == 190 - 4 - 2
    state, enq = sk.enqueue(state, [0, 0, 0, 1], [27, 185, 27, 184], [1, 2, 3, 4])
    assert enq.rejected_oversize.tolist() == [False, True, False, False]
    assert enq.accepted.tolist() == [True, False, True, True]
    state, res = sk.pack(state, step=0)
    assert res.sent_ref.tolist() == [1, 3, 4]
    assert state.counters.rejected_oversize.tolist() == [1, 0]
    check_counters(state)


def test_drop_tail_queue_bound():
    state = sk.init_stack(2, sk.StackConfig(max_queue_messages=3))
    state, enq = sk.enqueue(state, [0, 1, 0, 0, 0, 0], [10] * 6, np.arange(6))
    assert enq.dropped_queue_full.tolist() == [False, False, False, False, True, True]
    state, enq = sk.enqueue(state, [0, 1], [10, 10], [6, 7])
    assert enq.dropped_queue_full.tolist() == [True, False]
    assert state.queue_length().tolist() == [3, 2]
    assert state.counters.dropped_queue_full.tolist() == [3, 0]
    check_counters(state)


def test_priority_classes_then_fifo():
    state = sk.init_stack(1)
    state, _ = sk.enqueue(state, [0, 0, 0, 0], [10] * 4, [1, 2, 3, 4], priority=[2, 0, 2, 0])
    state, _ = sk.enqueue(state, [0], [10], [5], priority=1)
    state, res = sk.pack(state, step=0)
    assert res.sent_ref.tolist() == [2, 4, 5, 1, 3]
    assert res.sent_priority.tolist() == [0, 0, 1, 2, 2]


# --- load and backlog ----------------------------------------------------------------------


@pytest.mark.parametrize(("per_step", "grows"), [(8, True), (6, False)])
def test_backlog_grows_only_above_budget(per_step, grows):
    # Each floatcounter costs 29 bytes: 6 per step = 178 <= 190 fits, 8 = 236 does not.
    n = 5
    owners = np.repeat(np.arange(n), per_step)
    sizes = np.full(owners.size, FLOATCOUNTER)
    state, results = run_steps(sk.init_stack(n), lambda t: (owners, sizes), 200)
    lengths = np.array([r.queue_length for r in results])
    if grows:
        # 6 of the 8 leave per step: the backlog grows by 2 per step and per robot.
        assert np.array_equal(lengths[-1], np.full(n, 2 * 200))
        # Message m of a robot arrives at step m // 8 and leaves at step m // 6: at step 199
        # messages 1194..1199 leave, enqueued at step 149, so the delay grew to 50 steps.
        assert np.all(results[-1].sent_wait_steps == 50)
        assert np.all(results[100].sent_wait_steps == 25)
    else:
        assert lengths.max() == 0
        assert all(np.all(r.sent_wait_steps == 0) for r in results)
    check_counters(state)


def test_empty_queue_still_sends_header_packet():
    _, res = sk.pack(sk.init_stack(3), step=0)
    assert res.transmitted.all()
    assert res.payload_bytes.tolist() == [4, 4, 4]
    assert res.frame_bytes.tolist() == [44, 44, 44]
    _, res = sk.pack(sk.init_stack(3, sk.StackConfig(send_empty_packets=False)), step=0)
    assert not res.transmitted.any()
    assert res.frame_bytes.tolist() == [0, 0, 0]


def test_can_send_mask_keeps_queue():
    state = sk.init_stack(2)
    state, _ = sk.enqueue(state, [0, 1], [10, 10], [1, 2])
    state, res = sk.pack(state, step=0, can_send=[False, True])
    assert res.sent_ref.tolist() == [2]
    assert res.transmitted.tolist() == [False, True]
    assert state.queue_length().tolist() == [1, 0]


# --- framing and pacing --------------------------------------------------------------------


def test_frame_clamp_and_fragmentation():
    clamp = sk.StackConfig(payload_budget_bytes=250)
    assert clamp.effective_budget_bytes == 250 - 1 - 40  # a frame must stay under 250 bytes
    frag = sk.StackConfig(payload_budget_bytes=250, frame_policy="fragment")
    assert frag.effective_budget_bytes == 250
    assert frag.frames_for([249, 250, 290, 498, 499]).tolist() == [1, 2, 2, 2, 3]
    assert sk.StackConfig().effective_budget_bytes == 190  # 230-byte frames fit as they are

    state = sk.init_stack(1, frag)
    state, _ = sk.enqueue(state, [0, 0, 0], [120, 120, 10], [1, 2, 3])
    state, res = sk.pack(state, step=0, now_s=0.0)
    assert res.frame_bytes.tolist() == [40 + 4 + 122 + 122]
    assert res.n_frames.tolist() == [2]
    # Two frames keep the radio busy for 0.2 s: the next step's send is skipped.
    state, res = sk.pack(state, step=1, now_s=0.1)
    assert res.skipped_pacing.tolist() == [True]
    assert not res.transmitted.any()
    state, res = sk.pack(state, step=2, now_s=0.2)
    assert res.sent_ref.tolist() == [3]
    assert state.counters.sends_skipped_pacing.tolist() == [1]
    assert state.counters.frames_sent.tolist() == [3]
    with pytest.raises(ValueError, match="no room"):
        sk.StackConfig(max_frame_bytes=44)


def test_header_sizes_change_packets_frames_and_what_fits():
    """buffer_header_bytes, message_overhead_bytes and packet_header_bytes are what the
    stack charges: payload, frame size, the largest message and the frame clamp."""
    base = sk.StackConfig()
    assert (base.buffer_header_bytes, base.message_overhead_bytes) == (
        codec.BUFFER_HEADER_BYTES,
        codec.MESSAGE_LENGTH_BYTES,
    )
    assert base.packet_header_bytes == codec.PACKET_HEADER_BYTES == 40
    big = sk.StackConfig(buffer_header_bytes=10, message_overhead_bytes=5, packet_header_bytes=60)
    results = {}
    for name, cfg in (("base", base), ("big", big)):
        state = sk.init_stack(1, cfg)
        state, _ = sk.enqueue(state, [0, 0, 0], [20, 20, 20], [1, 2, 3])
        _, res = sk.pack(state, step=0)
        results[name] = res
    assert results["base"].payload_bytes.tolist() == [4 + 3 * (20 + 2)]
    assert results["base"].frame_bytes.tolist() == [40 + 4 + 3 * 22]
    assert results["big"].payload_bytes.tolist() == [10 + 3 * (20 + 5)]
    assert results["big"].frame_bytes.tolist() == [60 + 10 + 3 * 25]
    # The frame clamp uses the packet header: 250 − 1 − 60 = 189 usable bytes.
    assert big.effective_budget_bytes == 189
    assert big.max_message_bytes == 189 - 10 - 5
    assert base.max_message_bytes == 190 - 4 - 2
    # What fits one 190-byte packet follows the overheads: eight 20-byte messages with the
    # codec's (4 + 8·22 = 180), seven with 5-byte prefixes (4 + 7·25 = 179), six with a
    # 40-byte buffer header too (40 + 6·25 = 190).
    for kwargs, sent in (
        ({}, 8),
        ({"message_overhead_bytes": 5}, 7),
        ({"message_overhead_bytes": 5, "buffer_header_bytes": 40}, 6),
    ):
        state = sk.init_stack(1, sk.StackConfig(**kwargs))
        state, _ = sk.enqueue(state, [0] * 8, [20] * 8, list(range(8)))
        _, res = sk.pack(state, step=0)
        assert res.n_messages.tolist() == [sent], kwargs
    with pytest.raises(ValueError, match=">= 0"):
        sk.StackConfig(buffer_header_bytes=-1)
    with pytest.raises(ValueError, match="payload_budget_bytes"):
        sk.StackConfig(payload_budget_bytes=20, buffer_header_bytes=18)


def test_pacing_at_ten_hertz_and_with_a_fast_clock():
    def send_count(period):
        state = sk.init_stack(1)
        _, results = run_steps(
            state, lambda t: (np.array([0]), np.array([27])), 100, lambda t: t * period
        )
        return sum(int(r.transmitted[0]) for r in results)

    assert send_count(0.1) == 100  # exactly 100 ms apart: every step sends
    # A loop 5 % fast sends at t, 0.19, 0.285 ... only when >= 0.1 s since the last frame.
    assert send_count(0.095) == 50


# --- engine helpers ------------------------------------------------------------------------


def test_deliver_messages_expands_packets():
    state = sk.init_stack(3)
    state, _ = sk.enqueue(state, [0, 2, 0, 2, 2], [10] * 5, [10, 20, 11, 21, 22])
    state, res = sk.pack(state, step=0)
    out = sk.deliver_messages(res, [2, 0, 1, 2], [0, 1, 0, 1])
    assert out.link.tolist() == [0, 0, 0, 1, 1, 3, 3, 3]
    assert out.receiver.tolist() == [0, 0, 0, 1, 1, 1, 1, 1]
    assert out.sender.tolist() == [2, 2, 2, 0, 0, 2, 2, 2]
    assert out.ref.tolist() == [20, 21, 22, 10, 11, 20, 21, 22]
    assert np.array_equal(res.sent_ref[out.message], out.ref)


@settings(max_examples=40, deadline=None)
@given(offer_lists)
def test_swarm_stack_equals_one_robot_stacks(offers):
    """The same code with n_robots=1 is a robot's own process: results must agree."""
    arrays = [
        (np.array([o for o, _ in step], dtype=np.int64), np.array([s for _, s in step], np.int64))
        for step in offers
    ]
    _, swarm = run_steps(sk.init_stack(4), arrays, len(arrays), lambda t: 0.1 * t)
    for robot in range(4):

        def own(t, robot=robot):
            owner, size = arrays[t]
            return np.zeros(int((owner == robot).sum()), np.int64), size[owner == robot]

        _, alone = run_steps(sk.init_stack(1), own, len(arrays), lambda t: 0.1 * t)
        for t in range(len(arrays)):
            a, s = alone[t], swarm[t]
            sl = slice(s.message_offsets[robot], s.message_offsets[robot + 1])
            assert a.payload_bytes[0] == s.payload_bytes[robot]
            assert a.sent_size_bytes.tolist() == s.sent_size_bytes[sl].tolist()
            assert a.sent_wait_steps.tolist() == s.sent_wait_steps[sl].tolist()
            assert a.queue_length[0] == s.queue_length[robot]


def test_bad_input_is_rejected():
    state = sk.init_stack(2)
    with pytest.raises(ValueError, match="owner"):
        sk.enqueue(state, [2], [10], [0])
    with pytest.raises(ValueError, match="size_bytes"):
        sk.enqueue(state, [0], [0], [0])
    with pytest.raises(ValueError, match="same length"):
        sk.enqueue(state, [0, 1], [10], [0, 1])
    with pytest.raises(ValueError, match="priority"):
        sk.enqueue(state, [0], [10], [0], priority=16)
    with pytest.raises(TypeError, match="integers"):
        sk.enqueue(state, [0.5], [10], [0])
    state, _ = sk.enqueue(state, [0], [10], [0], step=5)
    with pytest.raises(ValueError, match="precedes"):
        sk.pack(state, step=4)
    with pytest.raises(ValueError, match="payload_budget_bytes"):
        sk.StackConfig(payload_budget_bytes=6)
    with pytest.raises(ValueError, match="frame_policy"):
        sk.StackConfig(frame_policy="split")
    with pytest.raises(ValueError, match="n_robots"):
        sk.init_stack(0)


def _assert_same(a, b, where):
    import dataclasses

    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if dataclasses.is_dataclass(x) and not isinstance(x, sk.StackConfig):
            _assert_same(x, y, f"{where}.{f.name}")
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, f"{where}.{f.name}"
            assert np.array_equal(x, y), f"{where}.{f.name}"
        else:
            assert x == y, f"{where}.{f.name}"


@settings(max_examples=120, deadline=None)
@given(
    offer_lists,
    st.sampled_from([60, 190, 250]),
    st.sampled_from([None, 4]),
    st.lists(st.integers(0, 15), min_size=12, max_size=12),
    st.integers(0, 15),
)
def test_enqueue_and_pack_shortcuts_match_the_general_path(offers, budget, bound, masks, prio):
    # enqueue's shortcuts (empty queue, keys already sorted, nothing dropped) and pack's
    # all-fit shortcut must give what the general selection/sort/insert gives.
    cfg = sk.StackConfig(payload_budget_bytes=budget, max_queue_messages=bound)
    fast = slow = sk.init_stack(4, cfg)
    ref = 0
    for t, step in enumerate(offers):
        owner = np.array([o for o, _ in step], dtype=np.int64)
        size = np.array([s for _, s in step], dtype=np.int64)
        refs = np.arange(ref, ref + owner.size, dtype=np.int64)
        ref += owner.size
        p = prio if t % 2 else np.arange(owner.size, dtype=np.int64) % 3
        fast, got = sk.enqueue(fast, owner, size, refs, step=t, priority=p)
        p_arr = np.broadcast_to(np.asarray(p, dtype=np.int64), owner.shape).copy()
        slow, want = sk._enqueue_checked(slow, owner, size, refs, p_arr, t, fast=False)
        _assert_same(got, want, f"enqueue {t}")
        _assert_same(fast, slow, f"state after enqueue {t}")
        can_send = np.array([(masks[t] >> r) & 1 == 0 for r in range(4)])
        now = np.full(4, 0.1 * t) if t % 3 else None
        fast, got = sk.pack(fast, step=t, now_s=now, can_send=can_send)
        slow, want = sk._pack(slow, t, now, can_send, fast=False)
        _assert_same(got, want, f"pack {t}")
        _assert_same(fast, slow, f"state after pack {t}")
