"""Fuzzing the MCAP readers through the CLI: a truncated, corrupted or garbage file is exit 2 with
one line (or, for ``fleet info``, what is readable), never a traceback.

The golden recording (tests/data) is truncated anywhere, overwritten anywhere, or replaced by
arbitrary bytes behind the magic, and ``info`` and ``verify`` (the same subcommands as ``fleet``'s,
through ``python -m recordings``) read the result.
"""
from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from recordings.__main__ import main
from recordings.reader import MAGIC
import cli

FUZZ = settings(max_examples=40, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@pytest.fixture(scope="module")
def recording() -> bytes:
    return (Path(__file__).parents[1] / "data" / "golden-reach.mcap").read_bytes()


def run_cli(argv: list[str], capsys: pytest.CaptureFixture) -> tuple[int, str]:
    return cli.run_cli(main, argv, capsys)


def check(code: int, err: str, ok: tuple[int, ...]) -> None:
    """Exit 2 with one ``recordings: error:`` line, or one of the ``ok`` statuses; no traceback."""
    assert "Traceback" not in err
    if code == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("recordings: error: "), err
    else:
        assert code in ok, (code, err)


def _write(tmp: Path, data: bytes) -> str:
    f = tmp / "fuzz.mcap"
    f.write_bytes(data)
    return str(f)


@FUZZ
@given(st.data())
def test_a_truncated_recording(recording: bytes, tmp_path: Path, capsys, data) -> None:
    cut = data.draw(st.integers(0, len(recording) - 1))
    f = _write(tmp_path, recording[:cut])
    check(*run_cli(["info", f], capsys), ok=(0,))
    check(*run_cli(["verify", f], capsys), ok=())  # a truncated file is never verified


@FUZZ
@given(st.data())
def test_a_corrupted_recording(recording: bytes, tmp_path: Path, capsys, data) -> None:
    buf = bytearray(recording)
    for _ in range(data.draw(st.integers(1, 8))):
        at = data.draw(st.integers(len(MAGIC), len(buf) - 1))
        buf[at] = data.draw(st.integers(0, 255))
    f = _write(tmp_path, bytes(buf))
    check(*run_cli(["info", f], capsys), ok=(0,))
    check(*run_cli(["verify", f], capsys), ok=(0, 3))


@FUZZ
@given(st.binary(max_size=300))
def test_garbage_behind_the_magic(tmp_path: Path, capsys, data: bytes) -> None:
    f = _write(tmp_path, MAGIC + data)
    check(*run_cli(["info", f], capsys), ok=(0,))
    check(*run_cli(["verify", f], capsys), ok=())


@pytest.mark.parametrize("data", [b"", b"\x00" * 64, b"not an mcap file at all", MAGIC[:5]])
def test_not_an_mcap_file(tmp_path: Path, capsys, data: bytes) -> None:
    f = _write(tmp_path, data)
    for cmd in ("info", "verify", "replay", "resim"):
        code, err = run_cli([cmd, f], capsys)
        assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, (cmd, err)
        assert f in err


def test_a_huge_declared_chunk_is_a_corrupt_record_not_a_memory_bomb(tmp_path: Path) -> None:
    """A chunk record that declares 2**62 uncompressed bytes stops the scan there."""
    import struct

    from mcap.opcode import Opcode

    from recordings.reader import MAX_CHUNK_BYTES, scan
    body = struct.pack("<QQQI", 0, 0, 2 ** 62, 0) + struct.pack("<I", 4) + b"zstd" + struct.pack("<Q", 0)
    f = tmp_path / "bomb.mcap"
    f.write_bytes(MAGIC + struct.pack("<BQ", Opcode.CHUNK, len(body)) + body)
    c = scan(f)
    assert not c.complete and c.chunks == 0
    assert str(MAX_CHUNK_BYTES) in c.stop_reason
