"""The agent's crash-resume file: the leader reference's origin across a restart."""

from __future__ import annotations

import json
import logging
import os
import tempfile
from pathlib import Path

__all__ = ["RESUME_PERIOD_NS", "RESUME_WINDOW_S", "ResumeFile", "default_state_dir"]

log = logging.getLogger("swarm.agent")

#: A resume file older than this (s, wall) is a previous flight's, not a crash's.
RESUME_WINDOW_S = 60.0
#: How often a started agent refreshes its resume file (ns, monotonic).
RESUME_PERIOD_NS = 1_000_000_000


def default_state_dir() -> Path:
    """``$XDG_RUNTIME_DIR/fovswarm``, else ``<tmp>/fovswarm-<uid>``: cleared at reboot, as a
    crash-resume record should be."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime:
        return Path(runtime) / "fovswarm"
    return Path(tempfile.gettempdir()) / f"fovswarm-{os.getuid()}"


class ResumeFile:
    """The agent's crash-resume record, ``<dir>/<swarm>-<agent>.json``.

    Holds the leader reference's origin (``ref_t0_ns``, own sample clock) and the wall time
    of its last refresh. A started agent refreshes it every second; a clean stop removes
    it. A restarted agent whose file is younger than :data:`RESUME_WINDOW_S`, and whose
    vehicle is armed at ``start``, keeps that origin: the leader continues its profile's
    phase instead of starting it again from t = 0 (for the cosine: its 1 m/s peak) in the
    middle of a flight. Any problem with the file is logged and the file ignored.
    """

    def __init__(self, directory: Path, swarm: str, agent: str) -> None:
        self.path = Path(directory) / f"{swarm}-{agent}.json"
        self.swarm, self.agent = swarm, agent

    def load(self, wall_ns: int, window_s: float = RESUME_WINDOW_S) -> int | None:
        """The ``ref_t0_ns`` of a crashed run of this agent, or None."""
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            log.warning("resume file %s unreadable (%s): ignored", self.path, exc)
            return None
        try:
            data = json.loads(raw)
            t0, updated = data["ref_t0_ns"], data["updated_ns"]
            if data.get("swarm") != self.swarm or data.get("agent") != self.agent:
                raise ValueError(f"it is {data.get('swarm')!r}/{data.get('agent')!r}'s")
            if not (isinstance(t0, int) and isinstance(updated, int)) or isinstance(t0, bool):
                raise ValueError("ref_t0_ns and updated_ns must be integers")
        except (ValueError, KeyError, TypeError) as exc:
            log.warning("resume file %s invalid (%s): ignored", self.path, exc)
            return None
        age_s = (wall_ns - updated) / 1e9
        if not 0.0 <= age_s <= window_s:
            log.info("resume file %s is %.0f s old: a previous flight's, ignored", self.path, age_s)
            return None
        log.warning("resume file %s: a crashed run %.1f s ago, reference origin %d",
                    self.path, age_s, t0)
        return t0

    def save(self, ref_t0_ns: int, wall_ns: int) -> None:
        """Write atomically (a crash mid-write leaves the old file or none)."""
        data = {"swarm": self.swarm, "agent": self.agent, "ref_t0_ns": int(ref_t0_ns),
                "updated_ns": int(wall_ns)}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data))
        os.replace(tmp, self.path)

    def remove(self) -> None:
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass
