"""The ArduCopter vehicle model against ArduCopter SITL's measured response.

tests/data/arducopter_vel_response.csv.gz is one identification flight of ArduCopter 4.7
SITL (copter.parm defaults, GUIDED at 5 m, velocity setpoints at 50 Hz with yaw held:
steps of 0.5-3 m/s east, north, up and down, reversals, ramps, the paper leader's
cosine and sinusoids of 2-6 s; provenance and the command that re-measures it in
tests/data/arducopter_vel_response.md). The ArduCopter model with its calibrated
defaults (``VehicleConfig()``, what ``[vehicle] model = "arducopter"`` gives), driven by
the setpoints at the times SITL got them, must reproduce it within the tolerance that
README "Vehicle model" states:

- RMS velocity error over the whole 290 s flight ≤ 0.03 m/s;
- every horizontal step: 10 % and 50 % rise times within 0.1 s and 0.06 s of SITL's,
  90 % within 0.25 s (and within 0.08 s for the median step);
- every sinusoid: phase within 5°, gain within 0.05.

The first-order model (τ = 0.3 s) the simulator used before fails the same checks: the
test tells the two apart.
"""

from __future__ import annotations

import math
from pathlib import Path

import _vel_response as vr
import numpy as np
import pytest

from swarm.config import VehicleConfig

DATA = Path(__file__).resolve().parents[1] / "data" / "arducopter_vel_response.csv.gz"

RMS_TOL_MPS = 0.03
T10_TOL_S = 0.1
T50_TOL_S = 0.06
T90_TOL_S = 0.25
T90_MEDIAN_TOL_S = 0.08
PHASE_TOL_RAD = math.radians(5.0)
GAIN_TOL = 0.05


@pytest.fixture(scope="module")
def sitl() -> vr.Response:
    return vr.load_csv(DATA)


def _misses(resp: vr.Response, model: VehicleConfig) -> list[str]:
    """What of the tolerance the model misses on resp (empty: it reproduces it)."""
    vel = vr.replay(model, resp, dt_s=0.02)
    out = []
    rms = vr.rms_error(resp, vel)
    if rms > RMS_TOL_MPS:
        out.append(f"RMS {rms:.3f} m/s")
    pairs = [(a, b) for a, b in zip(vr.step_metrics(resp), vr.step_metrics(resp, vel),
                                    strict=True) if a.axis < 2]
    for a, b in pairs:
        for name, tol, x, y in (("t10", T10_TOL_S, a.t10_s, b.t10_s),
                                ("t50", T50_TOL_S, a.t50_s, b.t50_s),
                                ("t90", T90_TOL_S, a.t90_s, b.t90_s)):
            if not abs(x - y) <= tol:
                out.append(f"{a.label()} at {a.t_change_s:.1f} s: {name} {y:.2f} s, SITL {x:.2f}")
    d90 = float(np.median([abs(a.t90_s - b.t90_s) for a, b in pairs]))
    if d90 > T90_MEDIAN_TOL_S:
        out.append(f"median t90 difference {d90:.3f} s")
    for a, b in zip(vr.freq_metrics(resp), vr.freq_metrics(resp, vel), strict=True):
        if abs(a.phase_rad - b.phase_rad) > PHASE_TOL_RAD or abs(a.gain - b.gain) > GAIN_TOL:
            out.append(f"{a.name}: gain {b.gain:.3f} phase {math.degrees(b.phase_rad):.1f}°, "
                       f"SITL {a.gain:.3f} {math.degrees(a.phase_rad):.1f}°")
    return out


def test_dataset_covers_the_identification(sitl: vr.Response) -> None:
    steps = vr.step_metrics(sitl)
    assert len(steps) >= 20 and {s.axis for s in steps} == {0, 1, 2}
    assert {abs(s.end_mps - s.start_mps) for s in steps} >= {0.5, 1.0, 2.0, 3.0, 4.0}
    omegas = sorted(round(f.omega_radps, 2) for f in vr.freq_metrics(sitl))
    assert omegas[0] < 0.25 and omegas[-1] > 3.0  # the leader's cosine up to 2 s periods
    # SITL's own figures the README quotes: a 1 m/s step reaches 50 % in ~0.6 s
    one = [s for s in steps if abs(s.end_mps - s.start_mps) == 1.0 and s.axis < 2]
    assert all(0.5 < s.t50_s < 0.7 for s in one)


def test_arducopter_model_reproduces_sitl(sitl: vr.Response) -> None:
    model = VehicleConfig()
    assert model.model == "arducopter"
    assert _misses(sitl, model) == []


def test_first_order_model_does_not(sitl: vr.Response) -> None:
    misses = _misses(sitl, VehicleConfig(model="first-order", tau_s=0.3, a_max_mps2=4.0))
    assert any(m.startswith("RMS") for m in misses)
    assert sum("t50" in m for m in misses) >= 10


def test_the_measures_on_known_signals() -> None:
    """The rise times and the gain/phase fit read signals whose answer is known."""
    t = np.arange(0.0, 40.0, 0.02)
    # a step to 2 m/s east at t = 1 s, answered by an exact first-order lag τ = 0.4 s
    sp = np.zeros((t.size, 3))
    sp[t >= 1.0, 0] = 2.0
    sp_t = np.where(t >= 1.0, 1.0, 0.0)
    vel = np.zeros((t.size, 3))
    vel[:, 0] = np.where(t >= 1.0, 2.0 * (1 - np.exp(-(t - 1.0) / 0.4)), 0.0)
    (m,) = vr.step_metrics(vr.Response(t, sp_t, sp, vel, np.zeros(t.size), ()))
    assert (m.axis, m.start_mps, m.end_mps) == (0, 0.0, 2.0)
    for got, q in ((m.t10_s, 0.1), (m.t50_s, 0.5), (m.t90_s, 0.9)):
        assert got == pytest.approx(-0.4 * math.log(1 - q), abs=2e-3)
    assert m.overshoot == 0.0
    # a 4 s sinusoid answered with gain 0.8 and a 0.3 s delay
    w = 2 * math.pi / 4.0
    sp = np.zeros((t.size, 3))
    sp[:, 1] = np.sin(w * t)
    vel = np.zeros((t.size, 3))
    vel[:, 1] = 0.8 * np.sin(w * (t - 0.3))
    resp = vr.Response(t, t, sp, vel, np.zeros(t.size), (("sin N 1 m/s 4 s", 0.0, 40.0),))
    (f,) = vr.freq_metrics(resp)
    assert f.gain == pytest.approx(0.8, abs=1e-6) and f.lag_s == pytest.approx(0.3, abs=1e-6)
