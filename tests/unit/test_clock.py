"""swarm.clock: a sender's clock mapped onto ours, offset (windowed minimum) and rate."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from swarm.clock import ClockError, OffsetEstimator, SenderClocks, envelope_line, straight

MS = 1_000_000
S = 1_000_000_000
HOUR = 3600 * S


def _stream(rate, n, *, offset_ns=0, hz=50, t0_ns=10 * S, seed=1, spike_every=97):
    """n samples of a sender at ``hz`` whose clock runs at ``rate`` (its s per our s),
    ``offset_ns`` off ours: (t_send_ns, t_recv_ns, delay_ns) with 1-5 ms delays and a
    300 ms spike every ``spike_every``-th sample (0: none)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        sent_ns = t0_ns + k * (S // hz)  # the true send moment, on our clock
        delay_ns = int(rng.integers(1 * MS, 5 * MS))
        if spike_every and k % spike_every == spike_every // 2:
            delay_ns += 300 * MS
        out.append((offset_ns + round(sent_ns * rate), sent_ns + delay_ns, delay_ns))
    return out


def test_the_fastest_sample_gives_the_offset():
    est = OffsetEstimator()
    assert est.offset_ns is None and est.to_local(5) is None
    offset = 1_700_000_000 * S
    for k, delay_ms in enumerate((12, 3, 40, 7, 250)):  # one-way delays, one of them a stall
        est.add(k * 20 * MS, offset + k * 20 * MS + delay_ms * MS)
    assert est.offset_ns == offset + 3 * MS
    assert est.to_local(100 * MS) == offset + 103 * MS


def test_a_drifting_clock_is_followed_within_the_window():
    est = OffsetEstimator(window_ns=2 * S, buckets=4)
    # the sender's clock runs 1 % slow: receive − send grows 10 ms per second
    for k in range(1000):
        t_send = k * 10 * MS
        est.add(t_send, t_send + t_send // 100 + 2 * MS)
    t_send = 999 * 10 * MS
    truth = t_send // 100 + 2 * MS
    assert abs(truth - est.offset_ns) <= 1000  # the drift is a rate: fitted, not lagged
    assert est.rate == pytest.approx(1 / 1.01, rel=1e-6) and est.fitted


def test_a_reboot_of_the_sender_starts_afresh():
    est = OffsetEstimator(window_ns=1 * S)
    est.add(100 * S, 100 * S + 5 * MS)
    est.add(1 * S, 200 * S)  # time_boot went back by 99 s: the autopilot rebooted
    assert est.offset_ns == 199 * S and est.restarts == 1


@pytest.mark.parametrize("kw", [
    {"window_ns": 0}, {"window_ns": 1.5}, {"buckets": 0}, {"rate_window_ns": 5 * S},
    {"rate_min": 0.0}, {"rate_min": 2.0}, {"rate_max": 0.5}, {"jump_ns": 0},
    {"straight_ns": -1},
])
def test_bad_parameters_are_refused(kw):
    with pytest.raises(ClockError):
        OffsetEstimator(**kw)


def test_non_integer_times_are_refused():
    with pytest.raises(ClockError, match="int ns"):
        OffsetEstimator().add(1.0, 2)  # type: ignore[arg-type]


def test_a_message_that_waited_is_as_old_as_it_is():
    """A starved receiver handles a backlog late: the wait counts in the age."""
    clocks = SenderClocks()
    offset = 5 * S  # the sender's epoch clock vs our monotonic one
    for k in range(50):  # 20 Hz, 1-3 ms delivery: the offset is learnt
        t_send = 1_000 * S + k * 50 * MS
        sent = clocks.observe("uav2", t_send, t_send - offset + (1 + k % 3) * MS)
        assert sent <= t_send - offset + (1 + k % 3) * MS
    t_send = 1_000 * S + 50 * 50 * MS
    handled = t_send - offset + 700 * MS  # waited 0.7 s in a backlog
    sent = clocks.observe("uav2", t_send, handled)
    assert handled - sent == 700 * MS - 1 * MS  # the wait, less the fastest delay seen
    assert clocks.offset_ns("uav2") == -offset + 1 * MS
    assert clocks.offset_ns("uav3") is None


def test_a_first_message_is_as_old_as_its_handling():
    """With nothing learnt yet the send time is the handling time (never in the future)."""
    clocks = SenderClocks()
    assert clocks.observe("uav1", 10 * S, 3 * S) == 3 * S
    # a faster later message moves the offset; an old stamp is never mapped past handling
    assert clocks.observe("uav1", 11 * S, 3 * S + 900 * MS) == 3 * S + 900 * MS
    assert clocks.observe("uav1", 12 * S, 5 * S) == 4 * S + 900 * MS


def test_sender_clocks_check_their_parameters():
    with pytest.raises(ClockError, match="window_ns"):
        SenderClocks(window_ns=0)


@pytest.mark.parametrize("offset_ns", [3 * HOUR, -5 * HOUR])
@pytest.mark.parametrize("rate", [0.25, 0.5, 1.0, 4.0])
def test_ages_are_right_at_any_rate(rate, offset_ns):
    """Stamps of a clock at another rate (``swarm up --speed``, drift), hours off ours,
    with 300 ms spikes: after the first second every age is the sample's delay less the
    fastest delay (1-5 ms), never more; before it, over-estimated only by the bounded
    amount of the prior rate (1.0) and never under the arrival age. A windowed minimum
    without the rate over-estimated ages by up to 10 s x (1 - rate)."""
    clocks = SenderClocks()
    first_s = 1.0
    for k, (t_send, t_recv, delay) in enumerate(_stream(rate, 3000, offset_ns=offset_ns)):
        age = t_recv - clocks.observe("uav2", t_send, t_recv)
        assert age >= 0  # never less than the arrival age
        if k >= 50 * first_s:
            assert -1 * MS <= delay - age <= 5 * MS, (k, delay, age)
        else:
            assert age - delay <= 0.8 * S * max(0.0, 1 - rate), (k, delay, age)
    assert clocks.rate("uav2") == pytest.approx(rate, rel=1e-4)
    est = clocks._est["uav2"]
    assert est.fitted and est.restarts == 0 and est.refused == 0


def test_a_wait_counts_in_the_age_of_a_slow_clock():
    """At rate 0.5 (the vehicles at --speed 0.5) a sample that waited 0.7 s, and 2 s of
    a starved receiver (every sample 0.6-0.63 s late), are as old as they are; prompt
    samples again are fresh, and the rate did not move."""
    clocks = SenderClocks()
    for t_send, t_recv, _ in _stream(0.5, 1000, spike_every=0):  # 20 s
        clocks.observe("uav3", t_send, t_recv)
    t_sent = 10 * S + 1000 * 20 * MS  # true send moment, on our clock
    age = t_sent + 700 * MS - clocks.observe("uav3", round(t_sent * 0.5), t_sent + 700 * MS)
    assert 695 * MS <= age <= 700 * MS
    for k in range(100):  # 2 s starved
        sent = t_sent + (k + 1) * 20 * MS
        late = (600 + 15 * (k % 3)) * MS
        age = sent + late - clocks.observe("uav3", round(sent * 0.5), sent + late)
        assert late - 5 * MS <= age <= late
    for k in range(100, 150):
        sent = t_sent + (k + 1) * 20 * MS
        age = sent + 2 * MS - clocks.observe("uav3", round(sent * 0.5), sent + 2 * MS)
        assert 0 <= age <= 2 * MS
    assert clocks.rate("uav3") == pytest.approx(0.5, rel=1e-4)


def test_a_backlog_that_begins_early_is_not_taken_for_a_slower_clock():
    """0.3 s of prompt samples, then 3 s of samples 0.6 s late: two parallel lines, not
    a line of another slope, so the rate stays and the ages stay 0.6 s."""
    clocks = SenderClocks()
    for k in range(15):
        clocks.observe("uav1", 5 * S + k * 20 * MS, k * 20 * MS + 1 * MS)
    for k in range(15, 165):
        sent = k * 20 * MS
        age = sent + 600 * MS - clocks.observe("uav1", 5 * S + sent, sent + 600 * MS)
        assert age >= 590 * MS, k
    assert clocks.rate("uav1") == 1.0


def test_delay_spikes_and_a_stall_do_not_move_the_rate():
    est = OffsetEstimator()
    for t_send, t_recv, _ in _stream(0.5, 3000, spike_every=7):  # a spike every 7th sample
        est.add(t_send, t_recv)
    assert est.rate == pytest.approx(0.5, rel=1e-4)
    # the receiver stalls for 1.5 s, then drains its backlog: every sample of it late
    t0 = 10 * S + 3000 * 20 * MS
    for k in range(75):
        sent = t0 + k * 20 * MS
        est.add(round(sent * 0.5), t0 + 1500 * MS + k * MS)
    for k in range(75, 500):
        sent = t0 + k * 20 * MS
        est.add(round(sent * 0.5), sent + 2 * MS)
    assert est.rate == pytest.approx(0.5, rel=1e-4) and est.restarts == 0


@pytest.mark.parametrize("back_s", [3600, 3])
def test_a_sender_restart_with_its_clock_back_starts_afresh_keeping_the_rate(back_s):
    """An autopilot reboots (time_boot_ms from 0 again), or a clock steps back by 3 s,
    less than the window: a fresh estimate, whose prior is the rate learnt before, so
    even its first second is right at rate 0.5."""
    clocks = SenderClocks()
    for t_send, t_recv, _ in _stream(0.5, 1500, offset_ns=back_s * S, spike_every=0):
        clocks.observe("uav4", t_send, t_recv)
    est = clocks._est["uav4"]
    assert est.restarts == 0
    t_sent = 10 * S + 1500 * 20 * MS
    for k in range(500):  # the rebooted clock starts at 0, 0.5 s per our s
        sent = t_sent + k * 20 * MS
        delay = (1 + k % 4) * MS
        age = sent + delay - clocks.observe("uav4", k * 10 * MS, sent + delay)
        assert 0 <= age <= delay, k
        if k >= 1:
            assert delay - age <= 4 * MS
    assert est.restarts == 1 and clocks.rate("uav4") == pytest.approx(0.5, rel=1e-4)


def test_a_clock_stepped_forward_starts_afresh():
    est = OffsetEstimator(name="uav2")
    for t_send, t_recv, _ in _stream(1.0, 1000, spike_every=0):
        est.add(t_send, t_recv)
    t_sent = 10 * S + 1000 * 20 * MS
    for k in range(200):  # the sender's clock stepped 2 h forward (NTP, a GPS fix)
        sent = t_sent + k * 20 * MS
        local = est.add(2 * HOUR + sent, sent + 3 * MS)
        assert 0 <= sent + 3 * MS - local <= 3 * MS
    assert est.restarts == 1 and est.rate == pytest.approx(1.0, rel=1e-4)


def test_a_rate_out_of_bounds_is_refused_with_a_warning(caplog):
    """Stamps in ms where ns are due (rate 1e-6): the fit is refused, the sender named in
    a warning (once per window), the rate kept; the ages grow, so its data goes stale."""
    est = OffsetEstimator(name="swarm/paper/uav3/pose")
    ages = []
    with caplog.at_level(logging.WARNING, logger="swarm.clock"):
        for k in range(500):  # 10 s at 50 Hz
            t_recv = 10 * S + k * 20 * MS
            ages.append(t_recv - est.add((10 * S + k * 20 * MS) // MS, t_recv))
    assert est.refused > 1 and est.rate == 1.0 and not est.fitted
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert "swarm/paper/uav3/pose" in warnings[0] and "outside 0.01..100" in warnings[0]
    assert min(ages) >= 0 and ages[-1] > 5 * S  # stale: a hold, never fresh nonsense


def test_a_frozen_clock_is_refused_and_its_data_ages():
    est = OffsetEstimator()
    for k in range(200):
        t_recv = k * 20 * MS
        local = est.add(7 * S, t_recv)
    assert est.refused >= 1 and t_recv - local >= 3 * S


def test_never_later_than_the_arrival():
    """Whatever the stamps do (random rates, delays up to 2 s, reordering, steps either
    way), the mapped send time is never after the handling."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        est = OffsetEstimator(window_ns=2 * S, buckets=4)
        rate = float(rng.choice([0.3, 1.0, 3.0]))
        t_recv, t_send = int(rng.integers(0, 10 * HOUR)), int(rng.integers(-HOUR, HOUR))
        for _ in range(800):
            t_recv += int(rng.integers(0, 60 * MS))
            t_send += round(int(rng.integers(0, 60 * MS)) * rate)
            if rng.random() < 0.005:
                t_send += int(rng.choice([-1, 1])) * int(rng.integers(1 * S, HOUR))
            jitter = int(rng.integers(-30 * MS, 30 * MS)) if rng.random() < 0.05 else 0
            delay = int(rng.exponential(20 * MS)) if rng.random() < 0.95 else 2 * S
            t = t_recv + delay
            assert est.add(t_send + jitter, t) <= t


def test_envelope_line_reads_the_slope_of_the_fastest_samples():
    rng = np.random.default_rng(5)
    xs = np.sort(rng.integers(0, 10 * S, 60))
    pts = [(int(x), 7 + 2 * int(x) + int(rng.integers(0, 5 * MS))) for x in xs]
    pts += [(int(x), 7 + 2 * int(x) + 300 * MS) for x in xs[::5]]  # spikes do not count
    line = envelope_line(pts)
    assert line[0] == pytest.approx(2.0, abs=2 * 5 * MS / (5 * S))
    assert straight(pts, line, tol=10 * MS)
    assert envelope_line([(3, 1), (3, 9)]) is None  # all at one x: no slope
    # a delay step (two parallel lines) is no straight envelope of the span
    step = [(x, x + (600 * MS if x > 2 * S else 0)) for x in range(0, 8 * S, 100 * MS)]
    assert not straight(step, envelope_line(step), tol=30 * MS)
    # a backlog in the last tenth leaves the slope alone
    tail = [(x, x + (400 * MS if x > 9 * S else 0)) for x in range(0, 10 * S, 100 * MS)]
    assert envelope_line(tail)[0] == 1.0


def test_a_known_rate_is_never_fitted_and_survives_a_restart():
    # a sender at rate 1 whose samples reach us 10 % slower than sent (a backlog that
    # keeps growing, 20 s): fitted, that reads as a 0.91 clock and the ages as 0; known,
    # the age is the wait beyond the fastest sample of the offset's 10 s window: 1 s
    fitted, known = OffsetEstimator(name="f"), OffsetEstimator(name="k", known_rate=1.0)
    assert known.fitted and known.rate == 1.0
    for k in range(1000):
        sent = 10 * S + k * 20 * MS
        recv = 10 * S + round(k * 20 * MS * 1.1)
        age_f, age_k = recv - fitted.add(sent, recv), recv - known.add(sent, recv)
    assert fitted.rate == pytest.approx(1 / 1.1, rel=1e-3) and age_f < 10 * MS
    assert known.rate == 1.0 and age_k == pytest.approx(1.0 * S, rel=0.05)
    known.add(sent - 5 * S, recv + 1)  # a clock step back: a fresh start, the rate known
    assert known.restarts == 1 and known.rate == 1.0 and known.fitted
    assert SenderClocks().describe("nobody") == "no message yet"
    with pytest.raises(ClockError, match="known_rate must be within"):
        OffsetEstimator(known_rate=0.0)
