"""Coverage-guided fuzzing of swarm.messages.decode with atheris (by hand, not under pytest).

    python tests/fuzz/atheris_messages.py -runs=200000 [-max_len=4096] [CORPUS_DIR]

The file name does not match pytest's ``test_*.py``, so pytest never collects it, and
nothing runs at import. Each input is decoded as every message type; anything but a
MessageError whose text starts with the type name is a crash, which atheris reports with
the input that caused it. Needs ``pip install atheris`` (a compiled extension).
"""

from __future__ import annotations

import sys


def _one_input(data: bytes) -> None:
    from swarm.messages import MESSAGE_TYPES, MessageError, decode, encode

    for name, cls in MESSAGE_TYPES.items():
        try:
            msg = decode(cls, data)
        except MessageError as err:
            if not str(err).startswith(name):
                raise AssertionError(f"error does not name {name}: {err}") from None
            continue
        if decode(cls, encode(msg)) != msg:  # accepted input must round-trip
            raise AssertionError(f"{name}: accepted payload does not round-trip")


def main(argv: list[str]) -> int:
    import atheris  # only here: importing this file must not need atheris

    with atheris.instrument_imports():
        import swarm.messages  # noqa: F401  (instrumented for coverage feedback)
    atheris.Setup(argv, _one_input)
    atheris.Fuzz()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
