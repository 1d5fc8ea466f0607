"""Session files: every frame a HIL run sent and received, appended as it happens.

    with SessionWriter(Path("runs/s.twinsession"), meta={...}) as w:
        w.rx(t, frame.body); w.tx(t, body); w.event(t, {"kind": "gap", ...})
    meta, records, truncated = read_session(Path("runs/s.twinsession"))

Layout: the line `TWIN-SESSION 1\\n`, then records, each `kind u8 | t f64 | length u32 |
data`, little-endian; `t` is host time in seconds since the session began
(`time.perf_counter` based), `data` is a frame body (header | payload | crc, as on the
wire before COBS) for RX and TX, or UTF-8 JSON for META and EVENT. The first record is
META. Each record is written with one `write` and flushed, so after a crash or an unplug
the file is readable up to its last whole record; a torn final record is reported
(`truncated`) and ignored. Thread-safe: the link's reader thread writes RX records while
the host loop writes TX ones.
"""

from __future__ import annotations

import json
import struct
import threading
from pathlib import Path
from typing import Any

MAGIC = b"TWIN-SESSION 1\n"
RECORD = struct.Struct("<BdI")
META, RX, TX, EVENT = 1, 2, 3, 4
KINDS = {META: "meta", RX: "rx", TX: "tx", EVENT: "event"}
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
    """(meta, [(kind, t, data)], truncated). Raises SessionError on a file that is not a
    session of this format."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise SessionError(f"cannot read session file {path}: {e.strerror}") from None
    if not raw.startswith(MAGIC):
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
        if kind in (META, EVENT):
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
    return meta, records[1:], truncated
