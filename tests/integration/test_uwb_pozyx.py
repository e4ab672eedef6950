"""swarm bridge uwb with pypozyx's real serial code against a pseudo-terminal Pozyx tag.

The tag side implements the Pozyx serial register protocol as pypozyx speaks it
(pozyx_serial.py): ASCII lines ``R,<reg hex>,<n>\\r`` (read n bytes), ``W,<reg>,<hex>\\r``
(write, no reply) and ``F,<reg>,<params hex>,<n>\\r`` (function; the reply's first byte is
the return status), each answered with ``D,<hex bytes>\\r\\n``. Firmware 0x11 keeps pypozyx
on the classic doPositioning path: F,b6 (DO_POSITIONING), poll INTERRUPT_STATUS (0x05)
for POS (0x02), read POSITION_X.. (0x30, 3 x int32 mm).
"""

from __future__ import annotations

import os
import select
import struct
import threading
from pathlib import Path

import pytest
from _mavproc import Proc, StateWatch, procs

from swarm.bus import Bus, BusOptions
from swarm.keys import agent_key
from swarm.messages import Uwb

pytestmark = pytest.mark.integration


class PtyPozyx:
    """A Pozyx tag on the master side of a pty; ``fail_first`` positioning rounds fail."""

    def __init__(self, pos_mm: tuple[int, int, int], fail_first: int = 0) -> None:
        self.master, slave = os.openpty()
        self.device = os.ttyname(slave)
        self._slave = slave
        self.regs = bytearray(256)
        self.regs[0x00] = 0x43  # WHO_AM_I
        self.regs[0x01] = 0x11  # firmware 1.1
        self.regs[0x30:0x3C] = struct.pack("<iii", *pos_mm)
        self.fail_first = fail_first
        self.positionings = 0
        self.lines: list[str] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="pty-pozyx", daemon=True)
        self._t.start()

    def _reply(self, data: bytes) -> None:
        os.write(self.master, b"D," + data.hex().encode() + b"\r\n")

    def _line(self, line: str) -> None:
        self.lines.append(line)
        parts = line.split(",")
        if parts[0] == "R":
            reg, n = int(parts[1], 16), int(parts[2])
            self._reply(bytes(self.regs[reg:reg + n]))
            if reg <= 0x05 < reg + n:
                self.regs[0x05] = 0  # the interrupt status clears on read
        elif parts[0] == "W":
            reg, data = int(parts[1], 16), bytes.fromhex(parts[2])
            self.regs[reg:reg + len(data)] = data
        elif parts[0] == "F":
            reg = int(parts[1], 16)
            if reg == 0xB6:  # DO_POSITIONING
                self.positionings += 1
                ok = self.positionings > self.fail_first
                self.regs[0x05] = 0x02 if ok else 0x01  # POS, or ERR
                self._reply(b"\x01")
            else:
                self._reply(b"\x00")

    def _run(self) -> None:
        buf = b""
        while not self._stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.05)
            if not r:
                continue
            try:
                buf += os.read(self.master, 1024)
            except OSError:
                return
            while b"\r" in buf:
                raw, buf = buf.split(b"\r", 1)
                self._line(raw.decode().strip())

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        os.close(self.master)
        os.close(self._slave)


def test_pozyx_tag_over_pty(tmp_path: Path, zenoh_endpoint: str) -> None:
    anchors = tmp_path / "anchors.toml"
    anchors.write_text("[transform]\nrotation_deg = 90.0\ntranslation_m = [10.0, 0.0, 1.0]\n"
                       "err_m = 0.05\n")
    tag = PtyPozyx((1000, 2000, 500), fail_first=3)
    watch = StateWatch()
    try:
        with procs() as ps, Bus.open(BusOptions(listen=(zenoh_endpoint,))) as bus:
            bus.subscribe(agent_key("paper", "uav2", "uwb"), Uwb, watch)
            ps.append(Proc(tmp_path, "uwb", "bridges.uwb", "--id", "uav2", "--pozyx", tag.device,
                           "--anchors", str(anchors), "--rate", "20", "--connect",
                           zenoh_endpoint))
            msg = watch.wait(lambda m: True, 15, "a uwb sample")
            # Rz(90) @ (1, 2, 0.5) + (10, 0, 1) = (-2 + 10, 1, 1.5)
            assert msg.pos_m == pytest.approx((8.0, 1.0, 1.5))
            assert msg.err_m == 0.05 and msg.agent == "uav2"
            assert tag.positionings > 3  # the failed rounds were retried
            assert "R,00,1" in tag.lines  # pypozyx checked WHO_AM_I
            assert any(line.startswith("F,b6,") for line in tag.lines)
    finally:
        tag.close()


def test_missing_device_is_reported_and_retried(tmp_path: Path, zenoh_endpoint: str) -> None:
    with procs() as ps, Bus.open(BusOptions(listen=(zenoh_endpoint,))):
        p = Proc(tmp_path, "uwb", "bridges.uwb", "--id", "uav1", "--pozyx",
                 str(tmp_path / "ttyNONE"), "--connect", zenoh_endpoint)
        ps.append(p)
        import time

        end = time.monotonic() + 10
        while time.monotonic() < end and p.stderr().count("retrying") < 2:
            time.sleep(0.05)
        err = p.stderr()
        assert "ttyNONE" in err and err.count("retrying") >= 2
        assert p.p.poll() is None  # still running, retrying with backoff


def test_bad_anchor_file_is_named(tmp_path: Path) -> None:
    from bridges.uwb import load_transform

    bad = tmp_path / "a.toml"
    bad.write_text("[transform]\ntranslation_m = [1.0, 2.0]\n")
    with pytest.raises(ValueError, match=r"a.toml: transform.translation_m: expected 3"):
        load_transform(bad)
