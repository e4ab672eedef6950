"""Derived Foxglove channels validate against Foxglove's published JSON Schemas."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jsonschema
import msgspec
import numpy as np
import pytest
from referencing import Registry, Resource
from referencing.jsonschema import DRAFT202012

from logs import foxglove as fg
from swarm.config import load_scenario
from swarm.messages import AgentStatus, LinkStatus, Pose

DATA = Path(__file__).resolve().parents[1] / "data" / "foxglove"
T0 = 1_700_000_000_123_456_789


def _registry() -> Registry:
    resources = []
    for name in ("LineageInfo.json", "InputReference.json", "StateReference.json"):
        contents = json.loads((DATA / name).read_text())
        resources.append((name, Resource.from_contents(contents,
                                                       default_specification=DRAFT202012)))
    return Registry().with_resources(resources)


def _validator(schema_name: str) -> jsonschema.Draft202012Validator:
    file = {fg.POSE_IN_FRAME: "PoseInFrame.json", fg.SCENE_UPDATE: "SceneUpdate.json",
            fg.LOG: "Log.json"}[schema_name]
    schema = json.loads((DATA / file).read_text())
    assert schema["title"] == schema_name  # the exact Foxglove schema name
    return jsonschema.Draft202012Validator(schema, registry=_registry())


def _status(agent: str, t_ns: int, mode: str, reason: str, margin: float, *,
            inside: bool = True, collision: bool = False) -> AgentStatus:
    link = LinkStatus(target="uav2", sector=0, margins_m=(margin, 1.0, 2.0, 3.0),
                      inside_sector=inside, inside_approx=inside, in_collision=collision,
                      energy=0.5)
    return AgentStatus(agent=agent, t_ns=t_ns, seq=0, mode=mode, hold_reason=reason,
                       links=(link,), loop_hz=50.0, invalid={}, yaw_rad=0.1, yaw_mismatch=False)


def _pose(agent: str, t_ns: int, x: float, y: float) -> Pose:
    return Pose(agent=agent, t_ns=t_ns, seq=0, pos_m=(x, y, 5.0), vel_mps=(0.0, 0.0, 0.0),
                src_t_ns=t_ns)


def _run_paper() -> list[fg.Derived]:
    deriver = fg.FoxgloveDeriver(load_scenario("paper"), scene_period_ns=0)
    out: list[fg.Derived] = []
    positions = {"uav1": (0.0, 0.0), "uav2": (4.5, 1.0), "uav3": (9.0, -0.5), "uav4": (13.5, 0.0)}
    t = T0
    for agent, (x, y) in positions.items():
        out += deriver.on_message("pose", _pose(agent, t, x, y), t)
    out += deriver.on_message("status", _status("uav1", t + 1, "track", "", 2.0), t + 1)
    out += deriver.on_message("status", _status("uav1", t + 2, "hold",
                                                "neighbour uav2 stale (0.60 s)", 0.1), t + 2)
    out += deriver.on_message("status", _status("uav1", t + 3, "estop", "", -0.1,
                                                inside=False, collision=True), t + 3)
    return out


VENDORED = (fg.POSE_IN_FRAME, fg.SCENE_UPDATE, fg.LOG)


def sdk_frame_transforms(body: dict) -> object:
    """Build foxglove-sdk's own FrameTransforms from a /tf JSON body: its classes take only
    the fields and types of Foxglove's schema (TypeError otherwise), and encode it."""
    import foxglove.messages as fm

    tfs = [fm.FrameTransform(
        timestamp=fm.Timestamp(sec=t["timestamp"]["sec"], nsec=t["timestamp"]["nsec"]),
        parent_frame_id=t["parent_frame_id"], child_frame_id=t["child_frame_id"],
        translation=fm.Vector3(**t["translation"]), rotation=fm.Quaternion(**t["rotation"]))
        for t in body["transforms"]]
    msg = fm.FrameTransforms(transforms=tfs)
    assert msg.encode()
    assert set(body) == {"transforms"}
    return msg


def test_every_derived_message_validates_against_foxglove_schemas() -> None:
    derived = _run_paper()
    kinds = {name for _, name, _, _ in derived}
    assert kinds == {fg.POSE_IN_FRAME, fg.SCENE_UPDATE, fg.LOG, fg.FRAME_TRANSFORMS,
                     fg.LINK_MARGINS, fg.AGENT_MODES}
    assert {(t, n) for t, n, _, _ in derived} <= set(fg.derived_topics(
        ["uav1", "uav2", "uav3", "uav4"]))
    for topic, name, _t, data in derived:
        body = json.loads(data)
        if name in VENDORED:
            _validator(name).validate(body)
        elif name == fg.FRAME_TRANSFORMS:
            sdk_frame_transforms(body)
        # also against the schema stored with the channel in the MCAP file
        jsonschema.Draft202012Validator(json.loads(fg.channel_schema(name))).validate(body)
        if name == fg.POSE_IN_FRAME:
            assert topic.startswith("/foxglove/") and topic.endswith("/pose")


