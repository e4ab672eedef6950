"""The MAVLink bridge's watchdog: what velocity to stream, from the agent's latest ``cmd``
and its liveliness, and when to give up (see :mod:`bridges.mavlink` for the rule).

States (``state``, published as ``VehicleState.watchdog``): ``start`` (not streaming
yet), ``ok`` (a fresh cmd), ``zero`` (stale cmd or the agent gone: zero velocity),
and latched for good: ``failsafe:<action>``, ``land`` and ``estop`` (operator controls).
Times are this process's monotonic seconds. Owned by the bridge's one thread.

Two ages of the latest cmd, for two decisions:

- **Forward or zero**: from when the agent *sent* it (its ``t_ns`` on our clock,
  :class:`swarm.clock.SenderClocks` in the bridge), so a cmd that waited in zenoh's
  queue or behind a starved thread is as old as it is. A track velocity 0.6 s old is
  not the agent's command any more: a starved companion computer must not forward it
  to an autopilot that flies it until its own timeout (ArduCopter's GUID_TIMEOUT, 3 s).
- **Failsafe** (LAND / LOITER, latched for good): from when the last cmd *arrived*.
  Commands that keep coming late (a backlog) are zeroed, not a reason to end the
  flight; the failsafe is for an agent that has fallen silent.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from bridges.mavlink import BridgeConfig

log = logging.getLogger("swarm.bridge.mavlink")

__all__ = ["Watchdog"]

Vec3 = tuple[float, float, float]


class Watchdog:
    """The setpoint to send now, and the failsafe when the agent falls silent.

    ``override``: a velocity streamed whatever the commands (PX4's pre-stream and climb).
    """

    def __init__(self, config: BridgeConfig) -> None:
        self.cfg = config
        self.state = "start"
        self.latched: str | None = None  # "land", "estop", "failsafe:<action>"
        self.override: Vec3 | None = None
        self._cmd_vel_enu: Vec3 = (0.0, 0.0, 0.0)
        self._cmd_mono: float | None = None  # when the latest cmd arrived
        self._cmd_sent_mono: float | None = None  # when it was sent, on our clock
        self._agent_alive: bool | None = None
        self._lost_mono: float | None = None
        self._stream_since: float | None = None

    # ---- inputs -----------------------------------------------------------------------
    def on_cmd(self, vel_enu: Vec3, mono: float, sent_mono: float | None = None) -> None:
        """A cmd that arrived at ``mono`` and was sent at ``sent_mono`` (our clock, never
        later than ``mono``; None: not known, the arrival stands for it)."""
        self._cmd_vel_enu = vel_enu
        self._cmd_mono = mono
        self._cmd_sent_mono = mono if sent_mono is None else min(mono, sent_mono)

    def on_alive(self, alive: bool, mono: float) -> None:
        self._agent_alive = alive
        self._lost_mono = None if alive else mono
        if not alive:
            log.warning("%s: agent liveliness lost -> zero velocity", self.cfg.agent_id)

    def start_stream(self, mono: float) -> None:
        """Streaming starts: the cmd age counts from now until the first cmd."""
        self._stream_since = mono
        self.state = "ok"

    def end_override(self, mono: float) -> None:
        """The take-off's own velocity is done: commands from now on (older ones do not
        count; the cmd age counts from now)."""
        self.override = None
        self._cmd_mono = self._cmd_sent_mono = None
        self._stream_since = mono

    def control(self, action: str) -> bool:
        """An operator's ``land``/``emergency_stop``: latch it; False when already latched
        to one of them (or another action)."""
        if action not in ("land", "emergency_stop") or self.latched in ("land", "estop"):
            return False
        self.latched = "estop" if action == "emergency_stop" else "land"
        self.state = self.latched
        return True

    # ---- the decision -----------------------------------------------------------------
    def velocity(self, now: float) -> tuple[Vec3 | None, str | None]:
        """(setpoint to send now (ENU m/s), or None to stop streaming; the mode to set now
        (``LAND``/``LOITER``) when the failsafe is taken, else None)."""
        if self.override is not None:
            return self.override, None
        if self.latched is not None:
            return None, None
        since = self._cmd_mono if self._cmd_mono is not None else self._stream_since
        age = now - (since if since is not None else now)  # of the arrival: the failsafe's
        sent_age = age if self._cmd_sent_mono is None else now - self._cmd_sent_mono
        lost = self._agent_alive is False
        if not lost and self._cmd_mono is not None and sent_age <= self.cfg.cmd_timeout_s:
            self.state = "ok"
            return self._cmd_vel_enu, None
        stale_for = age - self.cfg.cmd_timeout_s
        if lost and self._lost_mono is not None:
            stale_for = max(stale_for, now - self._lost_mono)
        if stale_for > self.cfg.failsafe_timeout_s:
            action = self.cfg.failsafe_action
            self.latched = f"failsafe:{action}"
            self.state = self.latched
            log.warning("%s: no fresh cmd for %.2f s -> %s", self.cfg.agent_id, age,
                        action.upper())
            return None, "LAND" if action == "land" else "LOITER"
        if self.state != "zero":
            waited = sent_age - age if self._cmd_mono is not None else 0.0
            log.warning("%s: cmd stale (%.2f s old%s%s) -> zero velocity", self.cfg.agent_id,
                        sent_age, f", {waited:.2f} s of it before it arrived" if waited > 0.01
                        else "", ", agent gone" if lost else "")
        self.state = "zero"
        return (0.0, 0.0, 0.0), None
