"""The control law: FOV barrier potentials, collision avoidance, references, saturation, filtering.

The control law of MATH.md §3 (the paper's eq. ext_dyn:1), in the world ENU frame,
metres and seconds. For every sensing edge i→j and each of the four virtual points
q of the sector of i that holds j (x_i^q = x_i + R(θ) o_q, θ = ψ_i + θ̄_k):

    s_q   = d_q² − ρ_q²,                 d_q = ‖x_i^q − x_j‖
    V^q   = 1 / s_q²
    ∇V^q  = −4 (x_i^q − x_j) / s_q³      (∂x_i^q/∂x_i = I)

with the sign-safe clamp s_1 ← min(s_1, −ε_1), s_α ← max(s_α, ε_α), ε_q = eps_frac·ρ_q²
(q = 1 keeps j inside its disk, α = 2, 3, 4 keep j outside theirs; without the clamp the
gradient points the wrong way once a sample has crossed a boundary). Collision
avoidance for every pair closer than R_c, with s = d²:

    V_c      = k_c (R_c² − s)² / (s − r_h²)
    ∂V_c/∂s  = −k_c (R_c² − s)(s + R_c² − 2 r_h²) / (s − r_h²)²
    ∇_{x_i} V_c = 2 (x_i − x_j) ∂V_c/∂s

with the same kind of guard: s ← max(s, r_h² + eps_frac·r_h²), so that a sample inside
the hard radius r_h gets the strongest push apart instead of none (MATH.md leaves V_c
undefined there). The command of agent i is

    u_i = −k_fov Σ_{j∈N_i⁺} Σ_q ∇V^q − Σ_{‖x_i−x_j‖<R_c} ∇_{x_i} V_c
          + Σ_attraction k (x_j − x_i) + u_ref,i

then saturated: ‖u‖ ≤ v_max, and ‖u − u_prev‖ ≤ a_max·dt.

Modules:
- :mod:`swarm.control.params` — :class:`ControlParams` and :class:`ControlError`;
- :mod:`swarm.control.law` — the vectorised law, the reference: :func:`fov_gradient`,
  :func:`collision_terms`, :func:`saturate_flags`, :func:`swarm_command` (every agent at
  once, the simulator);
- :mod:`swarm.control.kernel` — the per-agent fast path in plain floats, and
  :func:`agent_command` (one agent, numpy arrays in) on it;
- :mod:`swarm.control.reference` — the leader's references (:class:`Reference`);
- :mod:`swarm.control.controller` — :class:`AgentController`, the one stateful
  per-agent step (filter, law, saturation, hold/idle) used by the daemon and by
  ``swarm replay --verify``, and :class:`EmaFilter`.

The kernel evaluates the same floating-point expressions per term as the law (equal bit
for bit per edge, a test checks it); :func:`agent_command` and :func:`swarm_command`
agree to ~1e-15 relative, the remaining difference being the order in which collision
terms are summed.

Pure: numpy and the standard library only; no clocks, no I/O; time is an argument.
"""

from swarm.control.controller import AgentController, EmaFilter, OutEdge, StepResult
from swarm.control.kernel import agent_command
from swarm.control.law import (
    FovGradient,
    SwarmTerms,
    collision_terms,
    fov_gradient,
    fov_potential,
    grid_pairs,
    saturate,
    saturate_flags,
    swarm_command,
    swarm_command_detail,
)
from swarm.control.params import MAX_LIMITER_DT_S, ControlError, ControlParams
from swarm.control.reference import (
    Reference,
    constant_velocity,
    cosine_velocity,
    waypoint_velocity,
)

__all__ = [
    "MAX_LIMITER_DT_S",
    "AgentController",
    "ControlError",
    "ControlParams",
    "EmaFilter",
    "FovGradient",
    "OutEdge",
    "Reference",
    "StepResult",
    "SwarmTerms",
    "agent_command",
    "collision_terms",
    "constant_velocity",
    "cosine_velocity",
    "fov_gradient",
    "fov_potential",
    "grid_pairs",
    "saturate",
    "saturate_flags",
    "swarm_command",
    "swarm_command_detail",
    "waypoint_velocity",
]
