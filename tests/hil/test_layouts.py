"""A robot of another protocol layout meets this host: the host reads INFO's layout_hash at
its fixed place whatever INFO's length, and says in one line which side is the older and
what to do (docs/protocol.md, Layouts). The robots here are scripted on a real pty: each
answers HELLO with the INFO its layout has. And how the protocol grows: every earlier
layout is this one cut short, and a session recorded in one replays."""

from __future__ import annotations

import os
import struct
import subprocess
import threading
import tty

import pytest
from cobs import cobs as cobs_codec
from helpers import TWIN

from hil import protocol


def _info_frame(payload: bytes, seq: int = 0) -> bytes:
    body = protocol.HEADER.pack(protocol.PROTOCOL_VERSION, protocol.Info.TYPE, seq) + payload
    body += protocol.CRC.pack(protocol.crc16(body))
    return protocol.DELIMITER + cobs_codec.encode(body) + protocol.DELIMITER


def _scripted_robot(payload: bytes, hello_bytes: int | None):
    """A pty whose far end answers a HELLO with one INFO of `payload`: a HELLO of exactly
    `hello_bytes` of payload, as the robots of the earlier layouts checked it (they drop
    any other length), or of any length from 4 bytes (None), as the rule is from this
    layout on. Its own reading of the frames, as a robot of another layout would have."""
    master, slave = os.openpty()
    tty.setraw(slave)
    stop = threading.Event()

    def serve() -> None:
        buf = b""
        while not stop.is_set():
            try:
                buf += os.read(master, 4096)
            except OSError:
                return
            *runs, buf = buf.split(b"\x00")
            for run in runs:
                try:
                    body = cobs_codec.decode(run) if run else b""
                except cobs_codec.DecodeError:
                    continue
                n = len(body) - protocol.HEADER.size - protocol.CRC.size
                if len(body) < 6 or body[1] != protocol.Hello.TYPE or n < 4 or (hello_bytes and n != hello_bytes):
                    continue
                os.write(master, _info_frame(payload, struct.unpack_from("<H", body, 2)[0]))

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    return master, slave, stop


#: the first layout's INFO: this one's less wheel_limit_rad_s and supply_voltage_v
EARLIER = struct.pack("<IBBHIHHHfff", 0x3CDE434A, 1, 0, 0, 6400, 200, 100, 200, 0.0127, 0.1573, 0.0)
#: the second's: INFO as it is today, TELEMETRY without command_ticks
PREVIOUS = struct.pack("<IBBHIHHHfffff", 0x98853A32, 0, 5, 0, 6400, 200, 100, 200, 0.0127, 0.1573, 0.0, 9.9, 12.0)


@pytest.mark.parametrize("case", ["earlier", "previous", "newer"])
def test_a_robot_of_another_layout_gets_one_line_naming_both_hashes(case):
    if case == "earlier":
        payload, hello = EARLIER, 4
    elif case == "previous":
        payload, hello = PREVIOUS, 4
    else:  # a layout this host has never seen, with fields appended: its hash unknown here
        payload, hello = struct.pack("<I", 0x12345678) + PREVIOUS[4:] + struct.pack("<II", 7, 1), None
    master, slave, stop = _scripted_robot(payload, hello)
    try:
        r = subprocess.run([*TWIN, "hil", "line", "--port", os.ttyname(slave), "--duration", "1"],
                           capture_output=True, text=True, timeout=60)
    finally:
        stop.set()
        os.close(slave)
        os.close(master)
    err = r.stderr.strip()
    assert r.returncode == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert f"{protocol.LAYOUT_HASH:#010x}" in err and f"{protocol.Info.LAYOUT.size}-byte INFO" in err
    if case == "earlier":
        assert "an earlier protocol layout than this host" in err and "0x3cde434a (30-byte INFO)" in err
        assert "reflash the robot" in err
    elif case == "previous":
        assert "an earlier protocol layout than this host" in err and "0x98853a32 (38-byte INFO)" in err
        assert "HELLO without a nonce" in err and "reflash the robot" in err
    else:
        assert "0x12345678 (46-byte INFO)" in err and "update this host" in err
    assert "no answer to HELLO" not in err


def test_the_table_of_earlier_layouts_is_the_documents():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text()
    for h, layout in protocol.EARLIER_LAYOUTS.items():
        assert f"| `{h:#010x}` | {layout.size(protocol.Info)} | {layout.size(protocol.Telemetry)} |" in text, h
    assert (f"| `{protocol.LAYOUT_HASH:#010x}` | {protocol.Info.LAYOUT.size} | {protocol.Telemetry.LAYOUT.size} "
            "| this one") in text


