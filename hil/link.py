"""The host's serial link: pyserial underneath, the protocol's framing on top, one reader thread.

    with Link.open("/dev/ttyUSB0", baudrate=921600) as link:
        seq = link.send(Hello(LAYOUT_HASH))
        item = link.recv(timeout_s=0.5)          # (host time, Frame) or None
        link.stats()                              # counters, round-trip latency

The URL picks the transport (`serial_for_url`): a device (`/dev/ttyUSB0`, `/dev/pts/3`),
`socket://host:port`, `rfc2217://host:port`, `spy:///dev/ttyUSB0` (hex dump of the
traffic on stderr, for debugging), `loop://`. Devices are opened exclusively (a second
program on the same port is an error, not a garbled session) and, where the driver
offers it, in low-latency mode: FTDI and similar USB-serial chips hold received bytes
up to a 16 ms latency timer by default, which alone would cap the control loop near
60 Hz and add 16 ms of delay.

One thread reads the port: it blocks in `read()` for whatever is there, feeds the bytes
to the protocol `Decoder` (which copes with partial reads and garbage), timestamps each
frame on arrival, hands it to `on_receive` (the session recorder) and queues it. The
queue is bounded; when the consumer falls behind, the oldest frames are dropped and
counted (`queue_dropped`), since old telemetry is worth less than new. Loss is counted
from sequence numbers (`seq_gaps`), not from CRC failures alone: a frame lost whole
never fails a CRC. Sending happens on the caller's thread.
"""

from __future__ import annotations

import collections
import contextlib
import os
import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import serial

from hil.protocol import Decoder, Frame, Message, SeqCounter, encode, frame_body

DEFAULT_BAUD = 921600
HEAD_BYTES = 512


class LinkError(Exception):
    """The port cannot be opened, or went away."""


@dataclass
class LinkStats:
    frames_received: int
    frames_sent: int
    crc_failures: int
    resyncs: int
    seq_gaps: int
    bytes_dropped: int
    queue_dropped: int
    rtt_ms_median: float | None
    rtt_ms_max: float | None
    decoder: dict


def _is_device(url: str) -> bool:
    return "://" not in url


