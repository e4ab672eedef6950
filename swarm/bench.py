"""``swarm bench core``: speed of the control step and of the batch simulator.

Figures (printed, never asserted in tests):

- control step time per agent for k = 1, 3, 10, 100 out-neighbours, for
  :meth:`swarm.control.AgentController.step` (the daemon's step: filter, law with
  collision avoidance, saturation, link diagnostics) and for
  :func:`swarm.control.agent_command` (the raw law from numpy arrays); each with two
  extra collision candidates, one of them inside R_c;
- batch simulator throughput in agent-steps/s for n = 4, 100, 1000 agents
  (:func:`swarm.sim.sim_swarm`: collision avoidance on, UWB noise, wind, filter), and the
  growth of the cost per agent-step from n = 100 to n = 1000;
- :meth:`swarm.clock.SenderClocks.observe` (an agent calls it per message) in ns per call,
  on a 50 Hz stream with 1-5 ms delays and a stall now and then, for a sender clock at
  rate 1 and at rate 0.5 (``swarm up --speed 0.5``'s vehicles); wall time (best and
  median of repeats) and the thread's CPU time (best).

Timing lives here, not in the pure modules.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from swarm import control, fov, sim
from swarm.clock import SenderClocks

K_VALUES = (1, 3, 10, 100)
N_VALUES = (4, 100, 1000)
CLOCK_RATES = (1.0, 0.5)


def _controller_inputs(k: int) -> tuple[control.AgentController, dict[str, tuple[float, float]]]:
    """A follower with k out-edges (sectors round the four mounts), targets inside s̃."""
    vp = fov.virtual_points(math.pi / 2, 8.0)
    mounts = (0.0, math.pi / 2, math.pi, -math.pi / 2)
    edges = []
    nbrs: dict[str, tuple[float, float]] = {}
    for e in range(k):
        m = mounts[e % 4]
        r = 4.0 + 0.02 * e
        edges.append(control.OutEdge(f"t{e}", vp.offsets_m, vp.radii_m, m, beta_rad=vp.beta_rad))
        nbrs[f"t{e}"] = (r * math.cos(m) + 0.1, r * math.sin(m) - 0.1)
    nbrs["near"] = (1.2, 0.9)  # inside R_c: collision avoidance acts
    nbrs["far"] = (-6.0, 5.0)
    ctl = control.AgentController(
        agent_id="me", out_edges=edges, params=control.ControlParams(), filter_tau_s=0.2
    )
    return ctl, nbrs


def _time_per_call(fn: Any, *, min_time_s: float, repeats: int) -> tuple[float, float]:
    """(best, median) over ``repeats`` batches of the mean call time (s).

    Each batch lasts about ``min_time_s``. The best batch is the figure least disturbed
    by other processes on the machine (as ``timeit`` recommends); the median is shown too.
    """
    n = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        el = time.perf_counter() - t0
        if el >= min_time_s / 4:
            break
        n *= 4
    per = []
    batch = max(1, int(n * (min_time_s / max(el, 1e-9)) / 4))
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(batch):
            fn()
        per.append((time.perf_counter() - t0) / batch)
    return min(per), statistics.median(per)


def bench_control(
    k_values: Sequence[int] = K_VALUES, *, quick: bool = False
) -> list[dict[str, Any]]:
    """Per-k timings of AgentController.step and agent_command (µs per agent-step)."""
    out = []
    min_t = 0.05 if quick else 0.2
    reps = 3 if quick else 5
    for k in k_values:
        ctl, nbrs = _controller_inputs(k)
        clock = [0]

        def step(
            ctl: control.AgentController = ctl, nbrs: dict = nbrs, clock: list = clock
        ) -> None:
            clock[0] += 20_000_000
            ctl.step(t_ns=clock[0], own_pos_m=(0.0, 0.0), neighbours_m=nbrs, yaw_rad=0.0)

        targets = np.array([nbrs[f"t{e}"] for e in range(k)])
        vp = fov.virtual_points(math.pi / 2, 8.0)
        mounts = (0.0, math.pi / 2, math.pi, -math.pi / 2)
        off = np.stack([fov.world_offsets(vp, mounts[e % 4]) for e in range(k)])
        rad = np.tile(vp.radii_m, (k, 1))
        others = np.array(list(nbrs.values()))
        params = control.ControlParams()
        own = np.zeros(2)

        def raw(  # noqa: PLR0917 - defaults bind the loop variables
            targets: np.ndarray = targets,
            off: np.ndarray = off,
            rad: np.ndarray = rad,
            others: np.ndarray = others,
            own: np.ndarray = own,
            params: control.ControlParams = params,
        ) -> None:
            control.agent_command(own, targets, off, rad, others, params)

        s_best, s_med = _time_per_call(step, min_time_s=min_t, repeats=reps)
        r_best, r_med = _time_per_call(raw, min_time_s=min_t, repeats=reps)
        out.append(
            {
                "k": k,
                "controller_step_us": s_best * 1e6,
                "controller_step_median_us": s_med * 1e6,
                "agent_command_us": r_best * 1e6,
                "agent_command_median_us": r_med * 1e6,
            }
        )
    return out


def bench_sim(n_values: Sequence[int] = N_VALUES, *, quick: bool = False) -> list[dict[str, Any]]:
    """Batch simulator throughput (agent-steps/s) for synthetic swarms, collision on."""
    out = []
    for n in n_values:
        # enough control ticks for a stable figure at each size
        ticks = {4: 500, 100: 500, 1000: 200}.get(n, 200)
        if quick:
            ticks = max(20, ticks // 5)
        setup = sim.sim_swarm(n, duration_s=ticks / 50.0, control_rate_hz=50.0, collision=True)
        best = math.inf
        result = None
        for _ in range(1 if quick else 3):
            t0 = time.perf_counter()
            result = sim.simulate_setup(setup)
            best = min(best, time.perf_counter() - t0)
        assert result is not None
        steps = result.t_s.shape[0]
        out.append(
            {
                "n": n,
                "ticks": steps,
                "seconds": best,
                "agent_steps_per_s": n * steps / best,
                "us_per_agent_step": best / (n * steps) * 1e6,
                "links_held": bool(result.all_links_held),
                "collision_pairs_entered": len(result.events_of("collision_radius")),
            }
        )
    return out


def _clock_stream(n: int, rate: float) -> list[tuple[int, int]]:
    """n (t_send_ns, t_recv_ns) of a 50 Hz sender whose clock runs at ``rate`` (sender s
    per our s), an hour's offset, 1-5 ms delays and a 300 ms stall every 500th sample."""
    rng = np.random.default_rng(7)
    delay_ns = rng.integers(1_000_000, 5_000_000, n)
    delay_ns[::500] += 300_000_000
    out = []
    for k in range(n):
        t_recv_ns = 5_000_000_000 + k * 20_000_000
        out.append((3_600_000_000_000 + int(t_recv_ns * rate), t_recv_ns + int(delay_ns[k])))
    return out


