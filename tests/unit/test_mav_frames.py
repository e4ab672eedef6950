"""Frames, geodesy, mode maps, type masks, signing keys and datagram parsing of bridges/_mav."""

from __future__ import annotations

import math
import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridges import _mav
from bridges._mav import (
    WGS84_A_M,
    WGS84_B_M,
    WGS84_E2,
    LinkCounters,
    SigningKeyError,
    copter_mode_name,
    ecef_to_geodetic,
    enable_signing,
    enu_to_geodetic,
    enu_to_ned,
    geodetic_to_ecef,
    geodetic_to_enu,
    load_signing_key,
    mavlink2,
    ned_to_enu,
    parse_datagram,
    px4_custom_mode,
    px4_mode_name,
    type_mask,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)

ORIGIN = (37.2296, -80.4139, 600.0)


# ------------------------------------------------------------------ ENU <-> NED
def test_enu_to_ned_axes() -> None:
    assert enu_to_ned((1.0, 0.0, 0.0)) == (0.0, 1.0, -0.0)  # east -> NED y
    assert enu_to_ned((0.0, 2.0, 0.0)) == (2.0, 0.0, -0.0)  # north -> NED x
    assert enu_to_ned((0.0, 0.0, 3.0)) == (0.0, 0.0, -3.0)  # up -> negative down
    assert ned_to_enu((2.0, 1.0, -3.0)) == (1.0, 2.0, 3.0)


@given(st.tuples(*[st.floats(-1e3, 1e3)] * 3))
def test_enu_ned_round_trip(v: tuple[float, float, float]) -> None:
    assert ned_to_enu(enu_to_ned(v)) == pytest.approx(v)


@pytest.mark.parametrize(
    ("yaw_enu_deg", "yaw_ned_deg"),
    [(0.0, 90.0), (90.0, 0.0), (180.0, -90.0), (-90.0, -180.0), (45.0, 45.0), (135.0, -45.0)],
)
def test_yaw_conversion(yaw_enu_deg: float, yaw_ned_deg: float) -> None:
    # ENU yaw 0 = facing east = NED heading 90 deg; ENU 90 (north) = NED 0
    got = math.degrees(yaw_enu_to_ned(math.radians(yaw_enu_deg)))
    assert got == pytest.approx(yaw_ned_deg, abs=1e-9)
    back = math.degrees(yaw_ned_to_enu(math.radians(yaw_ned_deg)))
    assert math.isclose(math.cos(math.radians(back)), math.cos(math.radians(yaw_enu_deg)),
                        abs_tol=1e-12)
    assert math.isclose(math.sin(math.radians(back)), math.sin(math.radians(yaw_enu_deg)),
                        abs_tol=1e-12)


# ------------------------------------------------------------------ geodesy
def test_ecef_closed_forms() -> None:
    assert geodetic_to_ecef(0.0, 0.0, 0.0) == pytest.approx((WGS84_A_M, 0.0, 0.0))
    assert geodetic_to_ecef(0.0, 90.0, 10.0) == pytest.approx((0.0, WGS84_A_M + 10.0, 0.0),
                                                               abs=1e-6)
    assert geodetic_to_ecef(90.0, 0.0, 0.0) == pytest.approx((0.0, 0.0, WGS84_B_M), abs=1e-6)
    assert ecef_to_geodetic(0.0, 0.0, WGS84_B_M + 5.0) == pytest.approx((90.0, 0.0, 5.0))


@given(st.floats(-89.9, 89.9), st.floats(-180.0, 180.0), st.floats(-500.0, 10000.0))
def test_ecef_round_trip(lat: float, lon: float, alt: float) -> None:
    got = ecef_to_geodetic(*geodetic_to_ecef(lat, lon, alt))
    assert got[0] == pytest.approx(lat, abs=1e-9)
    assert math.cos(math.radians(got[1] - lon)) == pytest.approx(1.0, abs=1e-15)
    assert got[2] == pytest.approx(alt, abs=1e-4)


