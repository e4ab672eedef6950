"""The monitor's pure model (state, alarms, snapshot) and its 100x30 rendering."""

from __future__ import annotations

import io
import json

import pytest
from rich.console import Console

from agents.monitor import KeyCommands, MonitorModel, margin_bar, render
from swarm import keys, messages
from swarm.messages import AgentStatus, Control, LinkStatus, Pose, VehicleState, VelocityCmd

SWARM = "paper"
IDS = ("uav1", "uav2", "uav3", "uav4")
LINKS = (("uav1", "uav2"), ("uav2", "uav3"), ("uav3", "uav4"))


def _model() -> MonitorModel:
    return MonitorModel(swarm=SWARM, expected_agents=IDS, expected_links=LINKS, stale_s=0.5,
                        near_m=0.5, collision_m=2.0, hard_m=0.6)


def _pose(agent: str, x: float, y: float, seq: int = 0) -> bytes:
    return messages.encode(Pose(agent=agent, t_ns=1, seq=seq, pos_m=(x, y, 5.0),
                                vel_mps=(0.0, 0.5, 0.0), src_t_ns=1))


def _status(agent: str, target: str | None, margins: tuple[float, float, float, float],
            *, inside: bool = True, mode: str = "track", reason: str = "") -> bytes:
    links = ()
    if target is not None:
        links = (LinkStatus(target=target, sector=0, margins_m=margins, inside_sector=inside,
                            inside_approx=inside, in_collision=False, energy=0.25),)
    return messages.encode(AgentStatus(agent=agent, t_ns=1, seq=0, mode=mode, hold_reason=reason,
                                       links=links, loop_hz=50.0, invalid={}, yaw_rad=0.0,
                                       yaw_mismatch=False))


def _state(agent: str, armed: bool = True) -> bytes:
    return messages.encode(VehicleState(
        agent=agent, t_ns=1, seq=0, autopilot="ardupilot", mode="GUIDED", armed=armed,
        local_pos_m=(0.0, 0.0, 5.0), local_vel_mps=(0.0, 0.0, 0.0), yaw_rad=0.0, lat_deg=None,
        lon_deg=None, alt_m=None, scenario_pos_m=None, heartbeat_age_s=0.1, battery_v=None,
        battery_pct=None, link_lost=0, link_received=10, rejected_signing=0, malformed=0,
        watchdog="ok"))


def _cmd(agent: str) -> bytes:
    return messages.encode(VelocityCmd(agent=agent, t_ns=1, seq=0, vel_mps=(0.1, -0.2, 0.0),
                                       yaw_rate_radps=0.0, mode="track", reason="", src_t_ns=1))


def _healthy(model: MonitorModel, now_s: float) -> None:
    xs = {"uav1": 0.0, "uav2": 4.5, "uav3": 9.0, "uav4": 13.5}
    for i, agent in enumerate(IDS):
        model.on_payload(keys.agent_key(SWARM, agent, "pose"), _pose(agent, xs[agent], 0.0), now_s)
        model.on_payload(keys.agent_key(SWARM, agent, "state"), _state(agent), now_s)
        model.on_payload(keys.agent_key(SWARM, agent, "cmd"), _cmd(agent), now_s)
        target = IDS[i + 1] if i < 3 else None
        model.on_payload(keys.agent_key(SWARM, agent, "status"),
                         _status(agent, target, (2.0, 1.5 - 0.1 * i, 3.0, 2.5)), now_s)
        model.on_alive(keys.alive_key(SWARM, agent), True)


def test_snapshot_of_a_healthy_swarm_has_four_agents_three_links_and_no_alarm() -> None:
    model = _model()
    _healthy(model, 10.0)
    snap = model.snapshot(10.1)
    json.dumps(snap)  # JSON-ready
    assert [a["agent"] for a in snap["agents"]] == list(IDS)
    assert [(lk["source"], lk["target"]) for lk in snap["links"]] == list(LINKS)
    assert snap["links_inside"] == 3
    assert snap["min_margin_m"] == pytest.approx(1.3)
    assert snap["links"][2]["margins_m"] == pytest.approx([2.0, 1.3, 3.0, 2.5])
    assert snap["agents"][0]["armed"] is True
    assert snap["agents"][0]["cmd_mps"] == pytest.approx([0.1, -0.2, 0.0])
    assert snap["agents"][1]["ages_s"]["pose"] == pytest.approx(0.1)
    assert snap["alarms"] == []


def test_alarms_for_stale_boundary_outside_collision_invalid_lost_and_hold() -> None:
    model = _model()
    _healthy(model, 10.0)
    # uav2's link to uav3 near its boundary, uav3's link broken, uav1 holds.
    model.on_payload(keys.agent_key(SWARM, "uav2", "status"),
                     _status("uav2", "uav3", (2.0, 0.2, 3.0, 2.5)), 10.0)
    model.on_payload(keys.agent_key(SWARM, "uav3", "status"),
                     _status("uav3", "uav4", (2.0, -0.1, 3.0, 2.5), inside=False), 10.0)
    model.on_payload(keys.agent_key(SWARM, "uav1", "status"),
                     _status("uav1", "uav2", (2.0, 1.0, 3.0, 2.5), mode="hold",
                             reason="uav2 pose stale"), 10.0)
    # uav4 flies 0.5 m from uav3: hard collision radius.
    model.on_payload(keys.agent_key(SWARM, "uav4", "pose"), _pose("uav4", 9.5, 0.0), 10.0)
    model.on_payload(keys.agent_key(SWARM, "uav2", "pose"), b'{"agent": "uav2"}', 10.0)
    model.on_alive(keys.alive_key(SWARM, "uav2"), False)
    alarms = model.alarms(10.2)
    kinds = {(a.kind, a.agent) for a in alarms}
    assert ("boundary", "uav2") in kinds
    assert ("outside", "uav3") in kinds
    assert ("hold", "uav1") in kinds
    assert ("collision", "uav3") in kinds
    assert ("invalid", "uav2") in kinds
    assert ("lost", "uav2") in kinds
    assert not any(a.kind == "stale" for a in alarms)
    assert alarms[0].level == "crit"
    assert "missing required field" in model.last_invalid
    # 0.6 s later everybody's data is stale (> stale_s = 0.5 s).
    stale = {a.agent for a in model.alarms(10.6) if a.kind == "stale"}
    assert stale == set(IDS)


