"""Shared MAVLink helpers of the bridge and the simulated vehicles (private).

Frames. The swarm works in a local ENU frame (x east, y north, z up; yaw counter-clockwise
from east). MAVLink's local frame is NED (x north, y east, z down; yaw clockwise from
north). The map is its own inverse on vectors::

    (n, e, d) = (y_enu, x_enu, -z_enu)        (x, y, z)_enu = (e, n, -d)
    yaw_ned = pi/2 - yaw_enu                  yaw_enu = pi/2 - yaw_ned

Geodesy. WGS-84 geodetic <-> ECEF <-> local ENU at a geodetic origin (exact, no flat-earth
approximation), used to place GLOBAL_POSITION_INT in the scenario's ENU frame.

Only this module, :mod:`bridges.mavlink` and :mod:`bridges.vehicle` import pymavlink.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

# mavutil picks MAVLink 1 or 2 from this variable when it is first imported; signing
# needs MAVLink 2, so set it before any pymavlink import of ours.
os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarm.errors import SwarmError

__all__ = [
    "COPTER_MODES",
    "EKF_READY_FLAGS",
    "PX4_MODES",
    "TYPE_MASK_VEL",
    "TYPE_MASK_VEL_YAW",
    "LinkCounters",
    "SigningKeyError",
    "cmd_name",
    "copter_mode_name",
    "ecef_to_geodetic",
    "enu_to_geodetic",
    "enu_to_ned",
    "geodetic_to_ecef",
    "geodetic_to_enu",
    "load_signing_key",
    "mavlink2",
    "ned_to_enu",
    "px4_custom_mode",
    "px4_mode_name",
    "result_name",
    "type_mask",
    "wrap_pi",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
]

# ---------------------------------------------------------------- modes
#: ArduCopter custom modes (HEARTBEAT.custom_mode), the ones we use or report.
COPTER_MODES: Final[dict[str, int]] = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "CIRCLE": 7,
    "LAND": 9,
    "POSHOLD": 16,
    "BRAKE": 17,
}
_COPTER_BY_NUMBER: Final[dict[int, str]] = {v: k for k, v in COPTER_MODES.items()}

#: PX4 modes as (main mode, sub mode). custom_mode = main << 16 | sub << 24
#: (px4_custom_mode union: 16 reserved bits, main_mode byte, sub_mode byte).
PX4_MODES: Final[dict[str, tuple[int, int]]] = {
    "MANUAL": (1, 0),
    "ALTCTL": (2, 0),
    "POSCTL": (3, 0),
    "AUTO.READY": (4, 1),
    "AUTO.TAKEOFF": (4, 2),
    "AUTO.LOITER": (4, 3),
    "AUTO.MISSION": (4, 4),
    "AUTO.RTL": (4, 5),
    "AUTO.LAND": (4, 6),
    "ACRO": (5, 0),
    "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0),
}
_PX4_BY_PAIR: Final[dict[tuple[int, int], str]] = {v: k for k, v in PX4_MODES.items()}
PX4_MAIN_AUTO: Final[int] = 4
PX4_MAIN_OFFBOARD: Final[int] = 6


def copter_mode_name(custom_mode: int) -> str:
    """ArduCopter mode name of a HEARTBEAT custom_mode (``MODE(<n>)`` when unknown)."""
    return _COPTER_BY_NUMBER.get(int(custom_mode), f"MODE({int(custom_mode)})")


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT.custom_mode of a PX4 (main, sub) mode: main in bits 16-23, sub in 24-31."""
    if not (0 <= main <= 255 and 0 <= sub <= 255):
        raise ValueError(f"PX4 mode out of range: main={main}, sub={sub} (each 0..255)")
    return (int(main) << 16) | (int(sub) << 24)


def px4_mode_name(custom_mode: int) -> str:
    """PX4 mode name of a HEARTBEAT custom_mode (``AUTO`` sub-modes as ``AUTO.<SUB>``)."""
    main = (int(custom_mode) >> 16) & 0xFF
    sub = (int(custom_mode) >> 24) & 0xFF
    if main != PX4_MAIN_AUTO:
        sub = 0  # only AUTO has sub modes; PX4 leaves garbage there for the others
    return _PX4_BY_PAIR.get((main, sub), f"PX4({main},{sub})")