def test_enu_small_offsets_match_radii_of_curvature() -> None:
    lat0, lon0, alt0 = ORIGIN
    phi = math.radians(lat0)
    m_m = WGS84_A_M * (1 - WGS84_E2) / (1 - WGS84_E2 * math.sin(phi) ** 2) ** 1.5  # meridian
    n_m = WGS84_A_M / math.sqrt(1 - WGS84_E2 * math.sin(phi) ** 2)  # prime vertical
    d = 1e-5  # deg: ~1.1 m, where the tangent plane is exact to < 1e-6 m
    e, n, _u = geodetic_to_enu(lat0 + d, lon0, alt0, ORIGIN)
    assert n == pytest.approx((m_m + alt0) * math.radians(d), rel=1e-6)
    assert e == pytest.approx(0.0, abs=1e-9)
    e, n, _u = geodetic_to_enu(lat0, lon0 + d, alt0, ORIGIN)
    assert e == pytest.approx((n_m + alt0) * math.cos(phi) * math.radians(d), rel=1e-6)
    assert geodetic_to_enu(lat0, lon0, alt0 + 12.5, ORIGIN) == pytest.approx((0, 0, 12.5),
                                                                              abs=1e-9)


def test_enu_curvature_drop() -> None:
    # 1 km east on the ellipsoid surface lies below the tangent plane by ~d^2 / (2 N)
    lat0, lon0, _ = ORIGIN
    phi = math.radians(lat0)
    n_m = WGS84_A_M / math.sqrt(1 - WGS84_E2 * math.sin(phi) ** 2)
    dlon = math.degrees(1000.0 / (n_m * math.cos(phi)))
    e, _n, u = geodetic_to_enu(lat0, lon0 + dlon, 0.0, (lat0, lon0, 0.0))
    assert e == pytest.approx(1000.0, abs=0.01)
    assert u == pytest.approx(-(1000.0**2) / (2 * n_m), rel=0.01)


@settings(max_examples=50)
@given(st.floats(-5000, 5000), st.floats(-5000, 5000), st.floats(-100, 1000))
def test_enu_geodetic_round_trip(e: float, n: float, u: float) -> None:
    lat, lon, alt = enu_to_geodetic((e, n, u), ORIGIN)
    assert geodetic_to_enu(lat, lon, alt, ORIGIN) == pytest.approx((e, n, u), abs=1e-6)


def test_bad_latitude_is_named() -> None:
    with pytest.raises(ValueError, match="latitude 91"):
        geodetic_to_enu(91.0, 0.0, 0.0, ORIGIN)
    with pytest.raises(ValueError, match="longitude"):
        geodetic_to_ecef(0.0, 200.0, 0.0)


# ------------------------------------------------------------------ modes and masks
def test_copter_modes() -> None:
    assert [copter_mode_name(n) for n in (0, 4, 5, 6, 9)] == [
        "STABILIZE", "GUIDED", "LOITER", "RTL", "LAND"]
    assert copter_mode_name(99) == "MODE(99)"


def test_px4_modes() -> None:
    assert px4_custom_mode(6) == 6 << 16 == 0x60000
    assert px4_mode_name(px4_custom_mode(6)) == "OFFBOARD"
    assert px4_mode_name(px4_custom_mode(3)) == "POSCTL"
    assert px4_custom_mode(4, 3) == (4 << 16) | (3 << 24)
    assert px4_mode_name(px4_custom_mode(4, 3)) == "AUTO.LOITER"
    assert px4_mode_name(px4_custom_mode(4, 6)) == "AUTO.LAND"
    assert px4_mode_name(px4_custom_mode(4, 2)) == "AUTO.TAKEOFF"
    assert px4_mode_name(px4_custom_mode(6) | (9 << 24)) == "OFFBOARD"  # sub ignored
    with pytest.raises(ValueError, match="main=300"):
        px4_custom_mode(300)


