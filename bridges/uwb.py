"""Pozyx UWB tag -> ``uwb`` samples: ``swarm bridge uwb --id ID --pozyx DEVICE``.

Reads the tag's own position with pypozyx over its serial link (the optional extra
``fovswarm[pozyx]``; imported only when the bridge runs) and publishes
``swarm/<swarm>/<id>/uwb`` at ``--rate`` Hz (latest-wins).

Frames. Pozyx reports millimetres in the frame its anchors were surveyed in. The
``--anchors FILE`` (TOML) gives that frame's placement in the scenario's ENU frame::

    [transform]
    rotation_deg = 90.0              # anchor-frame x axis, counter-clockwise from east
    translation_m = [10.0, 0.0, 1.0] # ENU position of the anchor-frame origin, m
    err_m = 0.10                     # 1-sigma error reported with each sample

    pos_enu_m = Rz(rotation) @ (pos_anchor_mm / 1000) + translation_m

Without the file the anchor frame is taken to be the ENU frame (identity).

Errors. A device that cannot be opened or stops answering is reported (stderr/log, with
pypozyx's reason) and reopened with exponential backoff (0.5 s doubling to 8 s); a
positioning attempt that fails or times out is counted and retried at the next period.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarm.errors import SwarmError
from swarm.process import add_log_options, setup_logging, stop_event_on_signals

log = logging.getLogger("swarm.bridge.uwb")

__all__ = ["AnchorTransform", "PozyxError", "PozyxTag", "load_transform", "main"]


class PozyxError(SwarmError, RuntimeError):
    """The Pozyx device cannot be used (missing library, port, or a non-Pozyx device)."""


@dataclass(frozen=True)
class AnchorTransform:
    """Anchor frame (mm) -> ENU (m): ``Rz(rotation_rad) @ p_mm / 1000 + translation_m``."""

    rotation_rad: float = 0.0
    translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    err_m: float = 0.1

    def to_enu(self, pos_mm: Sequence[float]) -> tuple[float, float, float]:
        """(3,) anchor-frame position, mm -> (3,) ENU position, m."""
        x, y, z = (float(c) / 1000.0 for c in pos_mm)
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        tx, ty, tz = self.translation_m
        return (c * x - s * y + tx, s * x + c * y + ty, z + tz)


def load_transform(path: str | Path) -> AnchorTransform:
    """Read the ``[transform]`` table of an anchors TOML file (see the module docstring).

    Raises:
        ValueError: naming the file, the key and what is wrong.
    """
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as err:
        raise ValueError(f"{p}: cannot read ({err.strerror or err})") from err
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{p}: not valid TOML ({err})") from err
    t = data.get("transform", {})
    if not isinstance(t, dict):
        raise ValueError(f"{p}: [transform] must be a table")
    unknown = set(t) - {"rotation_deg", "translation_m", "err_m"}
    if unknown:
        raise ValueError(f"{p}: transform.{sorted(unknown)[0]}: unknown key")
    rot = t.get("rotation_deg", 0.0)
    if not isinstance(rot, (int, float)) or not math.isfinite(rot):
        raise ValueError(f"{p}: transform.rotation_deg: expected a finite number, got {rot!r}")
    tr = t.get("translation_m", [0.0, 0.0, 0.0])
    if (not isinstance(tr, list) or len(tr) != 3
            or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in tr)):
        raise ValueError(f"{p}: transform.translation_m: expected 3 finite numbers, got {tr!r}")
    err = t.get("err_m", 0.1)
    if not isinstance(err, (int, float)) or not (err >= 0 and math.isfinite(err)):
        raise ValueError(f"{p}: transform.err_m: expected a number >= 0, got {err!r}")
    return AnchorTransform(math.radians(float(rot)), tuple(float(v) for v in tr),  # type: ignore[arg-type]
                           float(err))


class PozyxTag:
    """A local Pozyx tag on a serial port (context manager); pypozyx does the protocol."""

    def __init__(self, device: str) -> None:
        try:
            import pypozyx
        except ImportError as err:
            raise PozyxError(
                "pypozyx is not installed: pip install 'fovswarm[pozyx]'"
            ) from err
        self._px = pypozyx
        try:
            self.dev = pypozyx.PozyxSerial(device, suppress_warnings=True)
        except pypozyx.PozyxConnectionError as err:  # includes a wrong WHO_AM_I
            raise PozyxError(f"Pozyx on {device}: {err}") from err
        except OSError as err:
            raise PozyxError(f"Pozyx on {device}: {err}") from err
        self.device = device

    def position_mm(self) -> tuple[int, int, int] | None:
        """One positioning round; the (3,) anchor-frame position in mm, or None when the
        tag reports a failure or a timeout. Raises PozyxError when the port fails."""
        px = self._px
        coords = px.Coordinates()
        try:
            status = self.dev.doPositioning(coords, dimension=px.PozyxConstants.DIMENSION_3D)
        except OSError as err:  # PozyxException and pyserial's SerialException are OSErrors
            raise PozyxError(f"Pozyx on {self.device}: {err}") from err
        except (ValueError, IndexError, UnicodeDecodeError) as err:  # a garbled reply
            raise PozyxError(f"Pozyx on {self.device}: {type(err).__name__}: {err}") from err
        if status != px.POZYX_SUCCESS:
            return None
        return (int(coords.x), int(coords.y), int(coords.z))

    def close(self) -> None:
        try:
            self.dev.ser.close()
        except (AttributeError, OSError):
            pass

    def __enter__(self) -> PozyxTag:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def serve(device: str, transform: AnchorTransform, rate_hz: float, publish: Any,
          stop: threading.Event, *, agent: str) -> dict[str, int]:
    """Position at ``rate_hz`` and ``publish(Uwb)`` until ``stop``; returns counters."""
    from swarm.messages import Uwb

    counts = {"published": 0, "failed": 0, "reconnects": 0}
    period = 1.0 / rate_hz
    backoff = 0.5
    seq = 0
    while not stop.is_set():
        try:
            tag = PozyxTag(device)
        except PozyxError as err:
            print(f"swarm bridge uwb {agent}: {err}; retrying in {backoff:g} s", file=sys.stderr,
                  flush=True)
            counts["reconnects"] += 1
            stop.wait(backoff)
            backoff = min(8.0, backoff * 2)
            continue
        log.info("%s: Pozyx tag on %s", agent, device)
        print(f"ready uwb {agent} {device}", flush=True)
        next_t = time.monotonic()
        with tag:
            while not stop.is_set():
                try:
                    pos_mm = tag.position_mm()
                except PozyxError as err:
                    print(f"swarm bridge uwb {agent}: {err}; reopening in {backoff:g} s",
                          file=sys.stderr, flush=True)
                    stop.wait(backoff)
                    backoff = min(8.0, backoff * 2)
                    break
                backoff = 0.5
                if pos_mm is None:
                    counts["failed"] += 1
                    if counts["failed"] in (1, 10, 100) or counts["failed"] % 1000 == 0:
                        log.warning("%s: positioning failed (%d so far)", agent, counts["failed"])
                else:
                    seq += 1
                    publish(Uwb(agent=agent, t_ns=time.time_ns(), seq=seq,
                                pos_m=transform.to_enu(pos_mm), err_m=transform.err_m))
                    counts["published"] += 1
                next_t += period  # deadline schedule; skip ahead if positioning overran
                now = time.monotonic()
                next_t = max(next_t, now)
                stop.wait(next_t - now)
    return counts


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm bridge uwb``: run until SIGINT/SIGTERM."""
    from swarm.bus import Bus, BusError, add_bus_arguments, options_from_args

    p = argparse.ArgumentParser(prog="swarm bridge uwb",
                                description="Publish a Pozyx UWB tag's position as uwb samples.")
    p.add_argument("--id", required=True, help="agent id (as in the scenario)")
    p.add_argument("--pozyx", required=True, metavar="DEVICE", help="serial device, e.g. "
                   "/dev/ttyACM0")
    p.add_argument("--anchors", metavar="FILE", help="TOML with the anchor-frame -> ENU transform")
    p.add_argument("--rate", type=float, default=10.0, help="positioning rate, Hz")
    p.add_argument("--scenario", default="paper", help="scenario name or TOML (for the swarm id)")
    add_log_options(p)
    add_bus_arguments(p)
    args = p.parse_args(argv)

    setup_logging(args)
    from swarm.config import ConfigError, load_scenario
    from swarm.keys import agent_key

    try:
        scenario = load_scenario(args.scenario)
        scenario.agent_index(args.id)
        transform = load_transform(args.anchors) if args.anchors else AnchorTransform()
        if not args.rate > 0:
            raise ValueError(f"--rate must be > 0, got {args.rate}")
        opts = options_from_args(args)
    except (ConfigError, KeyError, ValueError) as err:
        print(f"swarm bridge uwb: {err}", file=sys.stderr)
        return 2
    stop = stop_event_on_signals()
    try:
        bus = Bus.open(opts)
    except BusError as err:
        print(f"swarm bridge uwb: {err}", file=sys.stderr)
        return 1
    with bus:
        pub = bus.publisher(agent_key(scenario.swarm, args.id, "uwb"))
        counts = serve(args.pozyx, transform, args.rate, pub.put, stop, agent=args.id)
    log.info("%s: %s", args.id, counts)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
