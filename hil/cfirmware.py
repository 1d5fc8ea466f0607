"""The C reference firmware (firmware/core) loaded through ctypes, behind the Python firmware's interface.

    fw = CFirmware(model_config(), telemetry_rate_hz=100)   # twin.firmwares.model_config
    fw.command(w_left, w_right, now_s=t)                 # as the paper's firmware (dspic)
    duty_l, duty_r = fw.tick(counts_l, counts_r, now_s=t)
    fw.receive(wire_bytes, now_s=t)                      # the UART: frames in ...
    out = fw.transmit()                                  # ... and frames out

`CFirmware` has the public surface of `twin.firmwares.dspic.DsPicFirmware` (`command`, `tick`,
`set_gains`, `reset`, `measured_rad_s`, `duty`, `counts`, `armed`, `watchdog_tripped`,
`saturated`, `status`, `config`, `last_command_s`, `ticks`), so a `twin.plant.Plant`
runs it unchanged; beside it, `receive` and `transmit` carry the wire protocol, which the
C core speaks itself (the Python firmware leaves that to `hil.emulator`).

How it behaves: the library is compiled from firmware/core on first use and cached
(`hil.cbuild`); with no C compiler, constructing a `CFirmware` (or calling
`load_library`) raises `CFirmwareUnavailable`, a `TwinError` with one line, and nothing
is imported or compiled before that. Each object owns one C state struct in memory
Python allocated (no C heap, nothing to close). The list attributes are copies read from
the C state on each access, not views. Times cross as integer microseconds,
`round(now_s * 1e6)`, the robot clock of the TELEMETRY frame; counts as wrapping i32.
Not thread-safe: one object, one thread, as one firmware has one main loop.
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import replace

from twin.errors import TwinError
from twin.firmwares.base import LastCountsDriver
from twin.firmwares.dspic import DsPicConfig

ENABLE = 1 << 0
ARM = 1 << 1


class CFirmwareUnavailable(TwinError):
    """The C firmware cannot run here: no C compiler, or its build failed."""


class _Config(ctypes.Structure):
    # fw_config_t, field for field; fw_sizeof_config() checks the layout at load
    _fields_ = [
        ("encoder_cpr", ctypes.c_uint32), ("rate_hz", ctypes.c_uint16), ("telemetry_every", ctypes.c_uint16),
        ("watchdog_us", ctypes.c_uint32), ("kp", ctypes.c_float), ("ki", ctypes.c_float), ("kd", ctypes.c_float),
        ("wheel_limit_rad_s", ctypes.c_float), ("supply_voltage_v", ctypes.c_float),
    ]


#: fw_rx_stats_t: hil.protocol.DecoderStats's fields, in its order
RX_STATS_FIELDS = ("frames", "bytes_in", "bytes_dropped", "oversize", "cobs_errors", "crc_failures",
                   "version_mismatch", "unknown_type", "bad_length", "resyncs")


class _RxStats(ctypes.Structure):
    _fields_ = [(name, ctypes.c_uint32) for name in RX_STATS_FIELDS]


_LIB: ctypes.CDLL | None = None


def load_library() -> ctypes.CDLL:
    """The core's shared library, built on first use; raises CFirmwareUnavailable."""
    global _LIB  # one loaded library per process, as the dynamic loader has anyway
    if _LIB is not None:
        return _LIB
    from hil.cbuild import BuildFailed, CompilerMissing, build_shared

    try:
        path = build_shared()
    except (CompilerMissing, BuildFailed) as e:
        raise CFirmwareUnavailable(str(e)) from None
    lib = ctypes.CDLL(str(path))
    st, u8p, f32p = ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint8), ctypes.POINTER(ctypes.c_float)
    sig = {
        "fw_init": (ctypes.c_int, [st, ctypes.POINTER(_Config)]),
        "fw_reset": (None, [st]),
        "fw_rx_bytes": (ctypes.c_size_t, [st, ctypes.c_char_p, ctypes.c_size_t, ctypes.c_uint64]),
        "fw_overrun": (None, [st, ctypes.c_uint32]),
        "fw_tick": (None, [st, ctypes.c_int32, ctypes.c_int32, ctypes.c_uint64, f32p, f32p]),
        "fw_command": (None, [st, ctypes.c_float, ctypes.c_float, ctypes.c_uint8, ctypes.c_uint64]),
        "fw_set_gains": (ctypes.c_uint8, [st, ctypes.c_float, ctypes.c_float, ctypes.c_float]),
        "fw_sync_telemetry": (None, [st]),
        "fw_send_telemetry": (ctypes.c_int, [st, ctypes.c_uint64]),
        "fw_tx_take": (ctypes.c_size_t, [st, u8p, ctypes.c_size_t]),
        "fw_tx_pending": (ctypes.c_size_t, [st]),
        "fw_status": (ctypes.c_uint16, [st]),
        "fw_armed": (ctypes.c_int, [st]),
        "fw_watchdog_tripped": (ctypes.c_int, [st]),
        "fw_saturated": (ctypes.c_int, [st, ctypes.c_int]),
        "fw_measured": (ctypes.c_float, [st, ctypes.c_int]),
        "fw_duty": (ctypes.c_float, [st, ctypes.c_int]),
        "fw_setpoint": (ctypes.c_float, [st, ctypes.c_int]),
        "fw_counts": (ctypes.c_int32, [st, ctypes.c_int]),
        "fw_ticks": (ctypes.c_uint32, [st]),
        "fw_last_command_us": (ctypes.c_int, [st, ctypes.POINTER(ctypes.c_uint64)]),
        "fw_streaming": (ctypes.c_int, [st]),
        "fw_arm_seen": (ctypes.c_int, [st]),
        "fw_stale_commands": (ctypes.c_uint32, [st]),
        "fw_commands_applied": (ctypes.c_uint32, [st]),
        "fw_overruns": (ctypes.c_uint32, [st]),
        "fw_dropped_frames": (ctypes.c_uint32, [st]),
        "fw_rx_stats": (None, [st, ctypes.POINTER(_RxStats)]),
        "fw_gains": (None, [st, f32p, f32p, f32p]),
        "fw_pid_state": (None, [st, ctypes.c_int, f32p, f32p, f32p]),
        "fw_sizeof_state": (ctypes.c_size_t, []),
        "fw_sizeof_config": (ctypes.c_size_t, []),
        "fw_crc16": (ctypes.c_uint16, [ctypes.c_char_p, ctypes.c_size_t]),
        "fw_cobs_encode": (ctypes.c_size_t, [ctypes.c_char_p, ctypes.c_size_t, u8p]),
        "fw_cobs_decode": (ctypes.c_int, [u8p, ctypes.c_size_t]),
    }
    for name, (res, args) in sig.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args
    if lib.fw_sizeof_config() != ctypes.sizeof(_Config):
        raise CFirmwareUnavailable(f"the C firmware's fw_config_t is {lib.fw_sizeof_config()} bytes, "
                                   f"hil/cfirmware.py mirrors {ctypes.sizeof(_Config)}: rebuild both from one tree")
    _LIB = lib
    return lib