def test_type_masks() -> None:
    assert _mav.TYPE_MASK_VEL_YAW == 0x09C7
    assert _mav.TYPE_MASK_VEL == 0x0DC7
    assert type_mask(use=("vx", "vy", "vz", "yaw_rate")) == 0x05C7
    assert _mav.mask_uses(0x09C7, "yaw") and not _mav.mask_uses(0x0DC7, "yaw")
    assert all(_mav.mask_uses(0x0DC7, f) for f in ("vx", "vy", "vz"))
    assert not any(_mav.mask_uses(0x09C7, f) for f in ("x", "y", "z", "afx", "yaw_rate"))
    with pytest.raises(ValueError, match="speed"):
        type_mask(use=("speed",))


def test_ekf_ready_flags() -> None:
    ok = mavlink2.EKF_ATTITUDE | mavlink2.EKF_VELOCITY_HORIZ | mavlink2.EKF_POS_HORIZ_ABS
    assert _mav.ekf_ready(ok)
    assert not _mav.ekf_ready(ok & ~mavlink2.EKF_POS_HORIZ_ABS)
    assert not _mav.ekf_ready(ok | mavlink2.EKF_CONST_POS_MODE)


# ------------------------------------------------------------------ signing and parsing
def test_signing_key_file(tmp_path) -> None:
    raw = os.urandom(32)
    (tmp_path / "k.bin").write_bytes(raw)
    assert load_signing_key(tmp_path / "k.bin") == raw
    (tmp_path / "k.hex").write_text(raw.hex() + "\n")
    assert load_signing_key(tmp_path / "k.hex") == raw
    (tmp_path / "short").write_bytes(b"x" * 31)
    with pytest.raises(SigningKeyError, match=r"short.*expected 32 raw bytes.*got 31 bytes"):
        load_signing_key(tmp_path / "short")
    with pytest.raises(SigningKeyError, match="cannot read"):
        load_signing_key(tmp_path / "missing")


class _Sink:
    def __init__(self) -> None:
        self.packets: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.packets.append(bytes(buf))


def _endpoint(key: bytes | None, sysid: int = 1) -> tuple[object, _Sink]:
    sink = _Sink()
    mav = mavlink2.MAVLink(sink, sysid, 1)
    if key is not None:
        enable_signing(mav, key)
    return mav, sink


def test_parse_datagram_signing_and_garbage() -> None:
    key = os.urandom(32)
    tx, sink = _endpoint(key)
    rx, _ = _endpoint(key, sysid=255)
    tx.heartbeat_send(2, 3, 0, 0, 0)
    c = LinkCounters()
    assert [m.get_type() for m in parse_datagram(rx, sink.packets[-1], c)] == ["HEARTBEAT"]
    # replay of the same signed packet: its timestamp is not newer -> rejected
    assert parse_datagram(rx, sink.packets[-1], c) == []
    assert c.rejected_signing == 1
    wrong, wsink = _endpoint(os.urandom(32))
    wrong.heartbeat_send(2, 3, 0, 0, 0)
    unsigned, usink = _endpoint(None)
    unsigned.heartbeat_send(2, 3, 0, 0, 0)
    assert parse_datagram(rx, wsink.packets[-1], c) == []
    assert parse_datagram(rx, usink.packets[-1], c) == []
    assert c.rejected_signing == 3
    assert parse_datagram(rx, b"\xfd\x09" + os.urandom(30), c) == []
    assert parse_datagram(rx, b"", c) == []
    assert c.malformed >= 1 and c.received == 1


def test_sequence_gaps_count_lost() -> None:
    tx, sink = _endpoint(None)
    rx, _ = _endpoint(None, sysid=255)
    for _ in range(10):
        tx.heartbeat_send(2, 3, 0, 0, 0)
    c = LinkCounters()
    for i in (0, 1, 5, 9):  # 3 + 3 missing
        parse_datagram(rx, sink.packets[i], c)
    assert (c.received, c.lost) == (4, 6)
