"""Thin CLIs over the core: ``swarm check``, ``swarm simulate``, ``swarm scenario new``.

Each parses its arguments, loads the scenario and calls the library; the verdicts are
computed by :mod:`swarm.topology` and :mod:`swarm.sim`, never here.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from swarm.config import AgentConfig, ConfigError, Scenario, dump_scenario, load_scenario
from swarm.plan import PlanError


def parse_edges(text: str, n: int | None = None) -> list[tuple[int, int]]:
    """Parse ``"1>2,2>3"`` (1-based agent numbers, ``i>j``: i senses j) to 0-based pairs.

    Raises ValueError naming the bad item.
    """
    edges: list[tuple[int, int]] = []
    for k, item in enumerate(p.strip() for p in text.split(",")):
        if not item:
            continue
        parts = item.split(">")
        if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
            raise ValueError(f"--edges item {k + 1} {item!r}: expected 'i>j' with 1-based numbers")
        i, j = (int(p) - 1 for p in parts)
        if i < 0 or j < 0:
            raise ValueError(f"--edges item {k + 1} {item!r}: agent numbers start at 1")
        if n is not None and (i >= n or j >= n):
            raise ValueError(f"--edges item {k + 1} {item!r}: the scenario has {n} agents")
        if i == j:
            raise ValueError(f"--edges item {k + 1} {item!r}: an agent cannot sense itself")
        edges.append((i, j))
    if not edges:
        raise ValueError("--edges: no edges given")
    return edges


def _error(prog: str, exc: Exception) -> int:
    print(f"{prog}: error: {exc}", file=sys.stderr)
    return 2


def _report_dict(report: Any) -> dict[str, Any]:
    return {
        "stable": bool(report.stable),
        "forest": bool(report.forest),
        "s_psd": bool(report.s_psd),
        "min_eig": float(report.min_eig),
        "failed": report.failed,
    }


def check_main(argv: Sequence[str] | None = None) -> int:
    """``swarm check [SCENARIO] [--edges "1>2,2>3"] [--json]``; exit 0 iff stable (and inside)."""
    from swarm import fov, topology

    p = argparse.ArgumentParser(prog="swarm check", description=check_main.__doc__)
    p.add_argument("scenario", nargs="?", default=None, help="scenario name or TOML file")
    p.add_argument("--edges", help="edge list to check instead, 1-based: '1>2,2>3'")
    p.add_argument("-n", "--agents", type=int, help="agents for --edges without a scenario")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    a = p.parse_args(argv)
    try:
        scenario = load_scenario(a.scenario, force=True) if a.scenario else None
        if a.edges:
            n = scenario.n if scenario else a.agents
            edges = parse_edges(a.edges, n)
            if n is None:
                n = 1 + max(max(e) for e in edges)
        elif scenario is not None:
            n, edges = scenario.n, list(scenario.edges)
        else:
            scenario = load_scenario("paper", force=True)
            n, edges = scenario.n, list(scenario.edges)
    except (ConfigError, ValueError) as exc:
        return _error("swarm check", exc)

    report = topology.stability_report(n, np.array(edges, dtype=np.int64).reshape(-1, 2))
    out = _report_dict(report)
    out["n"] = n
    out["edges"] = [f"{i + 1}>{j + 1}" for i, j in edges]
    ok = bool(report.stable)
    if scenario is not None:
        geoms = scenario.sector_geoms()
        pos = scenario.start_positions_m()
        yaw = scenario.yaws_rad()
        per_edge = []
        for i, j in edges:
            inside = False
            best = -math.inf
            for g in geoms[i]:
                theta = yaw[i] + g.mount_rad
                m = fov.margins_m(pos[j], pos[i], theta, g.vp)
                best = max(best, float(np.min(m)))
                inside = inside or bool(fov.in_approx(pos[j], pos[i], theta, g.vp))
            per_edge.append({"edge": f"{scenario.ids[i]}>{scenario.ids[j]}", "inside": inside,
                             "margin_m": best})
        out["scenario"] = scenario.name
        out["start_inside"] = all(e["inside"] for e in per_edge)
        out["start_edges"] = per_edge
        ok = ok and out["start_inside"]
    if a.json:
        print(json.dumps(out))
    else:
        verdict = "STABLE" if report.stable else "NOT STABLE"
        print(f"graph {', '.join(out['edges'])} on {n} agents: {verdict}")
        print(f"  forest (L_E invertible): {out['forest']}")
        print(f"  S PSD: {out['s_psd']}   λ_min(sym S) = {out['min_eig']:.6g}")
        if report.failed:
            print(f"  failed: {report.failed}")
        if scenario is not None:
            for e in out["start_edges"]:
                mark = "inside s̃" if e["inside"] else "NOT inside s̃"
                print(f"  start {e['edge']}: {mark} (margin {e['margin_m']:.3f} m)")
    return 0 if ok else 1


def _sim_verdict(result: Any, scenario: Scenario) -> dict[str, Any]:
    held = [bool(h) for h in result.links_held]
    return {
        "scenario": scenario.name,
        "duration_s": float(result.t_s[-1]) if len(result.t_s) else 0.0,
        "links_held": all(held),
        "links": {
            f"{scenario.ids[i]}>{scenario.ids[j]}": {
                "held": held[k],
                "min_margin_m": float(np.min(result.margins_m[:, k, :])),
            }
            for k, (i, j) in enumerate(scenario.edges)
        },
        "min_margin_m": float(result.min_margin_m),
        "min_distance_m": float(result.min_distance_m),
        "max_speed_mps": float(result.max_speed_mps),
        "events": [
            {"t_s": float(ev.t_s), "kind": ev.kind, "agent": ev.agent, "detail": ev.detail}
            for ev in result.events
        ],
    }


def simulate_main(argv: Sequence[str] | None = None) -> int:
    """``swarm simulate [SCENARIO] [--duration S] [--seed N] [--out FILE.mcap] [--json]``.

    Exit 1 when a link broke, 2 on bad input, else 0.
    """
    from swarm import sim

    p = argparse.ArgumentParser(prog="swarm simulate", description=simulate_main.__doc__)
    p.add_argument("scenario", nargs="?", default="paper", help="scenario name or TOML file")
    p.add_argument("--duration", type=float, help="seconds (default: the scenario's)")
    p.add_argument("--seed", type=int, help="random seed (default: the scenario's)")
    p.add_argument("--v-leader", type=float, help="override the leader's reference amplitude, m/s")
    p.add_argument("--out", type=Path, help="also write the run as MCAP (same layout as live)")
    p.add_argument("--force", action="store_true", help="accept an unstable graph / bad start")
    p.add_argument("--json", action="store_true", help="print the verdict as one JSON object")
    a = p.parse_args(argv)
    if a.duration is not None and not (a.duration > 0 and math.isfinite(a.duration)):
        return _error("swarm simulate", ValueError(f"--duration must be > 0, got {a.duration}"))
    try:
        scenario = load_scenario(a.scenario, force=a.force)
    except ConfigError as exc:
        return _error("swarm simulate", exc)
    if a.v_leader is not None:
        import dataclasses

        # the leader may fly faster than the followers can: that is the point of the test
        scenario = scenario.with_changes(
            reference=dataclasses.replace(scenario.reference, amplitude_mps=a.v_leader),
            limits=dataclasses.replace(
                scenario.limits,
                leader_v_max_mps=max(scenario.limits.v_max_mps, a.v_leader),
            ),
        )
    try:
        result = sim.simulate(scenario, duration_s=a.duration, seed=a.seed,
                              allow_bad_start=a.force)
    except PlanError as exc:
        return _error("swarm simulate", exc)
    verdict = _sim_verdict(result, scenario)
    if a.out is not None:
        from logs.recorder import write_simulation

        write_simulation(result, scenario, a.out)
        verdict["mcap"] = str(a.out)
    if a.json:
        print(json.dumps(verdict))
    else:
        state = "ALL LINKS HELD" if verdict["links_held"] else "LINK BROKEN"
        print(f"{scenario.name}: {verdict['duration_s']:.1f} s simulated: {state}")
        for name, link in verdict["links"].items():
            print(f"  {name}: {'held' if link['held'] else 'BROKEN'}, "
                  f"min margin {link['min_margin_m']:.3f} m")
        print(f"  min distance {verdict['min_distance_m']:.2f} m, "
              f"max speed {verdict['max_speed_mps']:.2f} m/s, {len(verdict['events'])} events")
        for ev in verdict["events"][:20]:
            print(f"    t={ev['t_s']:7.2f} s  {ev['kind']:<12} {ev['agent']}  {ev['detail']}")
        if a.out is not None:
            print(f"  recording: {a.out}")
    return 0 if verdict["links_held"] else 1


def _layout(n: int, layout: str, spacing_m: float) -> np.ndarray:
    """Start positions (n, 2), ENU m: a line along x, or a near-square grid."""
    if layout == "line":
        return np.stack([np.arange(n) * spacing_m, np.zeros(n)], axis=1)
    cols = math.ceil(math.sqrt(n))
    idx = np.arange(n)
    return np.stack([(idx % cols) * spacing_m, (idx // cols) * spacing_m], axis=1).astype(float)


def scenario_new_main(argv: Sequence[str] | None = None) -> int:
    """``swarm scenario new --agents N [--layout line|grid] [--out FILE]``.

    Places N UAVs, selects a stable spanning forest of sensing edges (the leader, the
    last agent, senses nobody) and writes a scenario that loads without --force.
    """
    from swarm import topology

    p = argparse.ArgumentParser(prog="swarm scenario new", description=scenario_new_main.__doc__)
    p.add_argument("--agents", type=int, required=True, help="number of UAVs (≥ 2)")
    p.add_argument("--layout", choices=("line", "grid"), default="line")
    p.add_argument("--spacing", type=float, default=4.5, help="distance between neighbours, m")
    p.add_argument("--name", default=None, help="scenario and swarm name (default: swarmN)")
    p.add_argument("--duration", type=float, default=None, help="seconds (default: paper's)")
    p.add_argument("--out", type=Path, help="output TOML (default: stdout)")
    a = p.parse_args(argv)
    if a.agents < 2:
        return _error("swarm scenario new", ValueError(f"--agents must be ≥ 2, got {a.agents}"))
    if not 1.0 < a.spacing < 8.0:
        return _error("swarm scenario new", ValueError("--spacing must be in (1, 8) m"))
    base = load_scenario("paper")
    if a.duration is not None:
        base = base.with_changes(duration_s=a.duration)
    name = a.name or f"swarm{a.agents}"
    pos = _layout(a.agents, a.layout, a.spacing)
    sectors = base.agents[0].sectors
    yaw = np.zeros(a.agents)
    geoms = [base.sector_geoms()[0]] * a.agents
    leader = a.agents - 1
    try:
        sel = topology.select_topology(pos, yaw, geoms, no_out={leader})
    except ValueError as exc:
        return _error("swarm scenario new", exc)
    edges = [(int(i), int(j)) for i, j in np.asarray(sel.edges).reshape(-1, 2)]
    agents = [
        AgentConfig(
            id=f"uav{k + 1}",
            role="leader" if k == leader else "follower",
            start_pos_m=(float(pos[k, 0]), float(pos[k, 1])),
            yaw_rad=0.0,
            sectors=sectors,
        )
        for k in range(a.agents)
    ]
    text = dump_scenario(name=name, agents=agents, edges=edges, base=base)
    try:
        from swarm.config import parse_scenario

        parse_scenario(text, source=str(a.out or "<generated>"))
    except ConfigError as exc:  # a bug here, not the user's input: say so plainly
        return _error("swarm scenario new", RuntimeError(f"generated scenario is invalid: {exc}"))
    if a.out:
        a.out.write_text(text, encoding="utf-8")
        print(f"wrote {a.out}: {a.agents} UAVs, {len(edges)} edges, "
              f"min start margin {float(sel.min_margin_m):.3f} m")
    else:
        sys.stdout.write(text)
    return 0
