"""Derived Foxglove channels: the swarm in Foxglove's 3D panel with no set-up.

Beside the raw channels (one per zenoh key, the payload bytes as sent), the recorder and
:func:`logs.recorder.write_simulation` write three derived channels in Foxglove's
well-known schemas, JSON-encoded, with the exact schema names and field layout
(timestamps ``{"sec", "nsec"}``):

- ``/foxglove/<agent>/pose`` — ``foxglove.PoseInFrame`` per Pose sample (frame ``world``
  = the scenario's local ENU frame, m; orientation = the agent's yaw about +z).
- ``/foxglove/scene`` — ``foxglove.SceneUpdate`` at most every ``scene_period_ns``: per
  UAV a sphere, its label, its hard collision radius (flat cylinder), its FOV sectors'
  true outlines (LINE_LOOP) and, for the sectors that hold a link, the boundary arcs of
  the approximation s̃ (the disk arcs, LINE_STRIP); one line per sensing link coloured by
  its smallest margin (green ≥ ``margin_scale_m``, through yellow, red at 0 or outside s̃).
- ``/foxglove/log`` — ``foxglove.Log`` for events: hold (and stale, which is a hold
  reason), emergency stop, resume, a link near its boundary (smallest margin below
  ``near_boundary_m``) or out of s̃, a pair inside the collision radius.
- ``/tf`` — ``foxglove.FrameTransforms`` with each scene: frame ``world`` → frame
  ``<agent>`` (the UAV's position, yaw about +z), so a 3D panel has a frame tree to follow
  a UAV with no set-up.
- ``/fovswarm/links`` — ``fovswarm.LinkMargins`` per AgentStatus: each of the agent's links
  with its label ``<agent>-><target>`` and smallest margin ``margin_m`` (a Plot panel draws
  ``/fovswarm/links.links[:]{label=="uav1->uav2"}.margin_m``, or the dynamic series
  labelled by ``label``).
- ``/fovswarm/agents`` — ``fovswarm.AgentModes`` with each scene: one row per agent (mode,
  hold reason, links held, smallest margin, position) for a Table panel.

The live Foxglove server (:mod:`logs.foxglove_live`) publishes these same bytes.

The geometry needs the scenario (sectors, radii); without one the scene shows UAVs and
links only. Pure apart from msgspec/numpy: no clocks, no I/O; times come in as t_ns.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final

import msgspec
import numpy as np

from swarm.messages import AgentStatus, Pose, VelocityCmd

if TYPE_CHECKING:
    from swarm.config import Scenario

__all__ = [
    "AGENTS_TOPIC",
    "AGENT_MODES",
    "FRAME_TRANSFORMS",
    "LINKS_TOPIC",
    "LINK_MARGINS",
    "LOG",
    "LOG_TOPIC",
    "POSE_IN_FRAME",
    "SCENE_TOPIC",
    "SCENE_UPDATE",
    "TF_TOPIC",
    "Derived",
    "FoxgloveDeriver",
    "channel_schema",
    "derived_topics",
    "pose_topic",
    "stamp",
]

POSE_IN_FRAME: Final[str] = "foxglove.PoseInFrame"
SCENE_UPDATE: Final[str] = "foxglove.SceneUpdate"
LOG: Final[str] = "foxglove.Log"
FRAME_TRANSFORMS: Final[str] = "foxglove.FrameTransforms"
LINK_MARGINS: Final[str] = "fovswarm.LinkMargins"
AGENT_MODES: Final[str] = "fovswarm.AgentModes"
SCENE_TOPIC: Final[str] = "/foxglove/scene"
LOG_TOPIC: Final[str] = "/foxglove/log"
TF_TOPIC: Final[str] = "/tf"
LINKS_TOPIC: Final[str] = "/fovswarm/links"
AGENTS_TOPIC: Final[str] = "/fovswarm/agents"
FRAME_ID: Final[str] = "world"

LEVEL_INFO: Final[int] = 2
LEVEL_WARNING: Final[int] = 3
LEVEL_ERROR: Final[int] = 4

_ENC: Final = msgspec.json.Encoder()


def pose_topic(agent: str) -> str:
    """``/foxglove/<agent>/pose``."""
    return f"/foxglove/{agent}/pose"


def derived_topics(agents: Sequence[str]) -> list[tuple[str, str]]:
    """(topic, schema name) of every derived channel for these agents (pre-advertising)."""
    return [*((pose_topic(a), POSE_IN_FRAME) for a in agents), (SCENE_TOPIC, SCENE_UPDATE),
            (TF_TOPIC, FRAME_TRANSFORMS), (LOG_TOPIC, LOG), (LINKS_TOPIC, LINK_MARGINS),
            (AGENTS_TOPIC, AGENT_MODES)]


def stamp(t_ns: int) -> dict[str, int]:
    """Foxglove time ``{"sec", "nsec"}`` of an epoch time in ns (negative clamps to 0)."""
    t_ns = max(int(t_ns), 0)
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


# ---------------------------------------------------------------- schemas for the MCAP channels
def _obj(title: str, props: Mapping[str, Any], required: Sequence[str] | None = None) -> dict:
    return {"title": title, "type": "object", "properties": dict(props),
            "required": list(props if required is None else required)}


_NUM: Final = {"type": "number"}
_TIME: Final = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0},
    "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_DURATION: Final = {"type": "object", "title": "duration", "properties": {
    "sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VEC3: Final = _obj("foxglove.Vector3", {"x": _NUM, "y": _NUM, "z": _NUM})
_POINT3: Final = _obj("foxglove.Point3", {"x": _NUM, "y": _NUM, "z": _NUM})
_QUAT: Final = _obj("foxglove.Quaternion", {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM})
_POSE: Final = _obj("foxglove.Pose", {"position": _VEC3, "orientation": _QUAT})
_COLOR: Final = _obj("foxglove.Color", {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM})
_BOOL: Final = {"type": "boolean"}
_STR: Final = {"type": "string"}
_INDICES: Final = {"type": "array", "items": {"type": "integer", "minimum": 0}}


def _array(items: Mapping[str, Any]) -> dict:
    return {"type": "array", "items": dict(items)}


_LINE: Final = _obj("foxglove.LinePrimitive", {
    "type": {"title": "foxglove.LineType", "oneOf": [
        {"title": "LINE_STRIP", "const": 0}, {"title": "LINE_LOOP", "const": 1},
        {"title": "LINE_LIST", "const": 2}]},
    "pose": _POSE, "thickness": _NUM, "scale_invariant": _BOOL, "points": _array(_POINT3),
    "color": _COLOR, "colors": _array(_COLOR), "indices": _INDICES})
_SPHERE: Final = _obj("foxglove.SpherePrimitive", {"pose": _POSE, "size": _VEC3, "color": _COLOR})
_CYLINDER: Final = _obj("foxglove.CylinderPrimitive", {
    "pose": _POSE, "size": _VEC3, "bottom_scale": _NUM, "top_scale": _NUM, "color": _COLOR})
_TEXT: Final = _obj("foxglove.TextPrimitive", {
    "pose": _POSE, "billboard": _BOOL, "font_size": _NUM, "scale_invariant": _BOOL,
    "color": _COLOR, "text": _STR})
_OTHER: Final = {"type": "object"}  # primitive kinds this module never emits (always empty)
_ENTITY: Final = _obj("foxglove.SceneEntity", {
    "timestamp": _TIME, "frame_id": _STR, "id": _STR, "lifetime": _DURATION,
    "frame_locked": _BOOL,
    "metadata": _array(_obj("foxglove.KeyValuePair", {"key": _STR, "value": _STR})),
    "arrows": _array(_OTHER), "cubes": _array(_OTHER), "spheres": _array(_SPHERE),
    "cylinders": _array(_CYLINDER), "lines": _array(_LINE), "triangles": _array(_OTHER),
    "texts": _array(_TEXT), "models": _array(_OTHER)})
_DELETION: Final = _obj("foxglove.SceneEntityDeletion", {
    "timestamp": _TIME, "type": {"title": "foxglove.SceneEntityDeletionType", "oneOf": [
        {"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}]}, "id": _STR})

_SCHEMAS: Final[dict[str, dict[str, Any]]] = {
    POSE_IN_FRAME: _obj(POSE_IN_FRAME, {"timestamp": _TIME, "frame_id": _STR, "pose": _POSE}),
    SCENE_UPDATE: _obj(SCENE_UPDATE, {"deletions": _array(_DELETION),
                                      "entities": _array(_ENTITY)}),
    LOG: _obj(LOG, {
        "timestamp": _TIME,
        "level": {"title": "foxglove.LogLevel", "oneOf": [
            {"title": t, "const": i} for i, t in
            enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))]},
        "message": _STR, "name": _STR, "file": _STR, "line": {"type": "integer", "minimum": 0}}),
    FRAME_TRANSFORMS: _obj(FRAME_TRANSFORMS, {"transforms": _array(_obj("foxglove.FrameTransform", {
        "timestamp": _TIME, "parent_frame_id": _STR, "child_frame_id": _STR,
        "translation": _VEC3, "rotation": _QUAT}))}),
}
for _name, _schema in _SCHEMAS.items():
    _schema["$comment"] = (f"Subset of Foxglove's {_name} JSON Schema (foxglove/foxglove-sdk "
                           "schemas/jsonschema) covering the fields fovswarm writes")
_NULLABLE_NUM: Final = {"type": ["number", "null"]}
_SCHEMAS[LINK_MARGINS] = _obj(LINK_MARGINS, {
    "timestamp": _TIME, "agent": _STR,
    "links": _array(_obj("fovswarm.LinkMargin", {
        "label": _STR, "source": _STR, "target": _STR,
        "sector": {"type": "integer", "minimum": 0},
        "margin_m": _NUM,
        "margins_m": {"type": "array", "items": _NUM, "minItems": 4, "maxItems": 4},
        "inside_sector": _BOOL, "inside_approx": _BOOL, "in_collision": _BOOL,
        "energy": _NUM}))})
_SCHEMAS[LINK_MARGINS]["$comment"] = (
    "fovswarm: one AgentStatus's links; margin_m = the smallest of margins_m (m, > 0 inside "
    "s~); label '<agent>-><target>' names the link")
_SCHEMAS[AGENT_MODES] = _obj(AGENT_MODES, {
    "timestamp": _TIME,
    "agents": _array(_obj("fovswarm.AgentMode", {
        "agent": _STR, "mode": _STR, "hold_reason": _STR,
        "links_held": {"type": "integer", "minimum": 0},
        "links": {"type": "integer", "minimum": 0},
        "min_margin_m": _NULLABLE_NUM, "x_m": _NUM, "y_m": _NUM, "z_m": _NUM}))})
_SCHEMAS[AGENT_MODES]["$comment"] = (
    "fovswarm: each agent's latest mode (idle/track/hold/estop/unknown), its links held "
    "(inside s~) of its links, the smallest margin (m) and position (world ENU, m)")


def channel_schema(name: str) -> bytes:
    """JSON Schema (bytes) stored with a derived channel; ``name`` is a Foxglove schema name.

    Raises KeyError for a name this module does not write.
    """
    return _ENC.encode(_SCHEMAS[name])


# ---------------------------------------------------------------- geometry (sector frame)
def _quat_yaw(yaw_rad: float) -> dict[str, float]:
    half = 0.5 * yaw_rad
    return {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}


_IDENTITY: Final = {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _color(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def margin_color(margin_m: float, inside_approx: bool, scale_m: float) -> dict[str, float]:
    """Red (≤ 0 m or outside s̃) → yellow (scale/2) → green (≥ scale_m)."""
    if not inside_approx or not math.isfinite(margin_m) or margin_m <= 0.0:
        return _color(1.0, 0.0, 0.0)
    t = min(margin_m / scale_m, 1.0)
    if t < 0.5:
        return _color(1.0, 2.0 * t, 0.0)
    return _color(2.0 * (1.0 - t), 1.0, 0.0)


@dataclass(frozen=True)
class SectorShape:
    """One sector's drawing in its own frame (apex at 0, axis +x), metres.

    outline_m: (K, 2) apex + rim arc (closed by LINE_LOOP). arcs_m: the pieces of the four
    circles of s̃ that bound it, each (k_i, 2) (a LINE_STRIP).
    """

    mount_rad: float
    outline_m: np.ndarray
    arcs_m: tuple[np.ndarray, ...]


def sector_shape(mount_rad: float, beta_rad: float, radius_m: float,
                 offsets_m: np.ndarray, radii_m: np.ndarray, *, step_rad: float = math.radians(4)
                 ) -> SectorShape:
    """Outline of the true sector and the boundary arcs of s̃ (sector frame).

    offsets_m (4, 2) and radii_m (4,) are the virtual points (swarm.fov.VirtualPoints):
    row 0 the apex disk (keep inside), rows 1..3 the exclusion disks (keep outside). A point
    sampled on circle q is on the boundary of s̃ when it satisfies the other three
    constraints (1 mm tolerance); consecutive such samples make one arc.
    """
    n_rim = max(math.ceil(beta_rad / step_rad), 2)
    phi = np.linspace(-beta_rad / 2, beta_rad / 2, n_rim + 1)
    outline = np.vstack([[0.0, 0.0], radius_m * np.column_stack([np.cos(phi), np.sin(phi)])])
    arcs: list[np.ndarray] = []
    tol = 1e-3
    n = max(math.ceil(2 * math.pi / step_rad), 16)
    ang = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    for q in range(4):
        pts = offsets_m[q] + radii_m[q] * np.column_stack([np.cos(ang), np.sin(ang)])
        ok = np.ones(n, dtype=bool)
        for a in range(4):
            if a == q:
                continue
            d = np.linalg.norm(pts - offsets_m[a], axis=1)
            ok &= (d <= radii_m[a] + tol) if a == 0 else (d >= radii_m[a] - tol)
        if not ok.any():
            continue
        if ok.all():
            arcs.append(np.vstack([pts, pts[:1]]))
            continue
        start = int(np.argmin(ok))  # a rejected sample: runs never wrap past it
        order = np.roll(np.arange(n), -start)
        run: list[int] = []
        for k in [*order, order[0]]:
            if ok[k]:
                run.append(int(k))
            elif run:
                if len(run) >= 2:
                    arcs.append(pts[run])
                run = []
        if len(run) >= 2:
            arcs.append(pts[run])
    return SectorShape(mount_rad, outline, tuple(arcs))


def _points3(xy_m: np.ndarray, z_m: float) -> list[dict[str, float]]:
    # rounded in numpy: at 16 UAVs the scenes' outline points were a third of the
    # recorder's Python time when rounded one float at a time
    return [{"x": x, "y": y, "z": z_m} for x, y in np.round(xy_m, 3).tolist()]


def _to_world(local_m: np.ndarray, pos_m: np.ndarray, theta_rad: float) -> np.ndarray:
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    rot = np.array([[c, -s], [s, c]])
    return local_m @ rot.T + pos_m


def _line(kind: int, points: list[dict[str, float]], color: dict[str, float],
          thickness: float) -> dict[str, Any]:
    return {"type": kind, "pose": _IDENTITY, "thickness": thickness, "scale_invariant": False,
            "points": points, "color": color, "colors": [], "indices": []}


# ---------------------------------------------------------------- the deriver
#: One derived message: (topic, Foxglove schema name, log_time_ns, JSON bytes).
Derived = tuple[str, str, int, bytes]


@dataclass
class _AgentView:
    pos_m: np.ndarray | None = None
    z_m: float = 0.0
    yaw_rad: float = 0.0
    mode: str = ""
    hold_reason: str = ""
    links: tuple[Any, ...] = ()


class FoxgloveDeriver:
    """Turns decoded swarm messages into Foxglove messages (stateful: latest pose/status).

    scenario: a ``swarm.config.Scenario`` (sector geometry, yaw, radii) or None.
    scene_period_ns: least log-time interval between two SceneUpdates.
    near_boundary_m: a link whose smallest margin drops below this logs a warning.
    margin_scale_m: margin at which a link's colour is fully green.
    """

    def __init__(self, scenario: Scenario | None = None, *, scene_period_ns: int = 200_000_000,
                 near_boundary_m: float = 0.25, margin_scale_m: float = 1.0) -> None:
        self._period = int(scene_period_ns)
        self._near = float(near_boundary_m)
        self._scale = float(margin_scale_m)
        self._agents: dict[str, _AgentView] = {}
        self._shapes: dict[str, list[SectorShape]] = {}
        self._last_scene_ns: int | None = None
        self._near_state: dict[tuple[str, str], str] = {}
        self._coll_state: dict[tuple[str, str], bool] = {}
        self._r_h_m = 0.6
        self._z_default = 0.0
        if scenario is not None:
            self._r_h_m = float(scenario.collision.r_h_m)
            self._z_default = float(scenario.altitude_m)
            geoms = scenario.sector_geoms()
            for agent, sectors in zip(scenario.agents, geoms, strict=True):
                self._shapes[agent.id] = [
                    sector_shape(sc.mount_rad, sc.beta_rad, sc.radius_m,
                                 np.asarray(g.vp.offsets_m), np.asarray(g.vp.radii_m))
                    for sc, g in zip(agent.sectors, sectors, strict=True)
                ]
                self._agents[agent.id] = _AgentView(yaw_rad=float(agent.yaw_rad),
                                                    z_m=self._z_default)

    def _view(self, agent: str) -> _AgentView:
        view = self._agents.get(agent)
        if view is None:
            view = self._agents[agent] = _AgentView(z_m=self._z_default)
        return view

    def on_message(self, kind: str, msg: Any, log_time_ns: int) -> list[Derived]:
        """Derived messages for one decoded message of ``kind`` (uwb/pose/cmd/status/...)."""
        out: list[Derived] = []
        if kind == "pose" and isinstance(msg, Pose):
            view = self._view(msg.agent)
            view.pos_m = np.array(msg.pos_m[:2], dtype=np.float64)
            view.z_m = float(msg.pos_m[2])
            body = {"timestamp": stamp(msg.t_ns), "frame_id": FRAME_ID, "pose": {
                "position": {"x": msg.pos_m[0], "y": msg.pos_m[1], "z": msg.pos_m[2]},
                "orientation": _quat_yaw(view.yaw_rad)}}
            out.append((pose_topic(msg.agent), POSE_IN_FRAME, log_time_ns, _ENC.encode(body)))
        elif kind == "status" and isinstance(msg, AgentStatus):
            out.extend(self._status_events(msg, log_time_ns))
            out.append(self.link_margins(msg, log_time_ns))
        elif kind == "cmd" and isinstance(msg, VelocityCmd):
            pass  # modes and reasons come from status (one event per transition)
        else:
            return out
        if self._last_scene_ns is None or log_time_ns - self._last_scene_ns >= self._period:
            scene = self.scene(log_time_ns)
            if scene is not None:
                self._last_scene_ns = log_time_ns
                out.append(scene)
                out.append(self.transforms(log_time_ns))
                out.append(self.agent_modes(log_time_ns))
        return out

    def link_margins(self, st: AgentStatus, log_time_ns: int) -> Derived:
        """The ``fovswarm.LinkMargins`` of one status on /fovswarm/links (margins in m)."""
        links = [{"label": f"{st.agent}->{ln.target}", "source": st.agent, "target": ln.target,
                  "sector": ln.sector, "margin_m": min(ln.margins_m),
                  "margins_m": list(ln.margins_m), "inside_sector": ln.inside_sector,
                  "inside_approx": ln.inside_approx, "in_collision": ln.in_collision,
                  "energy": ln.energy} for ln in st.links]
        body = {"timestamp": stamp(st.t_ns), "agent": st.agent, "links": links}
        return (LINKS_TOPIC, LINK_MARGINS, log_time_ns, _ENC.encode(body))

    def transforms(self, log_time_ns: int) -> Derived:
        """``foxglove.FrameTransforms`` world → <agent> for every agent with a pose (/tf)."""
        ts = stamp(log_time_ns)
        tfs = [{"timestamp": ts, "parent_frame_id": FRAME_ID, "child_frame_id": agent,
                "translation": {"x": float(v.pos_m[0]), "y": float(v.pos_m[1]), "z": v.z_m},
                "rotation": _quat_yaw(v.yaw_rad)}
               for agent, v in self._agents.items() if v.pos_m is not None]
        return (TF_TOPIC, FRAME_TRANSFORMS, log_time_ns, _ENC.encode({"transforms": tfs}))

    def agent_modes(self, log_time_ns: int) -> Derived:
        """``fovswarm.AgentModes`` (one row per agent with a pose) on /fovswarm/agents."""
        rows = []
        for agent, v in self._agents.items():
            if v.pos_m is None:
                continue
            margins = [min(ln.margins_m) for ln in v.links]
            rows.append({"agent": agent, "mode": v.mode or "unknown",
                         "hold_reason": v.hold_reason,
                         "links_held": sum(1 for ln in v.links if ln.inside_approx),
                         "links": len(v.links),
                         "min_margin_m": min(margins) if margins else None,
                         "x_m": float(v.pos_m[0]), "y_m": float(v.pos_m[1]), "z_m": v.z_m})
        body = {"timestamp": stamp(log_time_ns), "agents": rows}
        return (AGENTS_TOPIC, AGENT_MODES, log_time_ns, _ENC.encode(body))

    def log(self, t_ns: int, level: int, message: str, name: str) -> Derived:
        """A foxglove.Log message on /foxglove/log."""
        body = {"timestamp": stamp(t_ns), "level": level, "message": message, "name": name,
                "file": "", "line": 0}
        return (LOG_TOPIC, LOG, t_ns, _ENC.encode(body))

    def _status_events(self, st: AgentStatus, log_time_ns: int) -> list[Derived]:
        view = self._view(st.agent)
        out: list[Derived] = []
        t = st.t_ns
        if st.mode != view.mode or (st.mode == "hold" and st.hold_reason != view.hold_reason):
            if st.mode == "hold":
                stale = "stale" in st.hold_reason.lower()
                what = "STALE data, HOLD" if stale else "HOLD"
                out.append(self.log(t, LEVEL_WARNING, f"{st.agent}: {what}: {st.hold_reason}",
                                    st.agent))
            elif st.mode == "estop":
                out.append(self.log(t, LEVEL_ERROR, f"{st.agent}: EMERGENCY STOP", st.agent))
            elif st.mode == "track" and view.mode in ("hold", "estop", "idle"):
                out.append(self.log(t, LEVEL_INFO, f"{st.agent}: tracking", st.agent))
        view.mode, view.hold_reason = st.mode, st.hold_reason
        view.yaw_rad = float(st.yaw_rad)
        view.links = st.links
        for link in st.links:
            key = (st.agent, link.target)
            m = min(link.margins_m)
            state = "out" if not link.inside_approx else ("near" if m < self._near else "ok")
            prev = self._near_state.get(key, "ok")
            if state != prev:
                if state == "out":
                    out.append(self.log(t, LEVEL_ERROR, f"link {st.agent}->{link.target} left "
                                        f"s~ (margin {m:.3f} m)", st.agent))
                elif state == "near":
                    out.append(self.log(t, LEVEL_WARNING, f"link {st.agent}->{link.target} near "
                                        f"its boundary (margin {m:.3f} m)", st.agent))
                else:
                    out.append(self.log(t, LEVEL_INFO, f"link {st.agent}->{link.target} clear "
                                        f"(margin {m:.3f} m)", st.agent))
                self._near_state[key] = state
            if link.in_collision != self._coll_state.get(key, False):
                if link.in_collision:
                    out.append(self.log(t, LEVEL_WARNING, f"{st.agent} and {link.target} "
                                        "inside the collision radius", st.agent))
                self._coll_state[key] = link.in_collision
        return out

    def scene(self, log_time_ns: int) -> Derived | None:
        """The SceneUpdate for the latest poses/statuses (None before any pose)."""
        ts = stamp(log_time_ns)
        entities: list[dict[str, Any]] = []
        zero = {"sec": 0, "nsec": 0}
        for agent, view in self._agents.items():
            if view.pos_m is None:
                continue
            z = view.z_m
            pos3 = {"x": float(view.pos_m[0]), "y": float(view.pos_m[1]), "z": z}
            lines: list[dict[str, Any]] = []
            used = {link.sector for link in view.links}
            for k, shape in enumerate(self._shapes.get(agent, [])):
                theta = view.yaw_rad + shape.mount_rad
                outline = _to_world(shape.outline_m, view.pos_m, theta)
                lines.append(_line(1, _points3(outline, z), _color(0.6, 0.6, 0.6, 0.6), 0.03))
                if k in used:
                    for arc in shape.arcs_m:
                        pts = _points3(_to_world(arc, view.pos_m, theta), z)
                        lines.append(_line(0, pts, _color(0.2, 0.6, 1.0, 0.9), 0.05))
            hold = view.mode in ("hold", "estop")
            body_color = _color(1.0, 0.5, 0.0) if hold else _color(0.1, 0.3, 0.9)
            entities.append({
                "timestamp": ts, "frame_id": FRAME_ID, "id": agent, "lifetime": zero,
                "frame_locked": False,
                "metadata": [{"key": "mode", "value": view.mode or "unknown"}],
                "arrows": [], "cubes": [],
                "spheres": [{"pose": {"position": pos3, "orientation": _quat_yaw(view.yaw_rad)},
                             "size": {"x": 0.5, "y": 0.5, "z": 0.2}, "color": body_color}],
                "cylinders": [{"pose": {"position": pos3, "orientation": _IDENTITY["orientation"]},
                               "size": {"x": 2 * self._r_h_m, "y": 2 * self._r_h_m, "z": 0.02},
                               "bottom_scale": 1.0, "top_scale": 1.0,
                               "color": _color(1.0, 0.2, 0.2, 0.25)}],
                "lines": lines, "triangles": [],
                "texts": [{"pose": {"position": {**pos3, "z": z + 0.6},
                                    "orientation": _IDENTITY["orientation"]},
                           "billboard": True, "font_size": 14.0, "scale_invariant": True,
                           "color": _color(1.0, 1.0, 1.0), "text": agent}],
                "models": [],
            })
        if not entities:
            return None
        link_lines: list[dict[str, Any]] = []
        for view in self._agents.values():
            if view.pos_m is None:
                continue
            for link in view.links:
                target = self._agents.get(link.target)
                if target is None or target.pos_m is None:
                    continue
                color = margin_color(min(link.margins_m), link.inside_approx, self._scale)
                pts = [{"x": float(view.pos_m[0]), "y": float(view.pos_m[1]), "z": view.z_m},
                       {"x": float(target.pos_m[0]), "y": float(target.pos_m[1]), "z": target.z_m}]
                link_lines.append(_line(2, pts, color, 0.08))
        entities.append({
            "timestamp": ts, "frame_id": FRAME_ID, "id": "links", "lifetime": zero,
            "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": [],
            "cylinders": [], "lines": link_lines, "triangles": [], "texts": [], "models": [],
        })
        body = {"deletions": [], "entities": entities}
        return (SCENE_TOPIC, SCENE_UPDATE, log_time_ns, _ENC.encode(body))