def test_vendored_schemas_reject_a_wrong_layout() -> None:
    bad = {"timestamp": {"sec": 1, "nsec": 2_000_000_000}, "frame_id": "world",
           "pose": {"position": {"x": 0, "y": 0, "z": 0},
                    "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}
    with pytest.raises(jsonschema.ValidationError):
        _validator(fg.POSE_IN_FRAME).validate(bad)  # nsec over 1e9
    with pytest.raises(jsonschema.ValidationError):
        _validator(fg.SCENE_UPDATE).validate({"deletions": [], "entities": [{"id": "x"}]})


def test_scene_has_uavs_sectors_and_links_coloured_by_margin() -> None:
    scenes = [json.loads(d) for _, n, _, d in _run_paper() if n == fg.SCENE_UPDATE]
    last = scenes[-1]
    ids = {e["id"] for e in last["entities"]}
    assert {"uav1", "uav2", "uav3", "uav4", "links"} <= ids
    uav1 = next(e for e in last["entities"] if e["id"] == "uav1")
    loops = [ln for ln in uav1["lines"] if ln["type"] == 1]
    strips = [ln for ln in uav1["lines"] if ln["type"] == 0]
    assert len(loops) == 4  # four true sector outlines
    assert strips  # the s~ arcs of the sector holding the link
    links = next(e for e in last["entities"] if e["id"] == "links")["lines"]
    assert links and links[0]["color"] == {"r": 1.0, "g": 0.0, "b": 0.0, "a": 1.0}  # out of s~
    first_with_link = next(json.loads(d) for _, n, _, d in _run_paper()
                           if n == fg.SCENE_UPDATE and json.loads(d)["entities"][-1]["lines"])
    assert first_with_link["entities"][-1]["lines"][0]["color"]["g"] == 1.0  # 2 m: green


def test_events_logged_once_per_transition() -> None:
    logs = [json.loads(d) for _, n, _, d in _run_paper() if n == fg.LOG]
    text = [(x["level"], x["message"]) for x in logs]
    assert any(level == fg.LEVEL_WARNING and "STALE" in m for level, m in text)
    assert any(level == fg.LEVEL_WARNING and "near its boundary" in m for level, m in text)
    assert any(level == fg.LEVEL_ERROR and "EMERGENCY STOP" in m for level, m in text)
    assert any(level == fg.LEVEL_ERROR and "left s~" in m for level, m in text)
    assert sum("collision radius" in m for _, m in text) == 1


def test_stamp_splits_nanoseconds() -> None:
    assert fg.stamp(T0) == {"sec": 1_700_000_000, "nsec": 123_456_789}
    assert fg.stamp(-5) == {"sec": 0, "nsec": 0}


def test_pose_orientation_is_the_yaw_quaternion() -> None:
    deriver = fg.FoxgloveDeriver(None)
    deriver.on_message("status", _status("a1", T0, "track", "", 1.0), T0)
    (_, _, _, data), *_ = deriver.on_message("pose", _pose("a1", T0, 1.0, 2.0), T0)
    q = msgspec.json.decode(data)["pose"]["orientation"]
    assert math.isclose(2 * math.atan2(q["z"], q["w"]), 0.1)


def test_sector_arcs_lie_on_their_circles_inside_the_true_sector() -> None:
    from swarm import fov

    beta, rho = math.radians(90), 8.0
    vp = fov.virtual_points(beta, rho)
    shape = fg.sector_shape(0.0, beta, rho, vp.offsets_m, vp.radii_m)
    assert len(shape.arcs_m) >= 3  # outer rim and both side disks (the rear one only touches)
    pts = np.vstack(shape.arcs_m)
    on_some_circle = np.min(np.abs(np.linalg.norm(pts[:, None, :] - vp.offsets_m, axis=2)
                                   - vp.radii_m), axis=1)
    assert np.all(on_some_circle < 1e-9)
    # boundary of s~ is inside the closed true sector (s~ is a subset), up to 1 mm
    r = np.linalg.norm(pts, axis=1)
    ang = np.abs(np.arctan2(pts[:, 1], pts[:, 0]))
    assert np.all(r <= rho + 1e-3)
    assert np.all((ang <= beta / 2 + 1e-3) | (r < 1e-3))


def test_tf_links_and_modes_carry_the_swarm() -> None:
    derived = _run_paper()
    tf = [json.loads(d) for t, _, _, d in derived if t == fg.TF_TOPIC][-1]
    frames = {x["child_frame_id"]: x for x in tf["transforms"]}
    assert set(frames) == {"uav1", "uav2", "uav3", "uav4"}
    assert frames["uav2"]["parent_frame_id"] == "world"
    assert frames["uav2"]["translation"] == {"x": 4.5, "y": 1.0, "z": 5.0}
    links = [json.loads(d) for t, _, _, d in derived if t == fg.LINKS_TOPIC]
    assert [x["links"][0]["margin_m"] for x in links] == [1.0, 0.1, -0.1]  # min of (m, 1, 2, 3)
    assert links[0]["links"][0]["label"] == "uav1->uav2" and links[0]["agent"] == "uav1"
    modes = [json.loads(d) for t, _, _, d in derived if t == fg.AGENTS_TOPIC][-1]
    row = next(r for r in modes["agents"] if r["agent"] == "uav1")
    assert row["mode"] == "estop" and row["links_held"] == 0 and row["min_margin_m"] == -0.1
