"""The MAVLink bridge's commands and start-up sequence (see :mod:`bridges.mavlink`):
COMMAND_LONG until its COMMAND_ACK, the telemetry requests, the EKF gate, mode changes,
arming and the take-off of ArduPilot and PX4.

Each step is a generator resumed once per turn of the bridge's loop (so the setpoint
stream and the telemetry go on while a command waits for its ACK); it raises
:class:`BridgeError` (or :class:`CommandError`) when it cannot go on.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Generator, Sequence
from typing import TYPE_CHECKING, Any, Final

from bridges._mav import (
    COPTER_MODES,
    PX4_MODES,
    LinkCounters,
    cmd_name,
    ekf_ready,
    mavlink2,
    result_name,
)
from bridges._mav_px4 import Px4Setpoints
from bridges._mav_telemetry import AutopilotTelemetry
from bridges._mav_watchdog import Watchdog
from swarm.errors import SwarmError

if TYPE_CHECKING:
    from bridges.mavlink import BridgeConfig

log = logging.getLogger("swarm.bridge.mavlink")

__all__ = ["STEP", "BridgeError", "CommandError", "Sequencer"]

R = mavlink2
STEP = Generator[None, None, Any]  # a sequencer step: resumed once per loop turn
#: PX4: how long a denied arming is retried, s (see Sequencer._px4_arm)
PX4_ARM_RETRY_S: Final[float] = 20.0


class BridgeError(SwarmError, RuntimeError):
    """The bridge cannot go on (no heartbeat, EKF never ready, take-off not reached)."""


class CommandError(BridgeError):
    """A MAVLink command was refused or never acknowledged.

    Attributes: command (MAV_CMD id), result (MAV_RESULT or None for no ACK).
    """

    def __init__(self, command: int, result: int | None, detail: str = "") -> None:
        self.command = command
        self.result = result
        what = "no COMMAND_ACK" if result is None else result_name(result)
        text = f"{cmd_name(command)}: {what}"
        super().__init__(f"{text} ({detail})" if detail else text)


class Sequencer:
    """Commands to the autopilot and the start-up sequence, as steps.

    ``command_long(command, params, confirmation)`` sends one COMMAND_LONG to the
    autopilot; ``start_stream()`` starts the setpoint stream; ``px4``: PX4's setpoint
    shaping (its take-off climb is set here).
    """

    def __init__(self, config: BridgeConfig, autopilot: AutopilotTelemetry, watchdog: Watchdog,
                 counters: LinkCounters, *,
                 command_long: Callable[[int, Sequence[float], int], None],
                 start_stream: Callable[[], None], px4: Px4Setpoints) -> None:
        self.cfg = config
        self.ap = autopilot
        self.watchdog = watchdog
        self.px4 = px4
        self.counters = counters
        self._command_long = command_long
        self._start_stream = start_stream

    # ---- commands ---------------------------------------------------------------------
    def wait(self, seconds: float) -> STEP:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            yield

    def command(self, command: int, params: Sequence[float]) -> STEP:
        """Send ``command`` until its COMMAND_ACK says ACCEPTED (see bridges.mavlink)."""
        acks = self.ap.acks
        last: int | None = None
        for attempt in range(self.cfg.retries):
            acks.pop(command, None)
            sent = time.monotonic()
            self._command_long(command, params, attempt)
            deadline = sent + self.cfg.ack_timeout_s
            while time.monotonic() < deadline:
                ack = acks.get(command)
                if ack is None:
                    yield
                    continue
                result = ack[0]
                if result == R.MAV_RESULT_ACCEPTED:
                    return
                if result == R.MAV_RESULT_IN_PROGRESS:
                    acks.pop(command, None)
                    deadline = time.monotonic() + self.cfg.ack_timeout_s
                    continue
                last = result
                if result != R.MAV_RESULT_TEMPORARILY_REJECTED:
                    raise CommandError(command, result, self.detail())
                yield from self.wait(max(0.0, deadline - time.monotonic()))
                break
        raise CommandError(command, last, self.detail(self.cfg.retries))

    def detail(self, attempts: int | None = None) -> str:
        """What an error message adds: the attempts, the autopilot's last STATUSTEXT,
        the packets rejected for their signature."""
        parts = []
        if attempts is not None:
            parts.append(f"after {attempts} attempts")
        if self.ap.tel.statustext:
            parts.append(f"autopilot said {self.ap.tel.statustext!r}")
        if self.counters.rejected_signing:
            parts.append(f"{self.counters.rejected_signing} packets rejected for bad signature")
        return "; ".join(parts)

    def set_mode(self, mode: str) -> STEP:
        """DO_SET_MODE for ``mode``: ArduCopter names (GUIDED, LOITER, LAND) map to PX4's
        OFFBOARD, AUTO.LOITER, AUTO.LAND on PX4."""
        flag = R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.ap.autopilot == "px4":
            px4 = {"GUIDED": "OFFBOARD", "LOITER": "AUTO.LOITER", "LAND": "AUTO.LAND"}.get(
                mode, mode)
            main, sub = PX4_MODES[px4]
            yield from self.command(R.MAV_CMD_DO_SET_MODE, (flag, main, sub))
        else:
            yield from self.command(R.MAV_CMD_DO_SET_MODE, (flag, COPTER_MODES[mode]))
        log.info("%s: mode %s accepted", self.cfg.agent_id, mode)

    # ---- the start-up -----------------------------------------------------------------
    def start_up(self) -> STEP:
        """Discovery, telemetry, and with --arm the EKF gate and the take-off; the stream
        starts at the end (PX4: before OFFBOARD, which needs it)."""
        cfg = self.cfg
        end = time.monotonic() + cfg.heartbeat_timeout_s
        while self.ap.target is None:
            if time.monotonic() > end:
                raise BridgeError(
                    f"no autopilot HEARTBEAT on {cfg.url} within {cfg.heartbeat_timeout_s:g} s"
                    + (f" ({self.detail()})" if self.detail() else "")
                )
            yield
        yield from self._ask_telemetry()
        if not cfg.arm:
            self._start_stream()
            return
        end = time.monotonic() + cfg.ekf_timeout_s
        while self.ap.tel.ekf_flags is None or not ekf_ready(self.ap.tel.ekf_flags):
            if time.monotonic() > end:
                flags = ("none received" if self.ap.tel.ekf_flags is None
                         else hex(self.ap.tel.ekf_flags))
                raise BridgeError(f"EKF has no position estimate after {cfg.ekf_timeout_s:g} s "
                                  f"(flags {flags})")
            yield
        log.info("%s: EKF ready", cfg.agent_id)
        if self.ap.autopilot == "px4":
            while self.ap.tel.prearm_ok is False:
                if time.monotonic() > end:
                    raise BridgeError(f"PX4's pre-arm checks still failing after "
                                      f"{cfg.ekf_timeout_s:g} s ({self.detail()})")
                yield
            yield from self._px4_takeoff()
        else:
            yield from self._ardupilot_takeoff()

    def _ask_telemetry(self) -> STEP:
        """SET_MESSAGE_INTERVAL for the telemetry the bridge needs (the slow ones at
        ``slow_telemetry_hz``; a refused SYS_STATUS or EKF report is only a warning)."""
        cfg = self.cfg
        fast_us = 1e6 / cfg.telemetry_hz
        slow_us = 1e6 / min(cfg.telemetry_hz, cfg.slow_telemetry_hz)
        ekf_msg = (R.MAVLINK_MSG_ID_ESTIMATOR_STATUS if self.ap.autopilot == "px4"
                   else R.MAVLINK_MSG_ID_EKF_STATUS_REPORT)
        for msg_id in (R.MAVLINK_MSG_ID_LOCAL_POSITION_NED, R.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                       R.MAVLINK_MSG_ID_ATTITUDE, R.MAVLINK_MSG_ID_SYS_STATUS, ekf_msg):
            slow = msg_id in (R.MAVLINK_MSG_ID_SYS_STATUS, ekf_msg)
            interval_us = slow_us if slow else fast_us
            try:
                yield from self.command(R.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval_us))
            except CommandError as err:
                if msg_id in (ekf_msg, R.MAVLINK_MSG_ID_SYS_STATUS) and err.result is not None:
                    log.warning("%s: %s (continuing without it)", cfg.agent_id, err)
                    continue
                raise

    def _ardupilot_takeoff(self) -> STEP:
        cfg = self.cfg
        # A restarted bridge may find its vehicle flying: ArduCopter refuses NAV_TAKEOFF
        # unless landed, so then GUIDED (and the stream) is all it takes to pick up again.
        end = time.monotonic() + 2.0
        while self.ap.altitude() is None and time.monotonic() < end:
            yield
        alt = self.ap.altitude()
        airborne = (self.ap.tel.armed and alt is not None and cfg.takeoff_alt_m is not None
                    and alt >= 0.5 * cfg.takeoff_alt_m)
        yield from self.set_mode("GUIDED")
        yield from self.command(R.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
        log.info("%s: armed", cfg.agent_id)
        if airborne:
            log.info("%s: already airborne at %.2f m: no take-off", cfg.agent_id, alt)
        elif cfg.takeoff_alt_m is not None:
            # within DISARM_DELAY of arming, or ArduCopter disarms again
            try:
                yield from self.command(R.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, math.nan, 0, 0,
                                                                cfg.takeoff_alt_m))
            except CommandError as err:
                # A resend after a lost ACK: the first one took, and ArduCopter refuses a
                # take-off while it climbs ("need ... landed"). Climbing means it took.
                alt = self.ap.altitude()
                if err.result != R.MAV_RESULT_FAILED or alt is None or alt < 0.1:
                    raise
                log.warning("%s: take-off already under way at %.2f m (its ACK was lost)",
                            cfg.agent_id, alt)
            yield from self._wait_altitude(cfg.takeoff_alt_m)
        self._start_stream()

    def _px4_takeoff(self) -> STEP:
        """PX4 as its users fly OFFBOARD: setpoints first, then OFFBOARD, arm, climb.

        The climb is velocity setpoints (the mask the whole flight uses, yaw held: the
        copter turns to the scenario's yaw on the way up; SIH boots facing north), shaped
        by :class:`bridges._mav_px4.Px4Setpoints`. A restarted bridge that finds its
        copter armed and airborne takes OFFBOARD again and climbs no further."""
        cfg = self.cfg
        self.watchdog.override = (0.0, 0.0, 0.0)
        self._start_stream()  # PX4 refuses OFFBOARD without a live stream
        yield from self.wait(cfg.prestream_s)
        yield from self.set_mode("GUIDED")
        airborne = self.ap.tel.armed and (self.ap.altitude() or 0.0) > 0.5
        yield from self._px4_arm()
        if cfg.takeoff_alt_m is not None and not airborne:
            self.px4.climb_to = cfg.takeoff_alt_m
            try:
                yield from self._wait_altitude(cfg.takeoff_alt_m - 0.1)
            finally:
                self.px4.climb_to = None
        # the watchdog counts from the end of take-off
        self.watchdog.end_override(time.monotonic())

    def _px4_arm(self) -> STEP:
        """Arm; a denial within PX4_ARM_RETRY_S is retried every second (PX4 denies while
        a pre-arm check flickers, e.g. "horizontal velocity unstable" on a busy machine)."""
        end = time.monotonic() + PX4_ARM_RETRY_S
        while True:
            try:
                yield from self.command(R.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
                break
            except CommandError as err:
                if err.result != R.MAV_RESULT_DENIED or time.monotonic() > end:
                    raise
                log.warning("%s: %s; arming again in 1 s", self.cfg.agent_id, err)
                yield from self.wait(1.0)
        log.info("%s: armed", self.cfg.agent_id)

    def _wait_altitude(self, alt_m: float) -> STEP:
        end = time.monotonic() + 30.0 + alt_m / 0.5
        while True:
            alt = self.ap.altitude()
            if alt is not None and alt >= 0.95 * alt_m:
                log.info("%s: take-off reached %.2f m", self.cfg.agent_id, alt)
                return
            if time.monotonic() > end:
                raise BridgeError(f"take-off to {alt_m:g} m not reached (altitude {alt})")
            yield
