"""The core CLIs: swarm check, swarm simulate, swarm scenario new (in-process)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from swarm import cli
from swarm.config import load_scenario
from swarm.tools import parse_edges


def _run_json(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, dict]:
    rc = cli.main(argv)
    out = capsys.readouterr().out.strip().splitlines()
    return rc, json.loads(out[-1])


def test_parse_edges() -> None:
    assert parse_edges("1>2, 2>3") == [(0, 1), (1, 2)]
    for bad, why in (("1-2", "expected 'i>j'"), ("0>1", "start at 1"), ("1>1", "itself"),
                     ("1>9", "has 4 agents"), ("", "no edges")):
        with pytest.raises(ValueError, match=why):
            parse_edges(bad, 4)


def test_check_paper_json(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out = _run_json(capsys, ["check", "paper", "--json"])
    assert rc == 0
    assert out["stable"] and out["forest"] and out["s_psd"] and out["start_inside"]
    assert out["min_eig"] >= -1e-9
    assert out["edges"] == ["1>2", "2>3", "3>4"]


@pytest.mark.parametrize(
    ("edges", "stable", "forest"),
    [("1>2,2>3", True, True), ("1>4,2>4,3>4", True, True), ("1>2,2>1", False, False),
     ("1>2,2>3,3>1", False, False)],
)
def test_check_edges(capsys: pytest.CaptureFixture[str], edges: str, stable: bool,
                     forest: bool) -> None:
    rc, out = _run_json(capsys, ["check", "--edges", edges, "--json"])
    assert (out["stable"], out["forest"]) == (stable, forest)
    assert rc == (0 if stable else 1)
    assert "start_inside" not in out


def test_check_bad_edges_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["check", "--edges", "1>x"]) == 2
    assert "expected 'i>j'" in capsys.readouterr().err


def test_simulate_paper_holds(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out = _run_json(capsys, ["simulate", "paper", "--json"])
    assert rc == 0
    assert out["links_held"] is True
    assert out["duration_s"] == pytest.approx(90.0, abs=0.1)
    assert 0 < out["min_margin_m"] < 8
    assert out["min_distance_m"] > 0.6
    assert 0 < out["max_speed_mps"] <= 3.0 + 1e-9
    assert isinstance(out["events"], list)


def test_simulate_fast_leader_reports_broken_link(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out = _run_json(capsys, ["simulate", "paper", "--v-leader", "6", "--duration", "30",
                                 "--json"])
    assert rc == 1
    assert out["links_held"] is False
    assert any(not link["held"] for link in out["links"].values())
    assert any(ev["kind"] == "link_broken" for ev in out["events"])


def test_simulate_bad_scenario(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    f = tmp_path / "bad.toml"
    f.write_text("[scenario]\nname = 1\n")
    assert cli.main(["simulate", str(f)]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "scenario.name" in err


@pytest.mark.parametrize(("n", "layout"), [(2, "line"), (6, "line"), (9, "grid"), (16, "grid")])
def test_scenario_new_loads_without_force(tmp_path: Path, n: int, layout: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / f"s{n}.toml"
    assert cli.main(["scenario", "new", "--agents", str(n), "--layout", layout,
                     "--out", str(out)]) == 0
    sc = load_scenario(out)  # stable graph, every edge inside s̃: no --force needed
    assert sc.n == n
    assert len(sc.edges) == n - 1  # a spanning tree connects the swarm
    assert sc.leader_indices == (n - 1,)
    assert capsys.readouterr().out.startswith("wrote")
