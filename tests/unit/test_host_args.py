"""The host flags of ``swarm agent --ids`` and ``swarm bridge mavlink --ids``: which ids
(and links) a process runs, and a clear error naming the flag otherwise."""

from __future__ import annotations

import pytest


def _agent_ids(*argv: str) -> list[str]:
    from agents.agent.cli import build_parser, parse_ids

    return parse_ids(build_parser().parse_args([*argv, "--scenario", "paper"]))


def _bridge_pairs(*argv: str) -> list[tuple[str, str]]:
    from bridges.mavlink import _ids_and_urls, build_parser

    return _ids_and_urls(build_parser().parse_args(list(argv)))


def test_agent_id_or_ids() -> None:
    assert _agent_ids("--id", "uav2") == ["uav2"]
    assert _agent_ids("--ids", "uav1, uav3,uav4") == ["uav1", "uav3", "uav4"]
    with pytest.raises(ValueError, match="--ids: an empty id"):
        _agent_ids("--ids", "uav1,,uav2")
    with pytest.raises(ValueError, match=r"--ids: repeated id.*uav1"):
        _agent_ids("--ids", "uav1,uav2,uav1")
    with pytest.raises(SystemExit):  # argparse: not both
        _agent_ids("--id", "uav1", "--ids", "uav2")


def test_agent_host_with_an_unknown_id_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    from agents.agent.cli import main

    assert main(["--ids", "uav1,uav9", "--scenario", "paper"]) == 2
    assert "uav9" in capsys.readouterr().err


def test_agent_with_a_bad_own_clock_rate_exits_2_naming_it(
        capsys: pytest.CaptureFixture[str]) -> None:
    from agents.agent.cli import main

    for bad in ("0", "nan", "-4", "1000"):
        assert main(["--id", "uav1", "--scenario", "paper", "--own-clock-rate", bad]) == 2
        assert "--own-clock-rate must be a clock rate within 0.01..100" in capsys.readouterr().err


def test_bridge_one_link_per_id_in_order() -> None:
    assert _bridge_pairs("--id", "uav1", "--mavlink", "udpin:127.0.0.1:14550") == [
        ("uav1", "udpin:127.0.0.1:14550")]
    assert _bridge_pairs("--ids", "uav1,uav2", "--mavlink", "tcp:a:1", "--mavlink",
                         "tcp:b:2") == [("uav1", "tcp:a:1"), ("uav2", "tcp:b:2")]
    with pytest.raises(ValueError, match="2 id\\(s\\) but 1 --mavlink"):
        _bridge_pairs("--ids", "uav1,uav2", "--mavlink", "tcp:a:1")
    with pytest.raises(ValueError, match="1 id\\(s\\) but 2 --mavlink"):
        _bridge_pairs("--id", "uav1", "--mavlink", "tcp:a:1", "--mavlink", "tcp:b:2")
    with pytest.raises(ValueError, match="given twice"):
        _bridge_pairs("--ids", "uav1,uav1", "--mavlink", "tcp:a:1", "--mavlink", "tcp:b:2")
