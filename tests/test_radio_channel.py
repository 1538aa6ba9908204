"""Channels, counter-based randomness and latency against closed forms."""

import math

import numpy as np
import pytest
from scipy import stats

from swarmlink.radio import channel as ch
from swarmlink.radio import latency as lat
from swarmlink.radio import rng


def grid_links(n_senders, n_receivers, offset=1000):
    snd = np.repeat(np.arange(n_senders, dtype=np.int64), n_receivers)
    rcv = np.tile(np.arange(n_receivers, dtype=np.int64), n_senders) + offset
    return snd, rcv


def within_binomial(k, n, p, z=4.5):
    return abs(k - n * p) <= z * math.sqrt(n * p * (1 - p)) + 1


# --- counter-based RNG -------------------------------------------------------------------


def test_rng_is_bit_reproducible():
    key = rng.seed_key(2024)
    assert key == 0x4C87174BC76DBA01
    h = rng.link_hash(key, 3, 17, np.array([0, 1, 24, 2**32 - 1]), np.array([1, 0, 25, 0]))
    assert [int(x) for x in h] == [
        0x3F82B02A97715494,
        0x0B2471BFFA596163,
        0x24B343F82F6F2E0A,
        0xCE80FBFBCC18381A,
    ]
    assert rng.link_uniform(key, 3, 17, np.array([0]), np.array([1]))[0] == 0.24808789291222877
    assert rng.seed_key(np.random.SeedSequence(2024)) == key


@pytest.mark.parametrize("n_links", [1, 1023, 1024, 5000])
def test_link_hash_kernel_matches_reference(n_links):
    # Large calls run the compiled kernel, small ones the numpy reference: same bits.
    g = np.random.default_rng(n_links)
    snd = g.integers(0, 2**32, n_links)
    rcv = g.integers(0, 2**32, n_links)
    h1 = g.integers(0, 2**64 - 1, dtype=np.uint64, endpoint=True)
    want = rng._link_hash_reference(np.asarray(h1), snd, rcv)
    np.testing.assert_array_equal(rng._link_hash_kernel(h1, snd, rcv), want)
    key = rng.seed_key(5)
    # Through the public function: array steps take the reference, scalar steps the kernel.
    steps = np.full(n_links, 9, dtype=np.int64)
    np.testing.assert_array_equal(
        rng.link_hash(key, 2, 9, snd, rcv), rng.link_hash(key, 2, steps, snd, rcv)
    )


def test_rng_uniformity_ks_and_bits():
    key = rng.seed_key(7)
    snd, rcv = grid_links(400, 500)
    u = rng.link_uniform(key, 0, 0, snd, rcv)
    assert np.all((u >= 0) & (u < 1))
    assert stats.kstest(u, "uniform").pvalue > 1e-3
    h = rng.link_hash(key, 0, 0, snd, rcv)
    bits = (h[:, None] >> np.arange(64, dtype=np.uint64)) & np.uint64(1)
    mean = bits.mean(axis=0)
    assert np.all(np.abs(mean - 0.5) < 5 * 0.5 / math.sqrt(u.size))


@pytest.mark.parametrize(
    "other",
    [
        dict(stream=1),  # another stream
        dict(step=1),  # the next step
        dict(receiver_shift=1),  # the neighbouring receiver id
        dict(reverse=True),  # the reverse link j→i
        dict(seed=8),  # another seed
    ],
)
def test_rng_draws_are_independent_across_streams_steps_and_links(other):
    snd, rcv = grid_links(300, 300)
    u = rng.link_uniform(rng.seed_key(7), 0, 0, snd, rcv)
    key = rng.seed_key(other.get("seed", 7))
    s2, r2 = (rcv, snd) if other.get("reverse") else (snd, rcv + other.get("receiver_shift", 0))
    v = rng.link_uniform(key, other.get("stream", 0), other.get("step", 0), s2, r2)
    n = u.size
    assert abs(np.corrcoef(u, v)[0, 1]) < 5 / math.sqrt(n)
    table, _, _ = np.histogram2d(u, v, bins=10, range=[[0, 1], [0, 1]])
    assert stats.chisquare(table.ravel()).pvalue > 1e-4


