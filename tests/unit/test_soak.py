"""swarm bench soak's pure parts: the RSS reading and the growth summary."""

from __future__ import annotations

import os

from agents.bench.soak import RssSampler, rss_kib


def test_rss_of_this_process_and_of_a_gone_one() -> None:
    kib = rss_kib(os.getpid())
    assert kib is not None and 1_000 < kib < 10_000_000  # some MB, read from /proc
    assert rss_kib(2**22 + 12345) is None  # no such pid (beyond pid_max's default)


def test_growth_is_from_the_first_sample_after_warmup_to_the_last() -> None:
    s = RssSampler(launcher_pid=1, period_s=15.0)
    s.samples = {
        "agent-uav1[10]": [(0.0, 40_000), (15.0, 50_000), (60.0, 52_000), (450.0, 52_520)],
        "recorder[11]": [(0.0, 55_000), (30.0, 56_000)],  # gone before the warm-up ended
        "launcher[1]": [(0.0, 50_000)],  # one sample: no growth to tell
    }
    out = s.summary(warmup_s=60.0)
    a = out["agent-uav1[10]"]
    assert (a["first_kib"], a["baseline_kib"], a["end_kib"], a["max_kib"]) == (
        40_000, 52_000, 52_520, 52_520)
    assert abs(a["growth"] - 0.01) < 1e-12
    # too short for the warm-up: the growth is from its first sample
    assert abs(out["recorder[11]"]["growth"] - 1_000 / 55_000) < 1e-12
    assert "launcher[1]" not in out