def _us(now_s: float) -> int:
    return max(0, round(now_s * 1e6))


def _i32(n: int) -> int:
    return ((int(n) + 2**31) % 2**32) - 2**31



class CFirmware:
    """The C core as a `twin.firmwares.dspic.DsPicFirmware`, plus the wire (`receive`, `transmit`).

    `telemetry_rate_hz` (default: the firmware rate) must divide `config.rate_hz`;
    `wheel_limit_rad_s` is the range rule's clamp. Both, and the rates, must be whole
    numbers of Hz as INFO carries them."""

    def __init__(self, config: DsPicConfig, *, telemetry_rate_hz: float | None = None,
                 wheel_limit_rad_s: float = 9.9) -> None:
        lib = self._lib = load_library()
        rate = config.rate_hz
        if not (float(rate).is_integer() and 1 <= rate <= 65535):
            raise ValueError(f"the C firmware's rate_hz must be a whole number of Hz in 1..65535, got {rate:g}")
        tel = rate if telemetry_rate_hz is None else telemetry_rate_hz
        every = rate / tel if tel > 0 else math.inf
        if not (math.isfinite(every) and every >= 1 and abs(every - round(every)) < 1e-9 and round(every) <= 65535):
            raise ValueError(f"telemetry_rate_hz must divide the firmware rate, got {tel:g} Hz for {rate:g} Hz")
        if not (math.isfinite(wheel_limit_rad_s) and wheel_limit_rad_s > 0):
            raise ValueError(f"wheel_limit_rad_s must be > 0, got {wheel_limit_rad_s:g}")
        self.config = config
        self.telemetry_rate_hz = rate / round(every)
        self.wheel_limit_rad_s = wheel_limit_rad_s
        self._cfg = _Config(encoder_cpr=config.encoder_cpr, rate_hz=round(rate), telemetry_every=round(every),
                            watchdog_us=round(config.watchdog_s * 1e6), kp=config.kp, ki=config.ki, kd=config.kd,
                            wheel_limit_rad_s=wheel_limit_rad_s, supply_voltage_v=config.supply_voltage_v)
        self._mem = ctypes.create_string_buffer(lib.fw_sizeof_state())
        self._st = ctypes.cast(self._mem, ctypes.c_void_p)
        if lib.fw_init(self._st, ctypes.byref(self._cfg)) != 0:
            raise ValueError(f"the C firmware refused its configuration {config}")
        self._dl, self._dr = ctypes.c_float(), ctypes.c_float()
        self._pdl, self._pdr = ctypes.byref(self._dl), ctypes.byref(self._dr)
        self._tx = (ctypes.c_uint8 * 4096)()
        self._measured, self._duty = [0.0, 0.0], [0.0, 0.0]

    # the firmware plug-in interface (twin.firmwares) ------------------------------------

    kind = "c"
    n = None

    def gains(self) -> dict[str, float]:
        c = self.config
        return {"kp": c.kp, "ki": c.ki, "kd": c.kd}

    def host_driver(self) -> LastCountsDriver:
        return LastCountsDriver(self)

    def reset(self) -> None:
        self._lib.fw_reset(self._st)
        self._refresh()

    def set_gains(self, kp: float, ki: float, kd: float) -> None:
        """New gains from the next tick; raises ValueError for gains not finite or < 0."""
        if self._lib.fw_set_gains(self._st, kp, ki, kd) != 0:
            raise ValueError(f"PID gains must be finite and >= 0, got kp={kp:g}, ki={ki:g}, kd={kd:g}")
        self.config = replace(self.config, kp=float(ctypes.c_float(kp).value), ki=float(ctypes.c_float(ki).value),
                              kd=float(ctypes.c_float(kd).value))

    def command(self, w_left: float, w_right: float, *, now_s: float, arm: bool = True, enable: bool = True) -> None:
        flags = (ENABLE if enable else 0) | (ARM if arm else 0)
        self._lib.fw_command(self._st, w_left, w_right, flags, _us(now_s))
        if not enable:
            self._refresh()  # a stop zeroes the duty at once

    def tick(self, counts_left: int, counts_right: int, *, now_s: float) -> tuple[float, float]:
        self._lib.fw_tick(self._st, _i32(counts_left), _i32(counts_right), _us(now_s), self._pdl, self._pdr)
        self._refresh()
        return self._dl.value, self._dr.value

    @property
    def measured_rad_s(self) -> list[float]:
        """A live two-element view, as the plug-in interface has it (the sim binds it once):
        refreshed by every call that changes it."""
        return self._measured

    @property
    def duty(self) -> list[float]:
        """A live two-element view, as `measured_rad_s`."""
        return self._duty

    def _refresh(self) -> None:
        lib, st, m, d = self._lib, self._st, self._measured, self._duty
        m[0], m[1] = lib.fw_measured(st, 0), lib.fw_measured(st, 1)
        d[0], d[1] = lib.fw_duty(st, 0), lib.fw_duty(st, 1)

    @property
    def setpoint_rad_s(self) -> list[float]:
        return [self._lib.fw_setpoint(self._st, 0), self._lib.fw_setpoint(self._st, 1)]

    @property
    def counts(self) -> list[int]:
        return [self._lib.fw_counts(self._st, 0), self._lib.fw_counts(self._st, 1)]

    @property
    def saturated(self) -> list[bool]:
        return [bool(self._lib.fw_saturated(self._st, 0)), bool(self._lib.fw_saturated(self._st, 1))]

    @property
    def armed(self) -> bool:
        return bool(self._lib.fw_armed(self._st))

    @property
    def watchdog_tripped(self) -> bool:
        return bool(self._lib.fw_watchdog_tripped(self._st))

    @property
    def status(self) -> int:
        """ARMED, WATCHDOG, SAT_LEFT, SAT_RIGHT; TELEMETRY adds COMMAND_REJECTED."""
        return int(self._lib.fw_status(self._st))

    @property
    def ticks(self) -> int:
        return int(self._lib.fw_ticks(self._st))

    @property
    def last_command_s(self) -> float | None:
        v = ctypes.c_uint64()
        return None if self._lib.fw_last_command_us(self._st, ctypes.byref(v)) != 0 else v.value * 1e-6

    # the wire ----------------------------------------------------------------------------

    def receive(self, data: bytes, now_s: float) -> int:
        """Bytes from the host, any chunking; returns the frames accepted. Answers (INFO,
        GAINS_ACK, PONG) wait in the transmit buffer."""
        n = int(self._lib.fw_rx_bytes(self._st, bytes(data), len(data), _us(now_s)))
        if n:
            self._refresh()  # a COMMAND without ENABLE zeroes the duty at once
        return n

    def transmit(self) -> bytes:
        """Every byte the firmware has queued for the UART (whole frames), oldest first."""
        out = bytearray()
        while True:
            n = self._lib.fw_tx_take(self._st, self._tx, len(self._tx))
            if n == 0:
                return bytes(out)
            out += bytes(self._tx[:n])

    def sync_telemetry(self) -> None:
        """Make the next tick a telemetry tick (after a boot sample that is not a tick)."""
        self._lib.fw_sync_telemetry(self._st)

    def overrun(self, n: int = 1) -> None:
        """The board lost n received bytes, or n frames it could not send: TELEMETRY's overruns."""
        self._lib.fw_overrun(self._st, n)

    @property
    def streaming(self) -> bool:
        return bool(self._lib.fw_streaming(self._st))

    @property
    def arm_seen(self) -> bool:
        """Some applied COMMAND has carried ARM since this firmware started."""
        return bool(self._lib.fw_arm_seen(self._st))

    @property
    def stale_commands(self) -> int:
        return int(self._lib.fw_stale_commands(self._st))

    @property
    def commands_applied(self) -> int:
        return int(self._lib.fw_commands_applied(self._st))

    @property
    def overruns(self) -> int:
        return int(self._lib.fw_overruns(self._st))

    @property
    def dropped_frames(self) -> int:
        """Frames dropped for any reason: TELEMETRY's crc_failures before its u16 wrap."""
        return int(self._lib.fw_dropped_frames(self._st))

    def pid_state(self, side: int) -> tuple[float, float, float]:
        """One wheel's PID state (0 left, 1 right): integral and filtered derivative terms
        (duty), and the last error (rad/s), as `controllers.pid.PIDState` holds them."""
        v = [ctypes.c_float() for _ in range(3)]
        self._lib.fw_pid_state(self._st, side, *(ctypes.byref(x) for x in v))
        return v[0].value, v[1].value, v[2].value

    @property
    def rx_stats(self) -> dict[str, int]:
        """The receiver's counts by reason, keyed as hil.protocol.DecoderStats.as_dict()."""
        s = _RxStats()
        self._lib.fw_rx_stats(self._st, ctypes.byref(s))
        return {name: int(getattr(s, name)) for name in RX_STATS_FIELDS}


def _make(config: DsPicConfig, *, n: int | None = None) -> CFirmware:
    if n is not None:
        raise CFirmwareUnavailable("the C firmware runs one robot (twin sim, the emulator, the shadow); "
                                   "a batch runs the paper's firmware, kind 'dspic', whose arithmetic it shares")
    return CFirmware(config)


def register() -> None:
    """The `twin.firmwares` entry point: the C core as firmware kind 'c', configured as the
    paper's firmware (the same protocol, gains and rates)."""
    from twin.firmwares import FIRMWARES, Kind
    from twin.firmwares import register as add

    add("c", Kind(CConfig, _make, from_model=FIRMWARES["dspic"].from_model))


class CConfig(DsPicConfig):
    """The paper's firmware's configuration, naming the C core as the kind that runs it."""

    kind = "c"