def test_rng_rejects_bad_ids():
    with pytest.raises(ValueError, match="sender"):
        rng.link_uniform(1, 0, 0, np.array([-1]), np.array([0]))
    with pytest.raises(ValueError, match="receiver"):
        rng.link_uniform(1, 0, 0, np.array([0]), np.array([2**32]))
    with pytest.raises(ValueError, match="step"):
        rng.link_uniform(1, 0, -1, np.array([0]), np.array([0]))
    with pytest.raises(TypeError, match="seed"):
        rng.seed_key(1.5)


# --- memoryless channels -------------------------------------------------------------------


def test_ideal_disk_delivers_exactly_within_range():
    channel = ch.IdealDisk(range_m=16.0)
    state = channel.init_state(0)
    d = np.array([0.0, 5.0, 16.0, np.nextafter(16.0, 20.0), 30.0])
    snd, rcv = np.arange(5), np.arange(5) + 10
    for step in range(20):
        _, ok = channel.deliver(state, snd, rcv, d, step)
        assert ok.tolist() == [True, True, True, False, False]


def test_bernoulli_hits_its_rate_and_frames_compound():
    channel = ch.BernoulliDisk(range_m=50.0, loss_probability=0.2)
    state = channel.init_state(1)
    snd, rcv = grid_links(40, 50)
    d = np.full(snd.size, 10.0)
    ok1 = np.concatenate([channel.deliver(state, snd, rcv, d, t)[1] for t in range(50)])
    assert within_binomial(ok1.sum(), ok1.size, 0.8)
    ok2 = np.concatenate([channel.deliver(state, snd, rcv, d, t, n_frames=2)[1] for t in range(50)])
    assert within_binomial(ok2.sum(), ok2.size, 0.64)
    _, out = channel.deliver(state, snd, rcv, np.full(snd.size, 51.0), 0)
    assert not out.any()


def test_outcomes_do_not_depend_on_link_order_or_other_links():
    channel = ch.xbee868().channel
    state = channel.init_state(5)
    snd, rcv = grid_links(30, 30)
    d = np.linspace(50, 900, snd.size)
    _, base = channel.deliver(state, snd, rcv, d, 42)
    extra_s, extra_r = grid_links(5, 70, offset=5000)
    all_s = np.concatenate([snd, extra_s])
    all_r = np.concatenate([rcv, extra_r])
    all_d = np.concatenate([d, np.full(extra_s.size, 300.0)])
    perm = np.random.default_rng(0).permutation(all_s.size)
    _, mixed = channel.deliver(state, all_s[perm], all_r[perm], all_d[perm], 42)
    back = np.empty_like(mixed)
    back[perm] = mixed
    assert np.array_equal(back[: snd.size], base)
    _, other_seed = channel.deliver(channel.init_state(6), snd, rcv, d, 42)
    assert not np.array_equal(other_seed, base)


def test_log_distance_formulas():
    preset = ch.xbee868()
    c = preset.channel
    assert c.reference_loss_db == pytest.approx(31.22, abs=0.01)  # 20 log10(4π/λ), 868 MHz
    assert c.link_budget_db == pytest.approx(14 + 2.1 + 2.1 - 20 + 106)
    assert c.mean_received_power_dbm(1.0) == pytest.approx(14 + 4.2 - 20 - c.reference_loss_db)
    assert c.mean_path_loss_db(0.1) == c.mean_path_loss_db(1.0)  # clamped below d0
    d50 = c.range_for_probability(0.5)
    assert c.link_margin_db(d50) == pytest.approx(0.0, abs=1e-9)
    assert c.delivery_probability(d50) == pytest.approx(0.5)
    assert c.delivery_probability(c.candidate_range_m(1e-4)) == pytest.approx(1e-4, rel=1e-6)
    # Asking for a margin of z·σ more costs z·σ / (10 n) decades of range.
    z = stats.norm.ppf(0.9)
    assert c.range_for_probability(0.5) / c.range_for_probability(0.9) == pytest.approx(
        10 ** (z * 6.0 / 28.0)
    )
    hard = ch.LogDistance(
        tx_power_dbm=0,
        sensitivity_dbm=-80,
        reference_loss_db=40,
        path_loss_exponent=2,
        shadowing_sigma_db=0,
    )
    assert hard.range_for_probability(0.5) == pytest.approx(100.0)
    assert hard.delivery_probability([99.9, 100.0, 100.1]).tolist() == [1.0, 1.0, 0.0]


