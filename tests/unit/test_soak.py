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


def test_late_slope_tells_a_leak_from_a_high_water_mark() -> None:
    """The same +10 % growth: reached in the first minutes and flat after (a backlog's
    high-water mark), or grown steadily to the end (a leak); only the leak has a late
    slope, and it is the rate it grew at."""
    from agents.bench.soak import late_slope_kib_per_min

    t = [15.0 * k for k in range(33)]  # 8 minutes, a sample every 15 s; warm-up 60 s
    plateau = [(s, 50_000 + int(5_000 * min(1.0, max(0.0, s - 60) / 120))) for s in t]
    leak = [(s, 50_000 + int(5_000 * max(0.0, s - 60) / (t[-1] - 60))) for s in t]
    rate_kib_per_min = 5_000 / ((t[-1] - 60) / 60)
    assert late_slope_kib_per_min(plateau) == 0.0
    assert abs(late_slope_kib_per_min(leak) - rate_kib_per_min) < 5
    assert late_slope_kib_per_min(leak[:4]) == 0.0  # too few to tell
    s = RssSampler(launcher_pid=1, period_s=15.0)
    s.samples = {"agent[10]": plateau, "bridge[11]": leak}
    out = s.summary(warmup_s=60.0)
    assert abs(out["agent[10]"]["growth"] - out["bridge[11]"]["growth"]) < 1e-9
    assert out["agent[10]"]["late_kib_per_min"] == 0.0
    assert out["bridge[11]"]["late_kib_per_min"] > 0.9 * rate_kib_per_min
    assert out["bridge[11]"]["series"][-1] == [480.0, 55_000]
