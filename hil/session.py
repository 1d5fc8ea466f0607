"""Session files: every frame a HIL run sent and received, appended as it happens.

    with SessionWriter(Path("runs/s.twinsession"), meta={...}) as w:
        w.rx(t, frame.body); w.tx(t, body); w.event(t, {"kind": "gap", ...})
        w.end(t, "completed")
    meta, records, torn = read_session(Path("runs/s.twinsession"))

Layout: the line `TWIN-SESSION 2\\n`, then records, each `kind u8 | t f64 | length u32 |
data`, little-endian; `t` is host time in seconds since the session began
(`time.perf_counter` based), `data` is a frame body (header | payload | crc, as on the
wire before COBS) for RX and TX, or UTF-8 JSON for META, EVENT and END. The first record
is META; the last is END, which says how the run ended (`OUTCOMES`). Each record is
written with one `write` and flushed, so after a crash, a kill -9 or an unplug the file
is readable up to its last whole record. A file without its END record is torn, wherever
it was cut (mid-record or between two records), and reads as far as it goes. Format 1,
which had no END record, is read too: torn there means cut inside a record.
Thread-safe: the link's reader thread writes RX records while the host loop writes TX ones.
"""

from __future__ import annotations

import json
import struct
import threading
from pathlib import Path
from typing import Any

MAGIC = b"TWIN-SESSION 2\n"
FORMAT_1 = b"TWIN-SESSION 1\n"  # before END records: still read
RECORD = struct.Struct("<BdI")
META, RX, TX, EVENT, END = 1, 2, 3, 4, 5
KINDS = {META: "meta", RX: "rx", TX: "tx", EVENT: "event", END: "end"}
#: how a run ended, as its END record says
OUTCOMES = {
    "completed": "the run completed",
    "interrupted": "the run was interrupted (Ctrl-C or a signal)",
    "link_lost": "the link to the robot was lost",
    "refused": "the run was refused (bad input, or a robot it cannot drive)",
    "failed": "the host failed",
}
MAX_RECORD = 1 << 20


class SessionError(ValueError):
    """Not a session file, another format version, or a broken record."""


class SessionWriter:
    def __init__(self, path: Path, *, meta: dict[str, Any], t0: float) -> None:
        self.path = Path(path)
        self.t0 = t0
        self._lock = threading.Lock()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.heard = False  # an RX record written: the robot spoke
        self._f = open(self.path, "wb")  # noqa: SIM115 - held for the session, closed in close()
        self._f.write(MAGIC)
        self._write(META, t0, json.dumps(meta).encode())

    def _write(self, kind: int, t: float, data: bytes) -> None:
        rec = RECORD.pack(kind, t - self.t0, len(data)) + data
        with self._lock:
            if self._f.closed:
                return
            self._f.write(rec)
            self._f.flush()

    def rx(self, t: float, body: bytes) -> None:
        if body:  # a text dialect records an empty reply to a request that timed out
            self.heard = True
        self._write(RX, t, body)

    def discard_if_silent(self) -> None:
        """Remove the (closed) file if the robot never said anything into it: a run that
        failed to connect leaves no session to be refused next time."""
        if not self.heard and self._f.closed:
            self.path.unlink(missing_ok=True)

    def tx(self, t: float, body: bytes) -> None:
        self._write(TX, t, body)

    def end(self, t: float, outcome: str, text: str = "") -> None:
        """The last record: how the run ended (a key of OUTCOMES) and why, in a line."""
        assert outcome in OUTCOMES, outcome
        self._write(END, t, json.dumps({"outcome": outcome, "text": text}).encode())

    def event(self, t: float, what: dict[str, Any]) -> None:
        self._write(EVENT, t, json.dumps(what).encode())

    def close(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.close()

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_session(path: Path) -> tuple[dict[str, Any], list[tuple[int, float, bytes | dict]], bool]:
    """(meta, [(kind, t, data)], torn), END among the records where the file has it.
    Raises SessionError on a file that is not a session of a format this twin reads."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise SessionError(f"cannot read session file {path}: {e.strerror}") from None
    has_end = raw.startswith(MAGIC)
    if not (has_end or raw.startswith(FORMAT_1)):
        if raw.startswith(b"TWIN-SESSION "):
            version = raw.split(b"\n", 1)[0].decode(errors="replace")
            raise SessionError(f"{path} is a session of another format ({version!r}); this twin reads "
                               f"{MAGIC.strip().decode()!r}")
        raise SessionError(f"{path} is not a twin session file")
    pos = len(MAGIC)
    records: list[tuple[int, float, bytes | dict]] = []
    truncated = False
    while pos < len(raw):
        if pos + RECORD.size > len(raw):
            truncated = True
            break
        kind, t, n = RECORD.unpack_from(raw, pos)
        if kind not in KINDS or n > MAX_RECORD:
            raise SessionError(f"{path}: broken record at byte {pos}")
        start, end = pos + RECORD.size, pos + RECORD.size + n
        if end > len(raw):
            truncated = True
            break
        data = raw[start:end]
        if kind in (META, EVENT, END):
            try:
                records.append((kind, t, json.loads(data)))
            except ValueError:
                raise SessionError(f"{path}: broken record at byte {pos}") from None
        else:
            records.append((kind, t, data))
        pos = end
    if not records or records[0][0] != META:
        raise SessionError(f"{path} has no session header record")
    meta = records[0][2]
    assert isinstance(meta, dict)
    if has_end and records[-1][0] != END:
        truncated = True  # cut between two records: still torn, as its END never came
    return meta, records[1:], truncated


def outcome(records) -> dict[str, Any] | None:
    """The END record's {"outcome", "text"}, or None (a torn file, or format 1)."""
    return records[-1][2] if records and records[-1][0] == END else None
