"""Opt-in: `swarm vehicles` responds to velocity setpoints as ArduCopter SITL does.

Skipped unless SWARM_SITL_ARDUCOPTER names the ``arducopter`` SITL binary
(``SWARM_SITL_DEFAULTS`` may name its defaults file, ``copter.parm``). One SITL instance
(instance 23: TCP 5990, away from the 0-19 others run) and one ``swarm vehicles``
process (the ``paper`` scenario with ``[vehicle] model = "arducopter"`` and its calibrated
defaults, real MAVLink over loopback UDP)
each take off to 5 m in GUIDED and fly the same 40 s setpoint sequence
(:func:`_vel_response.sequence_check`: steps of 1 and 3 m/s east, a +1 → −1 m/s reversal
north, a 4 s sinusoid), at 50 Hz, through the same code (:func:`_vel_response.fly`).
The simulated vehicles fly while SITL boots (~45 s), so the test takes about 2 minutes.

Tolerance: each step's 50 % rise time within 0.1 s of SITL's and 90 % within 0.25 s,
RMS velocity difference ≤ 0.05 m/s, the sinusoid's phase within 8° and gain within
0.08 (the dataset test's, tests/unit/test_vehicle_model.py, widened for two live flights:
SITL's own rise times vary by ~0.03 s from flight to flight). Both vehicles must have kept
their 50 Hz telemetry (a starved process would measure the machine, not the model). Both
responses are written to the test's directory (sitl.csv, sim.csv) for a look afterwards.
"""

from __future__ import annotations

import math
import os
import shutil
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

BIN = os.environ.get("SWARM_SITL_ARDUCOPTER", "")
pytestmark = [
    pytest.mark.sitl, pytest.mark.integration, pytest.mark.slow,
    pytest.mark.skipif(not BIN or (not shutil.which(BIN) and not Path(BIN).is_file()),
                       reason="set SWARM_SITL_ARDUCOPTER to an ArduCopter SITL binary"),
    pytest.mark.timeout(240),
]

T50_TOL_S = 0.1
T90_TOL_S = 0.25
RMS_TOL_MPS = 0.05
PHASE_TOL_RAD = math.radians(8.0)
GAIN_TOL = 0.08
INSTANCE = 23


def test_swarm_vehicles_respond_like_arducopter_sitl(tmp_path: Path) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))
    import _vel_response as vr
    from _mavproc import Proc, procs

    from agents.launch.plan import free_udp_base

    seq = vr.sequence_check()
    sim_out: dict[str, object] = {}

    def fly_sim(url: str) -> None:
        try:
            sim_out["rec"] = vr.fly(url, seq, boot_timeout_s=30.0, log=lambda s: None)
        except BaseException as err:  # reported by the main thread
            sim_out["err"] = err

    from swarm.config import VehicleConfig, dump_scenario, load_scenario

    paper = load_scenario("paper")
    scenario = tmp_path / "paper-arducopter.toml"
    scenario.write_text(dump_scenario(name="paper", agents=paper.agents, edges=paper.edges,
                                      base=paper.with_changes(vehicle=VehicleConfig())))
    with procs() as ps:
        base = free_udp_base(4)
        veh = Proc(tmp_path, "vehicles", "bridges.vehicle", "--scenario", str(scenario),
                   "--base-port", str(base), "--no-uwb", "--ekf-delay", "1")
        ps.append(veh)
        veh.wait_stdout(lambda line: '"vehicles"' in line, 30)
        sim_thread = threading.Thread(target=fly_sim, args=(f"udpout:127.0.0.1:{base}",),
                                      daemon=True)
        sim_thread.start()  # the simulated copter flies while SITL boots
        with vr.sitl(BIN, instance=INSTANCE, workdir=tmp_path / "sitl",
                     defaults=_defaults()) as url:
            rec_sitl = vr.fly(url, seq, boot_timeout_s=120.0, log=lambda s: None)
        sim_thread.join(timeout=90)
        assert not sim_thread.is_alive(), "the simulated flight did not end"
    if "err" in sim_out:
        raise AssertionError(f"simulated flight failed: {sim_out['err']!r}")
    rec_sim = sim_out["rec"]
    vr.write_csv(rec_sitl, seq, tmp_path / "sitl.csv", source="ArduCopter SITL")
    vr.write_csv(rec_sim, seq, tmp_path / "sim.csv", source="swarm vehicles")  # type: ignore
    sitl = vr.record_response(rec_sitl, seq)
    simr = vr.record_response(rec_sim, seq)  # type: ignore[arg-type]
    expected = vr.duration_s(seq) * vr.TELEMETRY_HZ
    for name, r in (("SITL", sitl), ("swarm vehicles", simr)):
        assert len(r.t_s) >= 0.9 * expected, f"{name}: {len(r.t_s)} of {expected:.0f} samples"

    # the two on one time base: the simulated response at SITL's sample times
    t = sitl.t_s[(sitl.t_s > 0.5) & (sitl.t_s < simr.t_s[-1])]
    v_sim = np.stack([np.interp(t, simr.t_s, simr.vel[:, k]) for k in range(3)], axis=1)
    v_sitl = np.stack([np.interp(t, sitl.t_s, sitl.vel[:, k]) for k in range(3)], axis=1)
    rms = float(np.sqrt(np.mean((v_sim - v_sitl) ** 2)))

    steps_sitl, steps_sim = vr.step_metrics(sitl), vr.step_metrics(simr)
    table = [f"{a.label()}: SITL t50 {a.t50_s:.2f} t90 {a.t90_s:.2f} / sim t50 {b.t50_s:.2f} "
             f"t90 {b.t90_s:.2f}" for a, b in zip(steps_sitl, steps_sim, strict=False)]
    report = "\n".join([f"RMS {rms:.3f} m/s", *table])
    assert [s.label() for s in steps_sitl] == [s.label() for s in steps_sim], report
    assert len(steps_sitl) >= 6, report
    for a, b in zip(steps_sitl, steps_sim, strict=True):
        assert abs(a.t50_s - b.t50_s) <= T50_TOL_S, report
        assert abs(a.t90_s - b.t90_s) <= T90_TOL_S, report
    assert rms <= RMS_TOL_MPS, report
    (fa,), (fb,) = vr.freq_metrics(sitl), vr.freq_metrics(simr)
    assert abs(fa.phase_rad - fb.phase_rad) <= PHASE_TOL_RAD, (fa, fb)
    assert abs(fa.gain - fb.gain) <= GAIN_TOL, (fa, fb)


def _defaults() -> str | None:
    """ArduPilot's copter.parm beside the binary, or SWARM_SITL_DEFAULTS: without the
    autotest defaults the SITL refuses to arm ("Check frame class and type")."""
    from bridges.sitl import resolve_defaults

    found = resolve_defaults(Path(BIN), os.environ.get("SWARM_SITL_DEFAULTS"))
    return None if found is None else str(found)