def bench_clock(
    rates: Sequence[float] = CLOCK_RATES, *, quick: bool = False
) -> list[dict[str, Any]]:
    """ns per :meth:`SenderClocks.observe` call (best / median of repeats), per rate."""
    n = 5_000 if quick else 30_000  # 100 s / 600 s of a 50 Hz stream: windows fill and turn
    out = []
    for rate in rates:
        stream = _clock_stream(n, rate)
        per, cpu = [], []
        for _ in range(3 if quick else 5):
            clocks = SenderClocks()
            observe = clocks.observe
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            for t_send_ns, t_recv_ns in stream:
                observe("uav2", t_send_ns, t_recv_ns)
            per.append((time.perf_counter_ns() - t0) / n)
            cpu.append((time.thread_time_ns() - c0) / n)
        # the thread's CPU time too: on a machine shared with flights the wall time of
        # a batch counts the time the scheduler gave to others
        out.append({"rate": rate, "samples": n, "observe_ns": min(per),
                    "observe_median_ns": statistics.median(per), "observe_cpu_ns": min(cpu)})
    return out


def run(*, quick: bool = False) -> dict[str, Any]:
    """All core figures as one JSON-able dict."""
    ctl = bench_control(quick=quick)
    sims = bench_sim(quick=quick)
    by_n = {r["n"]: r for r in sims}
    growth = None
    if 100 in by_n and 1000 in by_n:
        growth = by_n[1000]["us_per_agent_step"] / by_n[100]["us_per_agent_step"]
    return {
        "control": ctl,
        "sim": sims,
        "clock": bench_clock(quick=quick),
        "sim_cost_growth_100_to_1000": growth,
        "targets": {
            "controller_step_us_at_k3": 30.0,
            "agent_steps_per_s_at_n1000": 200_000,
            "cost_growth_100_to_1000": 1.5,
        },
    }


def _print_table(res: dict[str, Any]) -> None:
    print("control step per agent (µs, best / median of batches)")
    print(f"  {'k':>4}  {'AgentController.step':>21}  {'agent_command':>15}")
    for r in res["control"]:
        a = f"{r['controller_step_us']:.1f} / {r['controller_step_median_us']:.1f}"
        b = f"{r['agent_command_us']:.1f} / {r['agent_command_median_us']:.1f}"
        print(f"  {r['k']:>4}  {a:>21}  {b:>15}")
    print("batch simulator (collision avoidance on, noise, wind, filter)")
    print(f"  {'n':>5}  {'ticks':>5}  {'agent-steps/s':>14}  {'µs/agent-step':>13}  links held")
    for r in res["sim"]:
        print(
            f"  {r['n']:>5}  {r['ticks']:>5}  {r['agent_steps_per_s']:>14,.0f}  "
            f"{r['us_per_agent_step']:>13.2f}  {r['links_held']}"
        )
    g = res["sim_cost_growth_100_to_1000"]
    if g is not None:
        print(f"  cost per agent-step, n=1000 vs n=100: {g:.2f}x (target <= 1.5x)")
    if res.get("clock"):
        print("SenderClocks.observe per message (ns, best / median of repeats; best CPU)")
        for r in res["clock"]:
            print(f"  rate {r['rate']:>4}  {r['observe_ns']:.0f} / {r['observe_median_ns']:.0f}"
                  f"; CPU {r['observe_cpu_ns']:.0f}  ({r['samples']} samples)")


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm bench core [--json] [--quick]``."""
    ap = argparse.ArgumentParser(prog="swarm bench core", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--quick", action="store_true", help="shorter runs (rougher figures)")
    ns = ap.parse_args(argv)
    res = run(quick=ns.quick)
    if ns.json:
        print(json.dumps(res))
    else:
        _print_table(res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
