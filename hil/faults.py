"""Faults on a port's byte stream, for testing: the emulator's port wrapped, as pyserial's
`spy://` wraps a port to watch it.

    port = FaultyPort(RawPort(), Faults(drop=0.01, jitter_ms=5.0), rng=rng, clock=armed_for_s, label=seq_of)
    port.write(wire)            # faults out; delayed frames wait
    data = port.read()          # faults in
    port.poll()                 # releases the delayed frames that are due; returns those lost to a full buffer
    port.injected               # everything done, frame by frame

It decodes nothing: a frame is what stands between 0x00 delimiters on the wire (COBS
guarantees no 0x00 inside one), so a fault acts on whole frames without knowing the
protocol. What it does, each seeded from `rng`:
- `drop`, `corrupt`: each frame, each way, with these probabilities, from the start
  (a handshake meets them too: the host retries HELLO). A corrupted frame has one bit
  flipped in one byte, never making a 0x00, so it stays one frame and the receiver's
  count of rejected frames can be held to the count injected; `label(frame)` names
  each dropped or corrupted outgoing frame (the emulator passes its sequence number).
- `latency_ms`, `jitter_ms`: each outgoing frame waits latency + uniform(0, jitter);
  never released before the one ahead of it (a line delays, it does not reorder).
- `silent_at_s`: from then on (s after the robot's first arming: `clock()`; a robot
  nobody has armed yet has no such fault, however slowly the host starts) nothing
  goes out.
- `garbage_at_s`: from then on each outgoing frame is replaced by random bytes of its
  length.
- `close_at_s`: from then on the port reads as closed for good (`PortClosed`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class PortGone(Exception):
    """The port went away (it may come back: a device path is reopened)."""


class PortClosed(PortGone):
    """The port is closed for good (the close fault): the emulator ends."""


@dataclass(frozen=True)
class Faults:
    drop: float = 0.0
    corrupt: float = 0.0
    latency_ms: float = 0.0
    jitter_ms: float = 0.0  # a further uniform [0, jitter] delay of each outgoing frame
    silent_at_s: float | None = None
    close_at_s: float | None = None
    garbage_at_s: float | None = None  # from then on, random bytes instead of frames


@dataclass
class Injected:
    """What the faults did. `out` is robot to host, `in` host to robot."""

    telemetry_sent: int = 0  # counted by the emulator: frames of its own making
    frames_sent: int = 0
    dropped: int = 0
    corrupted: int = 0
    overruns: int = 0  # frames a full buffer refused while a host was there (TELEMETRY's count)
    unread_while_no_host: int = 0  # frames a full buffer refused with no host there to read
    dropped_out_seqs: list[int] = field(default_factory=list)
    corrupted_out_seqs: list[int] = field(default_factory=list)
    frames_in: int = 0
    dropped_in: int = 0
    corrupted_in: int = 0
    #: the host's frames dropped or garbled, by `label` (a fault on the last frames
    #: cannot show as a gap at the robot: no frame follows it)
    dropped_in_seqs: list[int] = field(default_factory=list)
    corrupted_in_seqs: list[int] = field(default_factory=list)
    garbage_bytes: int = 0
    silenced_bytes: int = 0


def flip_nonzero(b: bytes, rng: np.random.Generator) -> bytes:
    """One bit flipped in one byte, never making a 0x00: a garbled frame stays one frame."""
    out = bytearray(b)
    i = int(rng.integers(0, len(out)))
    for bit in rng.permutation(8):
        v = out[i] ^ (1 << int(bit))
        if v:
            out[i] = v
            break
    return bytes(out)


def _frames(data: bytes) -> list[bytes]:
    return [r for r in data.split(b"\x00") if r]


class FaultyPort:
    """A port (`read`, `write`, `fd`, `path`, `device_path`, `reopen`, `close`) with
    faults on its byte stream. With no faults set it passes bytes through unchanged."""

    def __init__(self, port: Any, faults: Faults, *, rng: np.random.Generator,
                 clock: Callable[[], float | None], label: Callable[[bytes], Any] = lambda wire: None) -> None:
        self.port = port
        self.faults = faults
        self.rng = rng
        self.clock = clock
        self.label = label
        self.injected = Injected()
        self._in_buf = bytearray()
        self._delayed: list[tuple[float, bytes]] = []
        self._last_release = 0.0

    # the wrapped port's own attributes, as it has them now (a reopen changes fd)
    @property
    def fd(self) -> int:
        return self.port.fd

    @property
    def path(self) -> str:
        return self.port.path

    @property
    def device_path(self) -> str | None:
        return self.port.device_path

    def reopen(self) -> bool:
        return self.port.reopen()

    def close(self) -> None:
        self.port.close()

    def _past(self, at_s: float | None) -> bool:
        since = self.clock()
        return at_s is not None and since is not None and since >= at_s

    # in ----------------------------------------------------------------------------------

    def read(self) -> bytes:
        if self._past(self.faults.close_at_s):
            raise PortClosed("closed by the close fault")
        data = self.port.read()
        f = self.faults
        if not data or not (f.drop or f.corrupt):
            return data
        self._in_buf += data
        runs = self._in_buf.split(b"\x00")
        self._in_buf = bytearray(runs.pop())  # the unfinished tail waits for its delimiter
        out = bytearray()
        inj = self.injected
        for run in runs:
            if not run:
                continue
            inj.frames_in += 1
            if f.drop and self.rng.random() < f.drop:
                inj.dropped_in += 1
                inj.dropped_in_seqs.append(self.label(bytes(run)))
                continue
            if f.corrupt and self.rng.random() < f.corrupt:
                inj.corrupted_in += 1
                inj.corrupted_in_seqs.append(self.label(bytes(run)))
                run = flip_nonzero(run, self.rng)
            out += b"\x00" + run + b"\x00"
        return bytes(out)

    # out ---------------------------------------------------------------------------------

    def write(self, data: bytes) -> bool:
        """False when the wrapped port's buffer is full (nobody reading): that frame is lost."""
        f, inj = self.faults, self.injected
        if self._past(f.silent_at_s):
            inj.silenced_bytes += len(data)
            return True
        if self._past(f.garbage_at_s):
            inj.garbage_bytes += len(data)
            return self.port.write(self.rng.integers(0, 256, len(data), dtype=np.uint8).tobytes())
        ok = True
        for run in _frames(data):
            wire = b"\x00" + run + b"\x00"
            inj.frames_sent += 1
            if f.drop and self.rng.random() < f.drop:
                inj.dropped += 1
                inj.dropped_out_seqs.append(self.label(wire))
                continue
            if f.corrupt and self.rng.random() < f.corrupt:
                inj.corrupted += 1
                inj.corrupted_out_seqs.append(self.label(wire))
                wire = b"\x00" + flip_nonzero(run, self.rng) + b"\x00"
            if f.latency_ms > 0 or f.jitter_ms > 0:
                delay = (f.latency_ms + f.jitter_ms * self.rng.random()) * 1e-3
                release = max(self._last_release, time.perf_counter() + delay)
                self._last_release = release
                self._delayed.append((release, wire))
                continue
            ok = self.port.write(wire) and ok
        return ok

    def poll(self) -> int:
        """Write the delayed frames that are due; returns how many a full buffer refused."""
        lost = 0
        now = time.perf_counter()
        while self._delayed and self._delayed[0][0] <= now:
            if not self.port.write(self._delayed.pop(0)[1]):
                lost += 1
        return lost

    @property
    def waiting(self) -> int:
        """Frames delayed and not yet released."""
        return len(self._delayed)
