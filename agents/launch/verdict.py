"""The run's verdict: ``swarm report`` on the recording (recovered first if the recorder had
to be killed), or with ``--no-record`` what the launcher itself saw."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

from agents.launch.plan import LaunchError, RunPaths
from agents.launch.supervisor import swarm_argv
from agents.launch.watch import RunStats

__all__ = ["MCAP_MAGIC", "all_held", "own_verdict", "recover_if_unfinished", "report_verdict"]

MCAP_MAGIC: Final[bytes] = b"\x89MCAP0\r\n"
#: Bound on ``swarm report``, s.
REPORT_TIMEOUT_S: Final[float] = 120.0


def all_held(verdict: dict[str, Any] | None) -> bool:
    """Whether every link held, from a ``swarm report`` verdict or the launcher's own."""
    if not verdict:
        return False
    return verdict.get("links_held") is True


def own_verdict(stats: RunStats) -> dict[str, Any]:
    """The launcher's observations as a verdict (there is no recording)."""
    return {
        "source": "launcher (no recording)",
        "links_held": not stats.broken and len(stats.links_seen) > 0,
        "min_margin_m": stats.min_margin_m,
        "broken_links": [f"{a}>{b}" for a, b in stats.broken],
    }


def recover_if_unfinished(mcap_path: Path, say: Callable[[str], None]) -> None:
    """A recorder that had to be killed leaves no footer: keep the flight record anyway.

    The recovered file replaces the unfinished one (which is kept beside it), and the
    recorder's failure stays in the failures, so the exit code still says so.
    """
    from logs.recorder import recover

    with open(mcap_path, "rb") as f:
        f.seek(max(0, mcap_path.stat().st_size - len(MCAP_MAGIC)))
        if f.read() == MCAP_MAGIC:  # a finished file ends with the footer's magic
            return
    broken = mcap_path.with_suffix(".unfinished.mcap")
    mcap_path.replace(broken)
    result = recover(broken, mcap_path)
    say(f"recording did not finish cleanly: recovered {result.messages} messages "
        f"into {mcap_path} (original kept as {broken.name})")


def report_verdict(paths: RunPaths, say: Callable[[str], None]) -> dict[str, Any]:
    """``swarm report --json`` on the run's MCAP: its last stdout line, a JSON object."""
    mcap_path = paths.mcap_path
    if not mcap_path.is_file():
        raise LaunchError(f"the recorder left no MCAP at {mcap_path}")
    recover_if_unfinished(mcap_path, say)
    log_path = paths.logs_dir / "report.log"
    argv = swarm_argv("report", str(mcap_path), "--out", str(paths.report_dir), "--json")
    with open(log_path, "wb") as log:
        try:
            done = subprocess.run(argv, stdout=subprocess.PIPE, stderr=log,
                                  timeout=REPORT_TIMEOUT_S, start_new_session=True, check=False)
        except subprocess.TimeoutExpired as err:
            raise LaunchError(f"swarm report did not finish within 120 s ({log_path})") from err
        log.write(done.stdout)
    lines = [ln for ln in done.stdout.decode(errors="replace").splitlines() if ln.strip()]
    try:
        verdict = json.loads(lines[-1])
    except (IndexError, ValueError) as err:
        text = log_path.read_text(errors="replace")[-2000:]
        raise LaunchError(f"swarm report gave no JSON verdict (exit {done.returncode}); "
                          f"{log_path}:\n{text}") from err
    if not isinstance(verdict, dict):
        raise LaunchError(f"swarm report printed {type(verdict).__name__}, not a JSON object")
    verdict.setdefault("source", "report")
    return verdict