def _hash_of(messages: dict[int, tuple[str, list[str]]]) -> int:
    """The layout hash by docs/protocol.md's rule, written out here as the test's oracle:
    CRC-32 of each message's name, type, struct format and field names, by type."""
    import zlib

    names = {m.TYPE: m.NAME for m in protocol.MESSAGES.values()}
    text = ";".join(f"{names[t]}:{t:#04x}:{fmt}:{','.join(fs)}" for t, (fmt, fs) in sorted(messages.items()))
    return zlib.crc32(f"v{protocol.PROTOCOL_VERSION};{text}".encode())


def test_every_earlier_layout_is_this_one_cut_short():
    """How the protocol grows: fields are only appended. Each earlier layout's hash is
    today's messages with the row's messages cut to the fields they had; a field moved,
    retyped or renamed since would change it. Today's hash, by the same rule, is the C
    core's too (firmware/core/fw_limits.h)."""
    from dataclasses import fields
    from pathlib import Path

    today = {m.TYPE: (m.LAYOUT.format, [f.name for f in fields(m)]) for m in protocol.MESSAGES.values()}
    assert _hash_of(today) == protocol.LAYOUT_HASH
    limits = (Path(__file__).resolve().parents[2] / "firmware" / "core" / "fw_limits.h").read_text()
    assert f"#define FW_LAYOUT_HASH {protocol.LAYOUT_HASH:#010x}UL" in limits
    for h, layout in protocol.EARLIER_LAYOUTS.items():
        cut = {t: (fmt[:1 + layout.cut.get(t, len(fs))], fs[:layout.cut.get(t, len(fs))])
               for t, (fmt, fs) in today.items()}
        assert _hash_of(cut) == h, f"{h:#010x}"
        assert all(0 < n < len(today[t][1]) for t, n in layout.cut.items()), "a cut row cuts something"
    assert len(set(protocol.EARLIER_LAYOUTS) | {protocol.LAYOUT_HASH}) == len(protocol.EARLIER_LAYOUTS) + 1


def _as_recorded_in(session, out, layout_hash: int) -> None:
    """The session as a robot and host of an earlier layout recorded it: each frame cut to
    the fields that layout had (its CRC made again), INFO's hash and the header's its, in
    the session format of then (format 1: no end record)."""
    from hil.session import END, EVENT, FORMAT_1, MAGIC, RX, SessionWriter, read_session

    layout = protocol.EARLIER_LAYOUTS[layout_hash]
    meta, records, _ = read_session(session)
    with SessionWriter(out, meta={**meta, "layout_hash": layout_hash}, t0=0.0) as w:
        for kind, t, data in records:
            if kind == EVENT:
                w.event(t, data)
                continue
            if kind == END:
                continue
            cls = protocol.MESSAGES[data[1]]
            payload = data[protocol.HEADER.size:-protocol.CRC.size][:layout.size(cls)]
            if cls is protocol.Info:
                payload = struct.pack("<I", layout_hash) + payload[4:]
            body = data[:protocol.HEADER.size] + payload
            body += protocol.CRC.pack(protocol.crc16(body))
            (w.rx if kind == RX else w.tx)(t, body)
    out.write_bytes(FORMAT_1 + out.read_bytes()[len(MAGIC):])


def test_a_session_of_the_earlier_layout_replays(tmp_path):
    """A session recorded in either earlier layout replays: the law's run is the session's
    to the bit (the first layout's supply, which its INFO did not say, from the robot
    file), and the shadow runs on the earlier alignment, its divergence reported."""
    import json

    import numpy as np

    from twin.cli import main

    session = tmp_path / "s.twinsession"
    assert main(["hil", "circle", "--duration", "3", "--speed", "5", "--record", str(session)]) == 0
    assert main(["replay", str(session), "--out", str(tmp_path / "today")]) == 0
    today = np.genfromtxt(tmp_path / "today" / "timeseries.csv", delimiter=",", names=True)
    for h in protocol.EARLIER_LAYOUTS:
        old = tmp_path / f"{h:x}.twinsession"
        _as_recorded_in(session, old, h)
        assert main(["replay", str(old), "--out", str(tmp_path / f"{h:x}")]) == 0
        got = np.genfromtxt(tmp_path / f"{h:x}" / "timeseries.csv", delimiter=",", names=True)
        assert len(got) == len(today) > 250
        for col in today.dtype.names:
            if col.startswith("div_") or col.endswith("_shadow"):
                continue
            assert np.array_equal(got[col], today[col], equal_nan=True), (f"{h:#010x}", col)
        shadow = json.loads((tmp_path / f"{h:x}" / "metrics.json").read_text())["shadow"]
        assert shadow["position_divergence_max_m"] < 0.01, shadow
