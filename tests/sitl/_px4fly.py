"""One PX4 SIH copter flown through a velocity setpoint sequence, straight over MAVLink
(no swarm processes): the PX4 profile's identification and its comparison test.

``python tests/sitl/_px4fly.py DIR OUT.json [NAME=VALUE ...]`` flies :data:`SEQUENCE` on
one PX4 from DIR (extra parameters set at boot) and writes the response.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

#: (duration s, east m/s at the start, east m/s at the end): steps and a ramp, 0.5-2 m/s,
#: each followed by a stop (the paper's leader peaks at 1 m/s, followers up to ~2)
SEQUENCE: tuple[tuple[float, float, float], ...] = (
    (2.0, 0.0, 0.0), (4.0, 0.5, 0.5), (4.0, 0.0, 0.0), (5.0, 1.0, 1.0), (4.0, 0.0, 0.0),
    (5.0, 2.0, 2.0), (5.0, 0.0, 0.0), (4.0, 0.0, 1.5), (3.0, 1.5, 1.5), (4.0, 0.0, 0.0),
)
RATE_HZ = 50.0


def command_at(t_s: float) -> float:
    """East velocity setpoint (m/s) of :data:`SEQUENCE` at ``t_s`` s after its start."""
    t0 = 0.0
    for dur, a, b in SEQUENCE:
        if t_s < t0 + dur:
            return a + (b - a) * (t_s - t0) / dur
        t0 += dur
    return 0.0


def sequence_s() -> float:
    return sum(d for d, _, _ in SEQUENCE)


def fly(px4_dir: Path, work: Path, *, instance: int, params: dict[str, float] | None = None,
        timeout_s: float = 150.0) -> dict[str, Any]:
    """Boot one PX4 in ``work``, take off to 5 m in OFFBOARD, fly the sequence east.

    Returns {"t_s": [...], "cmd_mps": [...], "vel_mps": [...]} (east, from
    LOCAL_POSITION_NED at 50 Hz; t from the sequence's start) and the boot timings.
    The PX4 process is stopped on the way out, whatever happens."""
    from pymavlink import mavutil

    from agents.launch.supervisor import on_cpus
    from bridges import px4_sih
    from bridges._mav import PX4_MODES, TYPE_MASK_VEL_YAW

    spec = px4_sih.Px4Spec(agent="ident", index=0, instance=instance,
                           home=(37.2296, -80.4139, 600.0), workdir=work, px4_dir=px4_dir,
                           params=tuple({**px4_sih.PARAMS, **(params or {})}.items()),
                           rate_hz=25.0)
    spec.prepare()
    log = open(work / "px4.log", "wb")  # noqa: SIM115 - closed below
    # on one CPU, as swarm up runs PX4 (bridges.px4_sih.Px4Sih.pin_to_one_cpu)
    argv = on_cpus(spec.argv(), (min(os.sched_getaffinity(0)),))
    proc = subprocess.Popen(argv, cwd=work, env=spec.env(), stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    conn = mavutil.mavlink_connection(spec.bridge_url, source_system=245,
                                      source_component=191)
    t_boot = time.monotonic()
    deadline = t_boot + timeout_s
    out: dict[str, Any] = {"t_s": [], "cmd_mps": [], "vel_mps": [], "params": params or {}}
    try:
        hb = conn.wait_heartbeat(timeout=30)
        assert hb is not None, "no PX4 heartbeat"
        sysid = conn.target_system
        for msg_id in (32, 1):  # LOCAL_POSITION_NED 50 Hz, SYS_STATUS 2 Hz
            conn.mav.command_long_send(sysid, 1, 511, 0, msg_id,
                                       2e4 if msg_id == 32 else 5e5, 0, 0, 0, 0, 0)
        state = {"vel": (0.0, 0.0, 0.0), "pos": None, "prearm": False}

        def pump() -> None:
            while True:
                m = conn.recv_msg()
                if m is None:
                    return
                if m.get_type() == "LOCAL_POSITION_NED":
                    state["vel"] = (m.vy, m.vx, -m.vz)
                    state["pos"] = (m.y, m.x, -m.z)
                elif m.get_type() == "SYS_STATUS":
                    state["prearm"] = bool(m.onboard_control_sensors_health & 0x10000000)

        def send(ve: float, vn: float, vu: float) -> None:
            conn.mav.set_position_target_local_ned_send(
                0, sysid, 1, 1, TYPE_MASK_VEL_YAW, 0, 0, 0, vn, ve, -vu, 0, 0, 0,
                1.5707963, 0)

        while not state["prearm"]:
            assert time.monotonic() < deadline, "PX4 never ready for take-off"
            pump()
            time.sleep(0.02)
        out["ready_s"] = time.monotonic() - t_boot
        main, sub = PX4_MODES["OFFBOARD"]
        end = time.monotonic() + 1.5
        sent_mode = sent_arm = False
        while state["pos"] is None or state["pos"][2] < 4.9:
            assert time.monotonic() < deadline, "take-off not reached"
            pump()
            send(0.0, 0.0, 1.0 if sent_arm else 0.0)
            if time.monotonic() > end and not sent_mode:
                conn.mav.command_long_send(sysid, 1, 176, 0, 1, main, sub, 0, 0, 0, 0)
                sent_mode = True
            if sent_mode and not sent_arm and time.monotonic() > end + 0.5:
                conn.mav.command_long_send(sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
                sent_arm = True
            time.sleep(1.0 / RATE_HZ)
        settle = time.monotonic() + 3.0
        while time.monotonic() < settle:
            pump()
            send(0.0, 0.0, 0.0)
            time.sleep(1.0 / RATE_HZ)
        t0 = time.monotonic()
        while (t := time.monotonic() - t0) < sequence_s():
            pump()
            cmd = command_at(t)
            send(cmd, 0.0, 0.0)
            out["t_s"].append(round(t, 4))
            out["cmd_mps"].append(round(cmd, 4))
            out["vel_mps"].append(round(state["vel"][0], 4))
            time.sleep(1.0 / RATE_HZ)
        return out
    finally:
        conn.close()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
        log.close()


if __name__ == "__main__":
    px4_dir, dest = Path(sys.argv[1]), Path(sys.argv[2])
    extra = {k: float(v) for k, v in (a.split("=", 1) for a in sys.argv[3:])}
    work = dest.with_suffix("")
    work.mkdir(parents=True, exist_ok=True)
    result = fly(px4_dir, work, instance=int(os.environ.get("PX4_INSTANCE", "15")),
                 params=extra)
    dest.write_text(json.dumps(result))
    print(json.dumps({k: v for k, v in result.items() if not isinstance(v, list)}))
