"""The law's gains and limits, its error type and the shape checks every entry point uses.

Pure: numpy and the standard library only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from swarm.errors import SwarmError

__all__ = ["MAX_LIMITER_DT_S", "ControlError", "ControlParams"]

#: The acceleration limiter never allows more change than a_max·MAX_LIMITER_DT_S in one
#: step: after a long gap between samples the previous output is stale and a large jump
#: would be a velocity step, not a ramp.
MAX_LIMITER_DT_S = 0.5


class ControlError(SwarmError, ValueError):
    """Bad input to the control law; the message names the argument and what is wrong."""


@dataclass(frozen=True)
class ControlParams:
    """Gains and limits of the control law (MATH.md §3 defaults).

    k_fov: FOV barrier gain; eps_frac: clamp ε_q = eps_frac·ρ_q²; collision: avoidance on;
    k_c, r_c_m, r_h_m: collision gain, soft and hard radius (m); v_max_mps: speed cap;
    a_max_mps2: the command may change by at most a_max·dt per step. predict_s: the law's
    look-ahead T_p, s (MATH.md §3 "Loop lag"): the potentials are evaluated at the
    configuration predicted T_p ahead, x̂ = x + T_p·v̂ for the agent and each neighbour
    (v̂ their velocity estimates); 0 is the paper's law.
    """

    k_fov: float = 3.0
    eps_frac: float = 0.02
    collision: bool = True
    k_c: float = 0.05
    r_c_m: float = 2.0
    r_h_m: float = 0.6
    v_max_mps: float = 3.0
    a_max_mps2: float = 3.0
    predict_s: float = 0.0

    def __post_init__(self) -> None:
        if not (isinstance(self.predict_s, int | float) and math.isfinite(self.predict_s)
                and 0.0 <= self.predict_s <= 5.0):
            raise ControlError(
                f"ControlParams.predict_s must be a number in [0, 5] s, got {self.predict_s!r}")
        for name in ("k_fov", "v_max_mps", "a_max_mps2", "r_c_m", "r_h_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ControlError(f"ControlParams.{name} must be a finite number > 0, got {v!r}")
        if not (0.0 < self.eps_frac < 1.0):
            raise ControlError(f"ControlParams.eps_frac must be in (0, 1), got {self.eps_frac!r}")
        if not (math.isfinite(self.k_c) and self.k_c >= 0.0):
            raise ControlError(f"ControlParams.k_c must be a finite number >= 0, got {self.k_c!r}")
        if self.r_h_m >= self.r_c_m:
            raise ControlError(
                f"ControlParams.r_h_m ({self.r_h_m}) must be smaller than r_c_m ({self.r_c_m})"
            )


def checked_array(name: str, value: object, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as float64 with the given shape (None = any length); ControlError otherwise."""
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, a.shape, strict=True)
    ):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        if a.ndim >= 1 and a.shape[-1] == 3 and len(shape) >= 1 and shape[-1] == 2:
            raise ControlError(
                f"{name}: 3-D positions are not supported (planar flight), got shape {a.shape}"
            )
        raise ControlError(f"{name}: expected shape {want}, got {a.shape}")
    if not _all_finite(a):
        raise ControlError(f"{name}: contains non-finite values")
    return a


def _all_finite(a: np.ndarray) -> bool:
    # np.isfinite(a).all() costs ~1 µs even for 2 elements; a plain loop is faster up to ~64.
    if a.size <= 64:
        return all(map(math.isfinite, a.ravel().tolist()))
    return bool(np.isfinite(a).all())