class Link:
    """An open link. Use `Link.open`; close with `close()` or a `with` block."""

    def __init__(self, port: serial.SerialBase, url: str, *, on_receive: Callable[[float, Frame], None] | None = None,
                 on_send: Callable[[float, bytes], None] | None = None, queue_size: int = 4096) -> None:
        self.port = port
        self.url = url
        self.decoder = Decoder()
        self.tx_seq = SeqCounter()
        self.rx_seq = SeqCounter()
        self.on_receive = on_receive
        self.on_send = on_send
        self._queue: collections.deque[tuple[float, Frame]] = collections.deque(maxlen=queue_size)
        self._cond = threading.Condition()
        self.queue_dropped = 0
        self.frames_sent = 0
        self.rtt_s: collections.deque[float] = collections.deque(maxlen=10_000)
        self.error: str | None = None  # why the reader stopped, if the port went away
        #: the bytes heard before the first whole frame (at most HEAD_BYTES), for the host to
        #: tell another dialect from silence when the handshake fails (hil.sniff); None after
        self.head: bytearray | None = bytearray()
        self._closing = False
        self._write_lock = threading.Lock()
        self._reader = threading.Thread(target=self._read_loop, name=f"link-reader {url}", daemon=True)
        self._reader.start()

    @classmethod
    def open(cls, url: str, *, baudrate: int = DEFAULT_BAUD, **kwargs) -> Link:
        opts: dict = {"baudrate": baudrate, "timeout": 0.05, "write_timeout": 1.0}
        if _is_device(url):
            if not os.path.exists(url):
                raise LinkError(f"serial port {url} does not exist")
            opts["exclusive"] = True
        try:
            port = serial.serial_for_url(url, **opts)
        except (serial.SerialException, OSError, ValueError) as e:
            raise LinkError(f"cannot open serial port {url}: {_reason(e)}") from None
        if _is_device(url) and hasattr(port, "set_low_latency_mode"):
            # not a USB-serial driver (a pty, a UART): nothing to lower
            with contextlib.suppress(OSError, ValueError, AttributeError):
                port.set_low_latency_mode(True)
        with contextlib.suppress(serial.SerialException, OSError):
            port.reset_input_buffer()
        return cls(port, url, **kwargs)

    # sending -----------------------------------------------------------------------

    def send(self, message: Message) -> int:
        """Encode and write one frame; returns its sequence number. Raises LinkError."""
        seq = self.tx_seq.take()
        body = frame_body(message, seq)
        wire = encode(message, seq)
        with self._write_lock:
            # recorded before it goes out: a reply to it is received, and recorded, after
            # it, so a replay meets the frames in an order the robot's answers can follow
            if self.on_send is not None:
                self.on_send(time.perf_counter(), body)
            try:
                self.port.write(wire)
            except (serial.SerialException, OSError) as e:
                self.error = self.error or f"write failed: {_reason(e)}"
                raise LinkError(f"serial port {self.url}: {self.error}") from None
        self.frames_sent += 1
        return seq

    def write_raw(self, data: bytes) -> None:
        """Bytes as they are, outside the framing: the other dialect's probe (hil.sniff)."""
        with self._write_lock:
            try:
                self.port.write(data)
            except (serial.SerialException, OSError) as e:
                self.error = self.error or f"write failed: {_reason(e)}"
                raise LinkError(f"serial port {self.url}: {self.error}") from None

    # receiving ---------------------------------------------------------------------

    def _read_loop(self) -> None:
        port, dec = self.port, self.decoder
        while not self._closing:
            try:
                # what has arrived, or block (up to the timeout) for the next byte
                data = port.read(port.in_waiting or 1)
            except (serial.SerialException, OSError, TypeError, AttributeError) as e:
                if not self._closing:
                    self.error = f"read failed: {_reason(e)}"
                break
            if not data:
                continue
            t = time.perf_counter()
            frames = dec.feed(data)
            if not frames:
                head = self.head
                if head is not None and len(head) < HEAD_BYTES:
                    head += data[: HEAD_BYTES - len(head)]
                continue
            self.head = None
            with self._cond:
                # recorded and queued under one lock: `mark` cuts both streams at one point
                for f in frames:
                    self.rx_seq.saw(f.seq)
                    if self.on_receive is not None:
                        self.on_receive(t, f)
                    if len(self._queue) == self._queue.maxlen:
                        self.queue_dropped += 1
                    self._queue.append((t, f))
                self._cond.notify()
        with self._cond:
            self._cond.notify_all()

    def recv(self, timeout_s: float) -> tuple[float, Frame] | None:
        """The next frame with its arrival time (perf_counter s), or None on timeout or
        when the port went away (then `error` says why)."""
        with self._cond:
            if not self._queue:
                self._cond.wait_for(lambda: self._queue or not self._reader.is_alive(), timeout=timeout_s)
            if self._queue:
                return self._queue.popleft()
        return None

    def newer_waiting(self, message_type: type[Message]) -> bool:
        """Whether a frame of this type is queued: the host, behind, answers the newest."""
        with self._cond:
            return any(type(f.message) is message_type for _, f in self._queue)

    def mark(self, note: Callable[[], None]) -> None:
        """Forget the queued frames and call `note` (which writes a session event) with
        the reader held off, so every frame recorded after the note is one the host will
        see, and none recorded before it: how a replay knows which frames were acted on."""
        with self._cond:
            self._queue.clear()
            note()

    @property
    def alive(self) -> bool:
        return self._reader.is_alive() and self.error is None

    # ending ------------------------------------------------------------------------

    def close(self) -> None:
        self._closing = True
        with contextlib.suppress(AttributeError, serial.SerialException, OSError):
            self.port.cancel_read()
        self._reader.join(timeout=1.0)
        with contextlib.suppress(serial.SerialException, OSError):
            self.port.close()

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def stats(self) -> LinkStats:
        s = self.decoder.stats
        rtt = [x * 1e3 for x in self.rtt_s]
        return LinkStats(
            frames_received=s.frames, frames_sent=self.frames_sent, crc_failures=s.crc_failures,
            resyncs=s.resyncs, seq_gaps=self.rx_seq.gaps, bytes_dropped=s.bytes_dropped,
            queue_dropped=self.queue_dropped,
            rtt_ms_median=statistics.median(rtt) if rtt else None, rtt_ms_max=max(rtt) if rtt else None,
            decoder=s.as_dict(),
        )


def _reason(e: BaseException) -> str:
    text = getattr(e, "strerror", None) or str(e) or type(e).__name__
    return text.strip().splitlines()[0] if text.strip() else type(e).__name__