def test_log_distance_measured_delivery_matches_analytic_curve():
    channel = ch.xbee868().channel
    state = channel.init_state(11)
    distances = np.linspace(25.0, 1200.0, 24)
    snd, rcv = grid_links(20, 24 * 10)
    dist = np.tile(np.repeat(distances, 10), 20)
    delivered = np.zeros(distances.size)
    n_steps = 20
    for t in range(n_steps):
        _, ok = channel.deliver(state, snd, rcv, dist, t)
        delivered += np.bincount(np.searchsorted(distances, dist), weights=ok)
    trials = n_steps * 20 * 10
    p = channel.delivery_probability(distances)
    for k, pk in zip(delivered, p, strict=True):
        assert within_binomial(k, trials, pk)
    mid = (p > 0.01) & (p < 0.99)
    chi2 = np.sum((delivered[mid] - trials * p[mid]) ** 2 / (trials * p[mid] * (1 - p[mid])))
    assert stats.chi2.sf(chi2, mid.sum()) > 1e-4


def test_presets_match_the_documented_shape():
    sx = ch.xbee868()
    c = sx.channel
    p = c.delivery_probability([50, 100, 200, 400, 500, 1000])
    assert p[0] > 0.999 and p[1] > 0.99 and p[2] > 0.85
    assert 0.4 < p[3] < 0.6 and p[4] < 0.5 and p[5] < 0.1
    assert np.all(np.diff(c.delivery_probability(np.linspace(1, 3000, 300))) <= 0)
    assert sx.rf_data_rate_bps == 80_000
    assert sx.latency.airtime_s(230) < 0.1  # a full frame fits the 100 ms pacing
    assert "Chosen" in sx.notes
    pro = ch.xbeepro900hp()
    d = np.array([300.0, 600.0, 900.0])
    assert np.all(pro.channel.delivery_probability(d) > c.delivery_probability(d))
    assert ch.xbee868(shadowing_sigma_db=2.0).channel.shadowing_sigma_db == 2.0


# --- Gilbert–Elliott -----------------------------------------------------------------------


def simulate_ge(model, n_links, n_steps, every=1, seed=3):
    """(n_queries, n_links) loss matrix, querying the links every `every` steps."""
    state = model.init_state(seed)
    snd, rcv = grid_links(1, n_links)
    d = np.zeros(n_links)
    rows = []
    for t in range(0, n_steps * every, every):
        state, ok = model.deliver(state, snd, rcv, d, t)
        rows.append(~ok)
    return np.array(rows), state


def mean_run_length(loss):
    """Mean length of runs of True along axis 0, ignoring runs touching either end."""
    n_t, n_l = loss.shape
    padded = np.zeros((n_t + 2, n_l), dtype=np.int8)
    padded[1:-1] = loss
    edges = np.diff(padded, axis=0)
    starts = np.argwhere(edges.T == 1)
    ends = np.argwhere(edges.T == -1)
    length = ends[:, 1] - starts[:, 1]
    inner = (starts[:, 1] > 0) & (ends[:, 1] < n_t)
    return length[inner].mean()


@pytest.mark.parametrize(
    ("loss_good", "loss_bad"),
    [(0.0, 1.0), (0.02, 0.7)],  # classic Gilbert, and the general case
)
def test_gilbert_elliott_loss_rate_and_burst_length(loss_good, loss_bad):
    model = ch.GilbertElliott(
        p_good_to_bad=0.05, p_bad_to_good=0.25, loss_good=loss_good, loss_bad=loss_bad
    )
    loss, _ = simulate_ge(model, 300, 1500)
    if loss_good == 0.0:
        assert model.mean_loss_burst() == pytest.approx(1 / 0.25)
        assert model.stationary_loss == pytest.approx(0.05 / 0.3)
    assert abs(loss.mean() - model.stationary_loss) < 0.006
    assert mean_run_length(loss) == pytest.approx(model.mean_loss_burst(), rel=0.04)


