"""swarm.clock.OffsetEstimator: a windowed minimum of receive − send."""

from __future__ import annotations

import pytest

from swarm.clock import ClockError, OffsetEstimator, SenderClocks

MS = 1_000_000
S = 1_000_000_000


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
    assert 0 <= truth - est.offset_ns <= 2.5 * S // 100 + MS  # at most a window of drift behind


def test_a_reboot_of_the_sender_starts_afresh():
    est = OffsetEstimator(window_ns=1 * S)
    est.add(100 * S, 100 * S + 5 * MS)
    est.add(1 * S, 200 * S)  # time_boot went back by 99 s: the autopilot rebooted
    assert est.offset_ns == 199 * S


@pytest.mark.parametrize("kw", [{"window_ns": 0}, {"window_ns": 1.5}, {"buckets": 0}])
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
