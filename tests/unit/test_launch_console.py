"""``swarm up``'s console: quoted log lines are printed as they are, not as rich markup."""

from __future__ import annotations

import io
import json

PX4_LINE = "WARN  [failsafe] Failsafe activated"


def test_an_error_and_a_failure_keep_the_brackets_of_the_lines_they_quote(tmp_path) -> None:
    from agents.launch.console import LaunchConsole

    out, err = io.StringIO(), io.StringIO()
    console = LaunchConsole(json_out=True, out=out, err=err)
    console.error(f"bridge-uav3 exited unexpectedly; last warnings:\n    {PX4_LINE}\n"
                  "    [bold]not markup[/] either \\")
    failure = f"bridge-uav3 exited unexpectedly: {PX4_LINE}"
    console.result({"links_held": True, "min_margin_m": 0.4, "source": "report"}, 1,
                   failures=[failure], interrupted=False, out_dir=tmp_path,
                   logs_dir=tmp_path / "logs", mcap_path=None, report_dir=None)
    text = err.getvalue()
    assert text.count(PX4_LINE) == 2, text  # in the error and in the failure list
    assert "[bold]not markup[/] either \\" in text
    assert json.loads(out.getvalue().splitlines()[-1])["failures"] == [failure]