# ---------------------------------------------------------------- type masks
_IGNORE_BITS: Final[dict[str, int]] = {
    "x": 1, "y": 2, "z": 4,          # position
    "vx": 8, "vy": 16, "vz": 32,     # velocity
    "afx": 64, "afy": 128, "afz": 256,  # acceleration
    "force": 512, "yaw": 1024, "yaw_rate": 2048,
}  # fmt: skip


def type_mask(*, use: Sequence[str]) -> int:
    """SET_POSITION_TARGET_*.type_mask that uses exactly the fields ``use``, ignores the rest.

    Field names: x y z vx vy vz afx afy afz yaw yaw_rate (``force`` is never set).
    ``type_mask(use=("vx","vy","vz","yaw")) == 0x09C7``.
    """
    unknown = set(use) - set(_IGNORE_BITS) - {"force"}
    if unknown:
        raise ValueError(f"unknown type_mask field(s): {sorted(unknown)}")
    mask = 0
    for name, bit in _IGNORE_BITS.items():
        if name != "force" and name not in use:
            mask |= bit
    return mask


#: Velocity plus an absolute (held) yaw: ArduCopter then keeps the heading we send.
TYPE_MASK_VEL_YAW: Final[int] = type_mask(use=("vx", "vy", "vz", "yaw"))
#: Velocity only: ArduCopter then turns to face its direction of travel (WP_YAW_BEHAVIOR).
TYPE_MASK_VEL: Final[int] = type_mask(use=("vx", "vy", "vz"))


def mask_uses(mask: int, name: str) -> bool:
    """True when ``type_mask`` ``mask`` uses (does not ignore) field ``name``."""
    return not (int(mask) & _IGNORE_BITS[name])


# ---------------------------------------------------------------- EKF
#: EKF_STATUS_REPORT / ESTIMATOR_STATUS flags needed before GUIDED/arming: attitude,
#: horizontal velocity and an *absolute* horizontal position ("PreArm: Need Position
#: Estimate" until then). The flag values are the same in both messages.
EKF_READY_FLAGS: Final[int] = (
    mavlink2.EKF_ATTITUDE | mavlink2.EKF_VELOCITY_HORIZ | mavlink2.EKF_POS_HORIZ_ABS
)
EKF_BAD_FLAGS: Final[int] = mavlink2.EKF_CONST_POS_MODE | mavlink2.EKF_UNINITIALIZED


def ekf_ready(flags: int) -> bool:
    """True when EKF flags show an absolute horizontal position (see :data:`EKF_READY_FLAGS`)."""
    return (int(flags) & EKF_READY_FLAGS) == EKF_READY_FLAGS and not (int(flags) & EKF_BAD_FLAGS)


# ---------------------------------------------------------------- names
def result_name(result: int) -> str:
    """``MAV_RESULT_DENIED`` etc. for a COMMAND_ACK result."""
    entry = mavlink2.enums["MAV_RESULT"].get(int(result))
    return entry.name if entry is not None else f"MAV_RESULT({int(result)})"


def cmd_name(command: int) -> str:
    """``MAV_CMD_NAV_TAKEOFF`` etc. for a command id."""
    entry = mavlink2.enums["MAV_CMD"].get(int(command))
    return entry.name if entry is not None else f"MAV_CMD({int(command)})"


# ---------------------------------------------------------------- frames
def wrap_pi(angle_rad: float) -> float:
    """``angle_rad`` wrapped into [-pi, pi)."""
    return (float(angle_rad) + math.pi) % (2.0 * math.pi) - math.pi


def enu_to_ned(v: Sequence[float]) -> tuple[float, float, float]:
    """(3,) ENU vector -> (3,) NED vector: (n, e, d) = (y, x, -z)."""
    x, y, z = (float(c) for c in v)
    return (y, x, -z)