def test_gilbert_elliott_state_persists_and_advances_while_unused():
    model = ch.GilbertElliott(p_good_to_bad=0.05, p_bad_to_good=0.25)
    lam = model.memory
    pi_b = model.stationary_bad
    for every in (1, 3):
        loss, _ = simulate_ge(model, 300, 600, every=every)
        prev, nxt = loss[:-1].ravel(), loss[1:].ravel()
        measured = nxt[prev].mean()
        # P(bad at t+k | bad at t) = π_B + (1 − π_B)·λ^k: the chain ran every step.
        expected = pi_b + (1 - pi_b) * lam**every
        assert measured == pytest.approx(expected, abs=0.02)
    assert abs(loss.mean() - pi_b) < 0.01


def test_gilbert_elliott_is_order_and_subset_invariant():
    model = ch.GilbertElliott(
        p_good_to_bad=0.1, p_bad_to_good=0.3, loss_bad=0.9, base=ch.IdealDisk(range_m=100)
    )
    snd, rcv = grid_links(10, 10)
    by_receiver = np.lexsort((snd, rcv))  # EdgeList order: the sorted fast path
    snd, rcv = snd[by_receiver], rcv[by_receiver]
    d = np.full(snd.size, 50.0)
    extra_s, extra_r = grid_links(3, 20, offset=500)
    gen = np.random.default_rng(1)
    a, b = model.init_state(9), model.init_state(9)
    for t in range(60):
        a, ok_a = model.deliver(a, snd, rcv, d, t)
        s_all = np.concatenate([snd, extra_s])
        r_all = np.concatenate([rcv, extra_r])
        d_all = np.concatenate([d, gen.uniform(0, 150, extra_s.size)])
        perm = gen.permutation(s_all.size)
        b, ok_b = model.deliver(b, s_all[perm], r_all[perm], d_all[perm], t)
        back = np.empty_like(ok_b)
        back[perm] = ok_b
        assert np.array_equal(back[: snd.size], ok_a)
    # Out-of-range links are lost and never enter the state.
    far = model.init_state(0)
    far, ok = model.deliver(far, snd[:3], rcv[:3], np.full(3, 150.0), 0)
    assert not ok.any() and far.n_links == 0


def test_gilbert_elliott_same_step_repeats_and_eviction():
    model = ch.GilbertElliott(p_good_to_bad=0.5, p_bad_to_good=0.5, loss_bad=1.0)
    assert model.forget_steps == 1  # memoryless chain
    state = model.init_state(2)
    snd, rcv = grid_links(4, 4)
    d = np.zeros(snd.size)
    state, first = model.deliver(state, snd, rcv, d, 10)
    state2, again = model.deliver(state, snd, rcv, d, 10)
    assert np.array_equal(first, again) and np.array_equal(state2.bad, state.bad)
    state, _ = model.deliver(state, np.array([0]), np.array([2000]), np.zeros(1), 15)
    assert state.n_links == 1  # the 16 links unused for 5 steps were forgotten
    slow = ch.GilbertElliott(p_good_to_bad=0.01, p_bad_to_good=0.01)
    assert slow.forget_steps == math.ceil(math.log(1e-12) / math.log(0.98))
    with pytest.raises(ValueError, match="more than once"):
        model.deliver(state, np.array([1, 1]), np.array([2, 2]), np.zeros(2), 20)
    with pytest.raises(ValueError, match="precedes"):
        model.deliver(state, np.array([0]), np.array([2000]), np.zeros(1), 14)
    with pytest.raises(ValueError, match="move"):
        ch.GilbertElliott(p_good_to_bad=0.0, p_bad_to_good=0.0)


def test_channel_inputs_are_checked():
    channel = ch.IdealDisk(range_m=10)
    state = channel.init_state(0)
    with pytest.raises(ValueError, match="one shape"):
        channel.deliver(state, np.array([0, 1]), np.array([1]), np.array([1.0]), 0)
    with pytest.raises(ValueError, match="distance_m"):
        channel.deliver(state, np.array([0]), np.array([1]), np.array([-1.0]), 0)
    with pytest.raises(TypeError, match="integer"):
        channel.deliver(state, np.array([0.5]), np.array([1]), np.array([1.0]), 0)
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(ValueError, match="finite"):
            channel.deliver(state, np.array([0, 1]), np.array([1, 0]), np.array([1.0, bad]), 0)
    none = np.zeros(0, dtype=np.int64)
    for frames in (0, np.int64(0), np.array([0])):
        with pytest.raises(ValueError, match="n_frames"):
            channel.deliver(state, np.array([0]), np.array([1]), np.array([1.0]), 0, frames)
        # No link, nothing to count: as before (an empty deliver is not an error).
        assert channel.deliver(state, none, none, np.zeros(0), 0, frames)[1].size == 0


