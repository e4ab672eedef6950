"""What ``swarm up`` prints: time-stamped progress lines, the flight's progress bar and the
result (with ``--json`` a last stdout line holding the verdict; the human lines then go to
stderr). Other tools parse these lines and keys: keep them exactly.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from agents.launch.verdict import all_held

if TYPE_CHECKING:
    from rich.progress import Progress, TaskID

__all__ = ["LaunchConsole", "airborne_text", "fmt_m"]


def fmt_m(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f} m"


def airborne_text(armed: bool, z: float | None) -> str:
    return f"armed={armed}, height {'-' if z is None else f'{z:.1f} m'}"


class LaunchConsole:
    """The launcher's terminal: a rich Console for people, ``stdout`` for the JSON line.

    ``out``/``err``: streams in place of stdout/stderr (tests); with ``json`` the human
    output goes to ``err`` (stderr when None) so that stdout ends with the verdict.
    """

    def __init__(self, *, json_out: bool, out: IO[str] | None = None,
                 err: IO[str] | None = None) -> None:
        from rich.console import Console

        self.json = json_out
        self.rich = Console(file=err if json_out else out, stderr=json_out and err is None,
                            soft_wrap=True)
        self.stdout = out if out is not None else sys.stdout

    @property
    def is_terminal(self) -> bool:
        return self.rich.is_terminal

    def say(self, text: str) -> None:
        self.rich.print(f"[dim]{time.strftime('%H:%M:%S')}[/] {text}")

    def error(self, err: BaseException | str) -> None:
        """``err`` as it is: a child's log lines quoted there keep their brackets (PX4's
        ``WARN  [failsafe] ...`` is not rich markup)."""
        from rich.markup import escape

        self.rich.print(f"[bold red]swarm up:[/] {escape(str(err))}", highlight=False)

    @contextmanager
    def progress(self, total_s: float) -> Iterator[tuple[Progress, TaskID]]:
        """The flight's progress bar (off when not a terminal) and its one task."""
        from rich.progress import BarColumn, Progress, TextColumn

        columns = (TextColumn("[bold]flying"), BarColumn(), TextColumn("{task.description}"))
        with Progress(*columns, console=self.rich, transient=False,
                      disable=not self.is_terminal) as progress:
            yield progress, progress.add_task("", total=total_s)

    @staticmethod
    def progress_text(t_sim_s: float, duration_s: float, *, held: int, links: int,
                      broken: int, low_m: float | None) -> str:
        return (f"t {t_sim_s:5.1f}/{duration_s:.0f} s  links {held}/{links} held"
                f"{f' ({broken} broke)' if broken else ''}  min margin {fmt_m(low_m)}")

    def result(self, verdict: dict[str, Any] | None, code: int, *, failures: list[str],
               interrupted: bool, out_dir: Path, logs_dir: Path, mcap_path: Path | None,
               report_dir: Path | None) -> None:
        """The closing lines; with --json the verdict as the last stdout line.

        ``mcap_path``/``report_dir`` None: no recording."""
        held = all_held(verdict) if verdict else None
        low = verdict.get("min_margin_m") if verdict else None
        style = "bold green" if held and code == 0 else "bold red"
        word = "links held" if held else ("LINK BROKEN" if verdict else "no verdict")
        self.rich.print(f"[{style}]{word}[/]  min margin {fmt_m(low)}  "
                        f"(verdict from {verdict.get('source') if verdict else '-'})")
        from rich.markup import escape

        for failure in failures:
            self.rich.print(f"[red]  - {escape(failure.splitlines()[0])}[/]", highlight=False)
        self.rich.print(f"run directory  {out_dir}")
        if mcap_path is not None:
            self.rich.print(f"recording      {mcap_path}")
            self.rich.print(f"report         {report_dir}")
        self.rich.print(f"process logs   {logs_dir}")
        if self.json:
            per_edge = verdict.get("links") if verdict else None
            out = {"links_held": held, "min_margin_m": low, "exit_code": code,
                   "links": per_edge if isinstance(per_edge, dict) else None,
                   "interrupted": interrupted, "failures": failures,
                   "out_dir": str(out_dir),
                   "mcap": str(mcap_path) if mcap_path is not None else None,
                   "verdict": verdict}
            print(json.dumps(out, default=str), file=self.stdout, flush=True)