def ned_to_enu(v: Sequence[float]) -> tuple[float, float, float]:
    """(3,) NED vector -> (3,) ENU vector: (x, y, z) = (e, n, -d)."""
    n, e, d = (float(c) for c in v)
    return (e, n, -d)


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Heading CCW from east (ENU) -> heading CW from north (NED), wrapped to [-pi, pi)."""
    return wrap_pi(math.pi / 2.0 - float(yaw_enu_rad))


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """Heading CW from north (NED) -> heading CCW from east (ENU), wrapped to [-pi, pi)."""
    return wrap_pi(math.pi / 2.0 - float(yaw_ned_rad))


# ---------------------------------------------------------------- geodesy (WGS-84)
WGS84_A_M: Final[float] = 6378137.0
WGS84_F: Final[float] = 1.0 / 298.257223563
WGS84_E2: Final[float] = WGS84_F * (2.0 - WGS84_F)
WGS84_B_M: Final[float] = WGS84_A_M * (1.0 - WGS84_F)


def _check_latlon(lat_deg: float, lon_deg: float) -> None:
    if not (math.isfinite(lat_deg) and -90.0 <= lat_deg <= 90.0):
        raise ValueError(f"latitude {lat_deg!r} deg is outside [-90, 90]")
    if not (math.isfinite(lon_deg) and -180.0 <= lon_deg <= 180.0):
        raise ValueError(f"longitude {lon_deg!r} deg is outside [-180, 180]")


def geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    """WGS-84 geodetic (deg, deg, m above the ellipsoid) -> ECEF (m)."""
    _check_latlon(lat_deg, lon_deg)
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    s, c = math.sin(lat), math.cos(lat)
    n_m = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s * s)
    return (
        (n_m + alt_m) * c * math.cos(lon),
        (n_m + alt_m) * c * math.sin(lon),
        (n_m * (1.0 - WGS84_E2) + alt_m) * s,
    )


def ecef_to_geodetic(x_m: float, y_m: float, z_m: float) -> tuple[float, float, float]:
    """ECEF (m) -> WGS-84 geodetic (lat deg, lon deg, alt m). Bowring's iteration, < 1 mm."""
    lon = math.atan2(y_m, x_m)
    p = math.hypot(x_m, y_m)
    if p < 1e-9:  # on the polar axis
        lat = math.copysign(math.pi / 2.0, z_m)
        return (math.degrees(lat), math.degrees(lon), abs(z_m) - WGS84_B_M)
    lat = math.atan2(z_m, p * (1.0 - WGS84_E2))
    for _ in range(6):  # converges to ~1e-15 rad in 3 steps near the surface
        s = math.sin(lat)
        n_m = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s * s)
        alt = p / math.cos(lat) - n_m
        lat = math.atan2(z_m, p * (1.0 - WGS84_E2 * n_m / (n_m + alt)))
    s = math.sin(lat)
    n_m = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s * s)
    alt = p / math.cos(lat) - n_m
    return (math.degrees(lat), math.degrees(lon), alt)


def _enu_basis(lat_deg: float, lon_deg: float) -> tuple[tuple[float, ...], ...]:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    east = (-so, co, 0.0)
    north = (-sl * co, -sl * so, cl)
    up = (cl * co, cl * so, sl)
    return east, north, up


def geodetic_to_enu(
    lat_deg: float, lon_deg: float, alt_m: float, origin: tuple[float, float, float]
) -> tuple[float, float, float]:
    """Geodetic point -> (3,) ENU (m) at ``origin`` = (lat deg, lon deg, alt m), via ECEF.

    Raises ValueError for a latitude/longitude out of range (point or origin).
    """
    p = geodetic_to_ecef(lat_deg, lon_deg, alt_m)
    o = geodetic_to_ecef(*origin)
    d = (p[0] - o[0], p[1] - o[1], p[2] - o[2])
    east, north, up = _enu_basis(origin[0], origin[1])
    return (
        sum(a * b for a, b in zip(east, d, strict=True)),
        sum(a * b for a, b in zip(north, d, strict=True)),
        sum(a * b for a, b in zip(up, d, strict=True)),
    )


def enu_to_geodetic(
    pos_enu_m: Sequence[float], origin: tuple[float, float, float]
) -> tuple[float, float, float]:
    """(3,) ENU (m) at ``origin`` -> geodetic (lat deg, lon deg, alt m); inverse of
    :func:`geodetic_to_enu`."""
    e, n, u = (float(c) for c in pos_enu_m)
    east, north, up = _enu_basis(origin[0], origin[1])
    o = geodetic_to_ecef(*origin)
    x = o[0] + e * east[0] + n * north[0] + u * up[0]
    y = o[1] + e * east[1] + n * north[1] + u * up[1]
    z = o[2] + e * east[2] + n * north[2] + u * up[2]
    return ecef_to_geodetic(x, y, z)