@pytest.mark.parametrize(
    "channel",
    [
        ch.BernoulliDisk(range_m=50.0, loss_probability=0.3),
        ch.GilbertElliott(p_good_to_bad=0.2, p_bad_to_good=0.3, loss_bad=0.9, loss_good=0.1),
    ],
)
def test_one_frame_count_for_all_links_is_the_array_of_it(channel):
    snd, rcv = grid_links(12, 50)
    d = np.full(snd.size, 10.0)
    state = channel.init_state(3)
    for frames in (1, 3):
        a_state, a = channel.deliver(state, snd, rcv, d, 5, n_frames=frames)
        b_state, b = channel.deliver(state, snd, rcv, d, 5, np.full(snd.size, frames))
        np.testing.assert_array_equal(a, b)
        for name in ("link_key", "bad", "last_step"):
            np.testing.assert_array_equal(getattr(a_state, name), getattr(b_state, name))
    # The channel's draws skip link_uniform's checks, not its numbers.
    u = rng.link_uniform(state.key, 0, 5, snd, rcv)
    np.testing.assert_array_equal(u, rng._link_uniform_checked(state.key, 0, 5, snd, rcv))
    with pytest.raises(ValueError, match="loss_probability"):
        ch.BernoulliDisk(range_m=10, loss_probability=1.5)


# --- latency -------------------------------------------------------------------------------


def test_airtime_and_link_delay():
    assert lat.airtime_s(230, 80_000) == pytest.approx(230 * 8 / 80_000)
    assert lat.airtime_s([100, 200], 10_000, n_frames=[1, 2], frame_overhead_s=0.01).tolist() == (
        pytest.approx([0.09, 0.18])
    )
    model = lat.LatencyModel(
        rf_data_rate_bps=80_000,
        frame_overhead_s=0.006,
        serial_baud=230_400,
        processing_delay_s=0.002,
    )
    want = 0.002 + 2 * 230 * 10 / 230_400 + 230 * 8 / 80_000 + 0.006
    assert model.link_delay_s(230) == pytest.approx(want)
    assert lat.eu_duty_cycle_limit(2) == pytest.approx(0.0556, abs=1e-4)
    assert lat.eu_duty_cycle_limit(100) == 1.0
    assert lat.queueing_delay_s([0, 3], 0.1).tolist() == pytest.approx([0.0, 0.3])


def test_delivery_step_is_the_first_receiver_tick_after_arrival():
    period = 0.1
    # Same phase, no delay: sent at tick 3, handled at the receiver's tick 4.
    assert lat.delivery_step(3 * period, 0.0, 0.0, period) == 4
    # Receiver ticks at 0.05 + 0.1 m: arrival 0.13 → tick 1 (0.15); arrival 0.15 → tick 2.
    out = lat.delivery_step([0.1, 0.1, 0.1], [0.03, 0.05, 0.2], 0.05, period)
    assert out.tolist() == [1, 2, 3]
    # Vectorized over receivers with their own phases and periods.
    out = lat.delivery_step(1.0, 0.02, np.array([0.0, 0.5, 0.99]), np.array([0.1, 1.0, 0.1]))
    assert out.tolist() == [11, 1, 1]
    # Exact ties survive float rounding (0.1 + 0.2 != 0.3).
    assert lat.delivery_step(0.1 + 0.2, 0.0, 0.0, period) == 4
    assert lat.delivery_step(0.7, 0.0, 0.0, period) == 8
    t = lat.tick_time_s(np.arange(5), 0.05, period)
    assert np.array_equal(lat.delivery_step(t, 0.0, 0.05, period), np.arange(1, 6))
    with pytest.raises(ValueError, match="period"):
        lat.delivery_step(0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="delay"):
        lat.delivery_step(0.0, -1.0, 0.0, 0.1)
