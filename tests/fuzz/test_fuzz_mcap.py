"""Bad input on the MCAP readers: damaged recordings given to replay and report.

A valid recording is made once with logs.recorder.write_simulation from a short
swarm.sim.simulate run; hypothesis then truncates, bit-flips and zeroes it. Contract
(issue 7, item 2): the library raises only McapFormatError or another ValueError naming
what is wrong; ``swarm report FILE --json`` and ``swarm replay FILE --verify`` (run
in-process) either succeed or exit non-zero with one line on stderr and no traceback.
"""

from __future__ import annotations

import contextlib
import io
import json
import struct
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from logs import replay, report
from logs._mcapio import McapFormatError, open_recording
from logs.recorder import write_simulation
from logs.replay import iter_replay
from swarm.config import load_scenario
from swarm.sim import simulate

# no shrinking: each example reads a file and runs two CLIs; the raw failing example is
# enough, and a failing run stays fast
FUZZ = settings(max_examples=60, deadline=None, derandomize=True,
                phases=[Phase.explicit, Phase.reuse, Phase.generate],
                suppress_health_check=[HealthCheck.too_slow,
                                       HealthCheck.function_scoped_fixture])
T0 = 1_700_000_000_000_000_000


class _Blob(bytes):
    """The recording's bytes, with a short repr for hypothesis' failure reports."""

    def __repr__(self) -> str:
        return f"<valid recording, {len(self)} bytes>"


