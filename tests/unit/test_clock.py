"""swarm.clock.OffsetEstimator: a windowed minimum of receive − send."""

from __future__ import annotations

import pytest

from swarm.clock import ClockError, OffsetEstimator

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