def test_expected_agents_and_links_without_data_are_reported() -> None:
    model = _model()
    snap = model.snapshot(0.0)
    assert len(snap["agents"]) == 4 and all(a["mode"] is None for a in snap["agents"])
    assert [lk["reported"] for lk in snap["links"]] == [False, False, False]
    assert snap["min_margin_m"] is None
    assert {a["kind"] for a in snap["alarms"]} == {"no_data"}


def test_process_tokens_and_foreign_keys() -> None:
    model = _model()
    model.on_alive("swarm/paper/uav1/alive/bridge", True)
    model.on_alive("swarm/paper/_ground/alive/recorder", True)
    model.on_alive("swarm/paper/uav1/alive/bridge", False)
    model.on_alive("swarm/paper/_ground/alive/recorder", False)
    kinds = {(a.kind, a.agent) for a in model.alarms(0.0)}
    assert ("lost", "uav1") in kinds and ("lost", "_ground") in kinds
    model.on_payload("swarm/paper/uav1/bogus", b"{}", 0.0)
    assert model.invalid_by_key == {"swarm/paper/uav1/bogus": 1}


def test_rates_count_arrivals_in_the_window() -> None:
    model = _model()
    for k in range(100):  # 50 Hz for 2 s
        model.on_payload(keys.agent_key(SWARM, "uav1", "pose"), _pose("uav1", 0, 0, k), k * 0.02)
    rate = model.snapshot(1.99)["agents"][0]["rates_hz"]["pose"]
    assert rate == pytest.approx(50.0, abs=1.0)


def test_control_messages_are_kept() -> None:
    model = _model()
    ctl = messages.encode(Control(issuer="ground", t_ns=1, seq=0, action="hold"))
    model.on_payload(keys.ctl_key(SWARM), ctl, 0.0)
    assert [c.action for c in model.controls] == ["hold"]


def test_key_commands_need_confirmation_for_emergency_stop() -> None:
    kc = KeyCommands()
    assert [kc.press(k) for k in "hrsl"] == ["hold", "resume", "start", "land"]
    assert kc.press("e") is None and "y/n" in kc.prompt
    assert kc.press("n") is None and kc.prompt == "" and "cancelled" in kc.note
    assert kc.press("e") is None
    assert kc.press("y") == "emergency_stop"
    assert kc.press("x") is None and not kc.quit
    kc.press("q")
    assert kc.quit


def test_margin_bar_is_monotone_and_fixed_width() -> None:
    bars = [margin_bar(m, 2.0) for m in (-1.0, 0.0, 0.3, 1.0, 2.0, 5.0)]
    assert all(len(b) == 5 for b in bars)
    filled = [len(b.rstrip()) for b in bars]
    assert filled == sorted(filled) and filled[0] == 0 and filled[-1] == 5


def _screen(model: MonitorModel, now_s: float, **kw: object) -> list[str]:
    console = Console(width=100, height=30, record=True, color_system=None, file=io.StringIO())
    console.print(render(model, now_s, width=100, height=30, **kw))
    return console.export_text().rstrip("\n").split("\n")


def test_render_fits_100x30_and_shows_agents_links_and_alarms() -> None:
    model = _model()
    _healthy(model, 10.0)
    model.on_payload(keys.agent_key(SWARM, "uav2", "status"),
                     _status("uav2", "uav3", (2.0, 0.2, 3.0, 2.5)), 10.0)
    lines = _screen(model, 10.1, prompt="EMERGENCY STOP all agents? y/n")
    assert len(lines) <= 30 and max(len(line) for line in lines) <= 100
    text = "\n".join(lines)
    for agent in IDS:
        assert agent in text
    for src, dst in LINKS:
        assert f"{src}>{dst}" in text
    assert "near boundary" in text and "y/n" in text and "0.20" in text


def test_render_of_a_large_swarm_is_clipped_to_the_screen() -> None:
    ids = [f"uav{k}" for k in range(1, 33)]
    model = MonitorModel(swarm=SWARM, expected_agents=ids,
                         expected_links=[(ids[k], ids[k + 1]) for k in range(31)])
    lines = _screen(model, 0.0)
    assert len(lines) <= 30 and max(len(line) for line in lines) <= 100
    assert "more" in "\n".join(lines)


def test_model_rejects_bad_thresholds() -> None:
    with pytest.raises(ValueError, match="stale_s"):
        MonitorModel(swarm=SWARM, stale_s=0.0)
    with pytest.raises(ValueError, match="swarm id"):
        MonitorModel(swarm="bad/id")