# ---------------------------------------------------------------- signing
class SigningKeyError(SwarmError, ValueError):
    """A MAVLink 2 signing key file is missing, unreadable or not 32 bytes."""


SIGNING_KEY_BYTES: Final[int] = 32


def load_signing_key(path: str | Path) -> bytes:
    """Read a 32-byte MAVLink 2 signing key: 32 raw bytes, or 64 hex digits (whitespace ok).

    Raises:
        SigningKeyError: naming the file and what is wrong with it.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as err:
        raise SigningKeyError(f"signing key {p}: cannot read ({err.strerror or err})") from err
    if len(data) == SIGNING_KEY_BYTES:
        return data
    text = data.strip()
    if len(text) == 2 * SIGNING_KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise SigningKeyError(
        f"signing key {p}: expected {SIGNING_KEY_BYTES} raw bytes or "
        f"{2 * SIGNING_KEY_BYTES} hex digits, got {len(data)} bytes"
    )


def signing_timestamp_now() -> int:
    """MAVLink 2 signing timestamp: 10 us units since 2015-01-01 00:00 UTC."""
    import time

    return int((time.time() - 1420070400) * 100_000)


def enable_signing(mav: Any, key: bytes, *, link_id: int = 0) -> None:
    """Sign outgoing packets of ``mav`` (a pymavlink MAVLink object) and reject incoming
    packets that are unsigned or signed with another key (no allow_unsigned callback)."""
    if len(key) != SIGNING_KEY_BYTES:
        raise SigningKeyError(f"signing key: expected {SIGNING_KEY_BYTES} bytes, got {len(key)}")
    mav.signing.secret_key = bytes(key)
    mav.signing.sign_outgoing = True
    mav.signing.allow_unsigned_callback = None
    mav.signing.link_id = int(link_id) & 0xFF
    mav.signing.timestamp = signing_timestamp_now()


# ---------------------------------------------------------------- link counters
@dataclass
class LinkCounters:
    """Packets received / lost (sequence gaps per source), bad signatures, malformed input.

    ``note(msg)`` with each parsed pymavlink message (BAD_DATA included). A gap in a
    source's 8-bit sequence counts the skipped packets as lost (MAVLink's own measure).
    """

    received: int = 0
    lost: int = 0
    rejected_signing: int = 0
    malformed: int = 0
    _last_seq: dict[tuple[int, int], int] = field(default_factory=dict, repr=False)

    def note(self, msg: Any) -> bool:
        """Count ``msg``; True when it is a valid message to act on."""
        if msg.get_type() in ("BAD_DATA", "UNKNOWN") or msg.get_msgId() < 0:
            reason = str(getattr(msg, "reason", ""))
            if "signature" in reason.lower():
                self.rejected_signing += 1
            elif msg.get_type() == "BAD_DATA":
                self.malformed += 1
            else:
                return False  # a valid packet of a message we do not know: ignore silently
            return False
        self.received += 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        seq = msg.get_seq()
        last = self._last_seq.get(src)
        if last is not None:
            self.lost += (seq - last - 1) % 256
        self._last_seq[src] = seq
        return True


def parse_datagram(mav: Any, data: bytes, counters: LinkCounters) -> list[Any]:
    """Valid messages in one datagram; malformed bytes and bad signatures are counted.

    The parser state starts fresh for each datagram (a datagram is a whole number of
    packets), so garbage in one datagram cannot swallow the next; signing state (stream
    timestamps) is shared with ``mav``.
    """
    parser = mavlink2.MAVLink(None, mav.srcSystem, mav.srcComponent)
    parser.robust_parsing = True
    parser.signing = mav.signing
    try:
        msgs = parser.parse_buffer(data) or []
    except (mavlink2.MAVError, ValueError, IndexError, TypeError) as err:
        # robust parsing returns BAD_DATA for most damage; anything else is counted too
        counters.malformed += 1
        del err
        return []
    good = [m for m in msgs if counters.note(m)]
    if parser.buf_len() > 0:  # a truncated packet at the end of the datagram
        counters.malformed += 1
    return good
