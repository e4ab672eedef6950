"""The Foxglove server's pure parts: endpoints, control requests, the layout, the flags."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest

from logs import foxglove as fg
from logs.foxglove_live import (
    CONTROL_SERVICE,
    ControlRequestError,
    layout,
    layout_main,
    parse_control_request,
    parse_endpoint,
)
from swarm.config import load_scenario


def test_parse_endpoint_host_defaults_to_loopback() -> None:
    assert parse_endpoint("8765") == ("127.0.0.1", 8765)
    assert parse_endpoint("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_endpoint("[::1]:8765") == ("::1", 8765)
    assert parse_endpoint("localhost:0") == ("localhost", 0)


@pytest.mark.parametrize(("text", "words"), [
    ("eighty", "is not a number"), ("127.0.0.1:", "is not a number"),
    (":8765", "empty host"), ("70000", "outside 0..65535"), ("-1", "outside")])
def test_parse_endpoint_errors_name_the_flag_and_the_part(text: str, words: str) -> None:
    with pytest.raises(ValueError, match="--foxglove") as err:
        parse_endpoint(text)
    assert words in str(err.value)


def test_control_requests() -> None:
    assert parse_control_request(b'{"action": "hold"}') == ("hold", "*")
    assert parse_control_request(b'{"action": "land", "target": "uav3"}') == ("land", "uav3")
    assert parse_control_request(b'{"action": "emergency_stop"}') == ("emergency_stop", "*")
    for payload, words in [(b"hold", "not JSON"), (b"[1]", "JSON object"),
                           (b'{"action": "fly"}', "'fly' is not one of"),
                           (b'{"action": "hold", "who": 1}', "unknown field(s) who"),
                           (b'{"action": "hold", "target": "a b"}', "target"),
                           (b"{}", "None is not one of")]:
        with pytest.raises(ControlRequestError, match=CONTROL_SERVICE) as err:
            parse_control_request(payload)
        assert words in str(err.value), payload


def _panels(node: dict) -> list[dict]:
    if node.get("type") == "panel":
        return [node]
    out = []
    for item in node.get("items", []):
        out += _panels(item["content"])
    return out


def test_layout_has_scene_margins_log_modes_and_control_buttons() -> None:
    sc = load_scenario("paper")
    lay = layout(sc)
    assert lay["version"] == 1
    panels = {}
    for p in _panels(lay["content"]):
        panels.setdefault(p["panelType"], []).append(p)
    assert panels["ThreeDee"][0]["config"]["topics"][fg.SCENE_TOPIC]["visible"] is True
    assert panels["ThreeDee"][0]["config"]["followTf"] == fg.FRAME_ID
    series = [s["value"] for s in panels["Plot"][0]["config"]["paths"]]
    assert series == [f'{fg.LINKS_TOPIC}.links[:]{{label=="{sc.ids[i]}->{sc.ids[j]}"}}.margin_m'
                      for i, j in sc.edges]
    assert panels["Log"][0]["config"]["topicToRender"] == fg.LOG_TOPIC
    assert panels["Table"][0]["config"]["topicPath"] == f"{fg.AGENTS_TOPIC}.agents"
    buttons = {json.loads(p["config"]["requestPayload"])["action"]
               for p in panels["ServiceCall"]}
    assert buttons == {"start", "hold", "resume", "land", "emergency_stop"}
    assert {p["config"]["serviceName"] for p in panels["ServiceCall"]} == {CONTROL_SERVICE}
    # without a scenario: one dynamic series labelled by link
    (dyn,) = _panels(layout(None)["content"])[1]["config"]["paths"]
    assert (dyn["dynamicLabelField"], dyn["dynamicValueField"]) == ("label", "margin_m")


def test_swarm_foxglove_layout_writes_json(capsys: pytest.CaptureFixture[str], tmp_path) -> None:
    from swarm.cli import main

    assert main(["foxglove", "layout", "--scenario", "paper"]) == 0
    assert json.loads(capsys.readouterr().out) == layout(load_scenario("paper"))
    assert layout_main(["--scenario", "nope-no-such"]) == 2
    out = tmp_path / "fovswarm.json"
    assert layout_main(["-o", str(out)]) == 0 and json.loads(out.read_text())["version"] == 1


def test_flags_on_monitor_up_and_replay() -> None:
    from agents.launch.cli import build_parser, config_from_args
    from agents.monitor import _build_parser
    from logs.foxglove_live import check_foxglove_arguments
    from logs.replay import _parser

    ns = _build_parser().parse_args(["--foxglove", "8765", "--allow-control"])
    assert check_foxglove_arguments(ns) == ("127.0.0.1", 8765) and ns.allow_control
    with pytest.raises(ValueError, match="--allow-control needs --foxglove"):
        check_foxglove_arguments(_build_parser().parse_args(["--allow-control"]))
    ns = _parser().parse_args(["f.mcap", "--foxglove", "0.0.0.0:9001"])
    assert check_foxglove_arguments(ns) == ("0.0.0.0", 9001)
    with pytest.raises(SystemExit):
        _parser().parse_args(["f.mcap", "--allow-control"])  # a replay sends no controls
    cfg = config_from_args(build_parser().parse_args(
        ["paper", "--foxglove", "127.0.0.1:8765", "--allow-control"]))
    assert (cfg.foxglove, cfg.allow_control) == ("127.0.0.1:8765", True)
    with pytest.raises(ValueError, match="port"):
        config_from_args(build_parser().parse_args(["paper", "--foxglove", "x:y"]))


def test_swarm_up_plans_one_foxglove_server_on_the_ground_role(tmp_path) -> None:
    from agents.launch import UpConfig
    from agents.launch.run import Launch

    launch = Launch(UpConfig(scenario="paper", out_dir=tmp_path / "run", foxglove="0.0.0.0:8765",
                             allow_control=True), out=io.StringIO())
    launch.plan("tcp/127.0.0.1:7447")
    (proc,) = [p for p in launch.procs if p.group == "foxglove"]
    argv = proc.child.argv
    assert argv[argv.index("foxglove"):argv.index("foxglove") + 4] == [
        "foxglove", "serve", "--foxglove", "0.0.0.0:8765"]
    assert "--allow-control" in argv and argv[argv.index("--swarm") + 1] == "paper"
    assert argv[argv.index("--connect") + 1] == "tcp/127.0.0.1:7447"
    # --secure: the server's bus is a ground station's (the one role the ACL lets put on ctl)
    secure = Launch(UpConfig(scenario="paper", out_dir=tmp_path / "r3", foxglove="8765",
                             allow_control=True, secure=True), out=io.StringIO())
    from swarm import security

    security.init_keys(secure.keys_dir, swarm=secure.swarm, agents=secure.ids,
                       grounds=("ground",), routers=("router",), sims=("sim",), force=True)
    secure.plan("tls/127.0.0.1:7447")
    (proc,) = [p for p in secure.procs if p.group == "foxglove"]
    recorder = next(p for p in secure.procs if p.group == "recorder").child.argv
    config = proc.child.argv[proc.child.argv.index("--zenoh-config") + 1]
    assert config == recorder[recorder.index("--zenoh-config") + 1]
    assert Path(config) == security.role_config_path(secure.keys_dir, "ground")
    plain = Launch(UpConfig(scenario="paper", out_dir=tmp_path / "r2"), out=io.StringIO())
    plain.plan("tcp/127.0.0.1:7447")
    assert not [p for p in plain.procs if p.group == "foxglove"]


def test_swarm_foxglove_render_draws_a_recorded_scene(tmp_path) -> None:
    from logs.foxglove_live import render_main
    from logs.recorder import RecordingWriter
    from swarm import keys
    from swarm.messages import Pose

    sc = load_scenario("paper")
    rec = tmp_path / "r.mcap"
    with open(rec, "wb") as f:
        w = RecordingWriter(f, scenario=sc, swarm=sc.swarm, start_ns=10**18)
        for k, agent in enumerate(sc.ids):
            t = 10**18 + k
            w.write_message(keys.agent_key(sc.swarm, agent, "pose"), Pose(
                agent=agent, t_ns=t, seq=0, pos_m=(4.0 * k, 0.0, 5.0),
                vel_mps=(0.0, 0.0, 0.0), src_t_ns=t), t)
        w.finish()
    out = tmp_path / "scene.png"
    assert render_main([str(rec), "-o", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    empty = tmp_path / "e.mcap"
    with open(empty, "wb") as f:
        RecordingWriter(f, swarm="paper", start_ns=10**18).finish()
    assert render_main([str(empty), "-o", str(tmp_path / "x.png")]) == 1  # no scene in it