@pytest.fixture(scope="module")
def valid(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    sc = load_scenario("paper")
    path = tmp_path_factory.mktemp("fuzz_mcap") / "valid.mcap"
    write_simulation(simulate(sc, duration_s=0.6), sc, path, start_ns=T0)
    return _Blob(path.read_bytes())


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz_mcap_work") / "damaged.mcap"


def run_cli(main: Callable[[Sequence[str]], int], argv: list[str]) -> tuple[int, str, str]:
    """Run a CLI main in-process; an exception escaping it fails the test."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse
            rc = int(exc.code or 0)
    return rc, out.getvalue(), err.getvalue()


def check_clis(path: Path) -> None:
    name = str(path)
    for prog, main, argv in (("swarm report", report.main, [name, "--json", "--no-figures"]),
                             ("swarm replay", replay.main, [name, "--verify", "--json"])):
        rc, out, err = run_cli(main, argv)
        assert "Traceback" not in err
        if rc == 0 or (prog == "swarm replay" and rc == 1 and not err):
            verdict = json.loads(out)  # success, or a verify verdict (ok false) on stdout
            assert isinstance(verdict, dict) and not err
            assert "ok" in verdict
            continue
        lines = err.strip().splitlines()
        assert rc != 0 and len(lines) == 1, f"{prog}: rc {rc}, stderr {err!r}"
        assert lines[0].startswith(prog) and name in lines[0], lines[0]


def check_library(path: Path) -> None:
    try:
        with open_recording(path) as rec:
            for _ in iter_replay(rec):
                pass
            report.load_flight(rec)
    except McapFormatError as err:
        assert str(err).startswith(str(path))
    except ValueError as err:  # a payload or the attached scenario refused: says which
        assert str(err)


def _write(work: Path, data: bytes | bytearray) -> Path:
    work.write_bytes(bytes(data))
    return work


def test_the_valid_file_reports_and_verifies(valid: bytes, work: Path) -> None:
    path = _write(work, valid)
    check_library(path)
    rc, out, err = run_cli(report.main, [str(path), "--json", "--no-figures"])
    assert rc == 0 and not err and json.loads(out)["ok"] is True


@st.composite
def damage(draw: st.DrawFn, size: int) -> list[tuple[str, int, int]]:
    ops = []
    for _ in range(draw(st.integers(1, 3))):
        how = draw(st.sampled_from(["flip", "truncate", "zero", "garbage"]))
        at = draw(st.integers(0, size - 1))
        ops.append((how, at, draw(st.integers(0, 255))))
    return ops


def _apply(data: bytes, ops: list[tuple[str, int, int]]) -> bytearray:
    d = bytearray(data)
    for how, where, arg in ops:
        if not d:
            break
        at = where % len(d)
        if how == "flip":
            d[at] ^= 1 << (arg % 8)
        elif how == "truncate":
            del d[at:]
        elif how == "zero":
            d[at:at + arg + 1] = bytes(len(d[at:at + arg + 1]))
        else:
            d[at:at + 1] = bytes((arg,))
    return d


@FUZZ
@given(data=st.data())
def test_damaged_file_library(valid: bytes, work: Path, data: st.DataObject) -> None:
    check_library(_write(work, _apply(valid, data.draw(damage(len(valid))))))


@FUZZ
@given(data=st.data())
def test_damaged_file_clis(valid: bytes, work: Path, data: st.DataObject) -> None:
    check_clis(_write(work, _apply(valid, data.draw(damage(len(valid))))))


@pytest.mark.parametrize("cut", [0, 1, 7, 8, 100, -1, -8, -9, -30])
def test_truncated_file_clis(valid: bytes, work: Path, cut: int) -> None:
    check_clis(_write(work, valid[:cut]))


# ------------------------------------------------------------------ findings, one by one
def _first_chunk_offset(path: Path) -> int:
    with open_recording(path) as rec:
        return min(c.chunk_start_offset for c in rec._chunks)


def _metadata_offsets(path: Path) -> list[int]:
    from mcap.reader import make_reader

    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return [m.offset for m in summary.metadata_indexes]


@pytest.mark.parametrize(("field", "byte", "bit"), [
    ("compression length", 9 + 28 + 2, 0),  # u32 after start, end, size, crc
    ("uncompressed size", 9 + 16 + 7, 7),  # top bit of the u64
])
def test_corrupt_chunk_header_is_a_format_error(valid: bytes, work: Path, field: str,
                                                byte: int, bit: int) -> None:
    """FINDING (logs/_mcapio.py, _decompress_chunk): a corrupt compression length makes
    ``_U64.unpack_from`` raise struct.error; an uncompressed size >= 2**63 makes
    ``_DCTX.decompress(..., max_output_size=size)`` raise OverflowError. Neither is a
    McapFormatError (nor a ValueError), so both escape Recording.messages and the
    ``swarm report`` / ``swarm replay`` CLIs with a traceback."""
    path = _write(work, valid)
    at = _first_chunk_offset(path) + byte
    d = bytearray(valid)
    d[at] ^= 1 << bit
    path = _write(work, d)
    with pytest.raises(McapFormatError, match="chunk at offset"), open_recording(path) as rec:
        list(rec.messages())
    check_clis(path)


@pytest.mark.parametrize("damage_kind", ["bad utf-8", "cut short"])
def test_corrupt_metadata_record_is_a_format_error(valid: bytes, work: Path,
                                                   damage_kind: str) -> None:
    """FINDING (logs/_mcapio.py, open_recording -> _read_metadata/_read_attachment ->
    _parse): Metadata and Attachment records are parsed outside the try that turns
    parse errors into McapFormatError. A corrupt metadata record (no CRC protects it)
    raises UnicodeDecodeError or mcap.exceptions.EndOfFile from open_recording, which
    the CLIs do not catch (they catch McapFormatError and OSError there): traceback."""
    path = _write(work, valid)
    offsets = _metadata_offsets(path)
    assert offsets, "the recording has no metadata record to damage"
    d = bytearray(valid)
    body = offsets[0] + 9
    (name_len,) = struct.unpack_from("<I", d, body)
    if damage_kind == "bad utf-8":
        d[body + 4] = 0xFF  # first byte of the name
    else:
        struct.pack_into("<I", d, body, name_len + 10**6)  # name runs past the record
    path = _write(work, d)
    with pytest.raises(McapFormatError):
        open_recording(path).close()
    check_clis(path)


def test_corrupt_scenario_attachment_is_detected(valid: bytes, work: Path) -> None:
    """FINDING (logs/_mcapio.py, open_recording -> _read_attachment): the attachment's CRC
    is not checked on the indexed path (scan() checks it), so a flipped byte in the
    attached scenario.toml goes unnoticed: here ``radius_m = 8.0`` becomes 9.0 and
    ``swarm report`` judges the flight against a scenario that was never flown. (When the
    damage breaks UTF-8, logs/replay.py load_recorded_scenario's ``data.decode`` error
    reaches the user as "swarm report: 'utf-8' codec can't decode ..." without the file.)"""
    needle = b"radius_m = 8.0"
    at = valid.index(needle, valid.index(b"scenario.toml"))
    d = bytearray(valid)
    d[at + len(needle) - 3] = ord("9")
    path = _write(work, d)
    with pytest.raises(McapFormatError, match="CRC"):
        open_recording(path).close()
