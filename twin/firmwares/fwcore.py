"""The C firmware core (firmware/core) as a library of this host, and its state struct in ctypes.

    lib = load()                      # None where it cannot run (`why_not` says why)
    st = FwState()                    # fw_state_t, field for field, in memory Python owns
    lib.fw_init(ctypes.byref(st), ctypes.byref(FwConfig(encoder_cpr=6400, rate_hz=200, ...)))
    st.measured[0], st.pid[1].integral, st.armed     # the state, read in place
    python -m twin.firmwares.fwcore   # builds it, prints the library's path

The library is fw.c, the code a board is flashed with, and fw_host.c, which a board never
needs: the layout tables this module's mirrors are held to at load (by field name and
offset), and `fw_tick_twin`, the tick in the signature the compiled plant calls. Built on
first use with the C compiler and cached (`twin.cbuild`: named after a hash of the sources,
the flags and the compiler, under `$XDG_CACHE_HOME/diffbot-twin`; `TWIN_FIRMWARE_CACHE`
overrides), so a changed source rebuilds and an unchanged one is not recompiled.

`load()` is None with no compiler, a failed build, a layout that does not match, or
`TWIN_NO_C=1` in the environment (everything then runs in Python: the paper's firmware
in `twin.firmwares.dspic`'s Python specification, the same numbers). `load(required=True)`
raises `CFirmwareUnavailable` instead, for what cannot run without C (firmware kind "c").
"""

from __future__ import annotations

import ctypes
import os
import sys
from pathlib import Path

import numpy as np

from twin.cbuild import BASE_CFLAGS, BuildFailed, CLibrary, CompilerMissing, find_compiler, layout_mismatch
from twin.errors import TwinError

__all__ = [
    "CORE",
    "LIBRARY",
    "SOURCES",
    "BuildFailed",
    "CFirmwareUnavailable",
    "CompilerMissing",
    "FwConfig",
    "FwPid",
    "FwRxStats",
    "FwState",
    "build_shared",
    "find_compiler",
    "load",
    "no_c",
    "numpy_view",
]


class CFirmwareUnavailable(TwinError):
    """The C firmware cannot run here: no C compiler, its build failed, or TWIN_NO_C."""


def _core_dir() -> Path:
    """The C core: installed, package data of this package (`twin/firmwares/c_core/`); in a
    source tree, the repository's `firmware/core/`."""
    here = Path(__file__).resolve().parent
    installed, source = here / "c_core", here.parents[1] / "firmware" / "core"
    return installed if (installed / "fw.c").is_file() else source


CORE = _core_dir()
#: the core's sources and headers, for every host library built from them (this one and
#: the compiled plant's, which links the same tick)
SOURCES = ("fw.c", "fw_host.c")
HEADERS = ("fw.h", "fw_limits.h")
LIBRARY = CLibrary("libdiffbot_fw", CORE, SOURCES, HEADERS, cflags=BASE_CFLAGS, link=("-lm",),
                   what="the C firmware")
#: FW_RX_RUN_MAX and FW_TX_CAP of fw_limits.h, as a host build has them (the layout check
#: at load would refuse a library built otherwise)
RX_RUN_MAX, TX_CAP = 64, 256


class _Pair:
    """Two wheels' values in C memory that compare and print as the list they stand for
    (the firmware interface's `duty == [0.0, 0.0]`)."""

    def __eq__(self, other: object) -> bool:
        try:
            return list(self) == list(other)  # type: ignore[call-overload]
        except TypeError:
            return NotImplemented

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return repr(list(self))  # type: ignore[call-overload]


class f32x2(_Pair, ctypes.c_float * 2):
    pass


class i32x2(_Pair, ctypes.c_int32 * 2):
    pass


class boolx2(_Pair, ctypes.c_bool * 2):
    pass


class FwConfig(ctypes.Structure):
    """fw_config_t."""

    _fields_ = [
        ("encoder_cpr", ctypes.c_uint32), ("rate_hz", ctypes.c_uint16), ("telemetry_every", ctypes.c_uint16),
        ("watchdog_us", ctypes.c_uint32), ("kp", ctypes.c_float), ("ki", ctypes.c_float), ("kd", ctypes.c_float),
        ("wheel_limit_rad_s", ctypes.c_float), ("supply_voltage_v", ctypes.c_float),
    ]


class FwPid(ctypes.Structure):
    """fw_pid_t: one wheel's PID state, as `controllers.pid.PIDState` holds it."""

    _fields_ = [("integral", ctypes.c_float), ("derivative", ctypes.c_float), ("prev_error", ctypes.c_float)]


#: fw_rx_stats_t: hil.protocol.DecoderStats's fields, in its order
RX_STATS_FIELDS = ("frames", "bytes_in", "bytes_dropped", "oversize", "cobs_errors", "crc_failures",
                   "version_mismatch", "unknown_type", "bad_length", "resyncs")


class FwRxStats(ctypes.Structure):
    _fields_ = [(name, ctypes.c_uint32) for name in RX_STATS_FIELDS]


class FwState(ctypes.Structure):
    """fw_state_t, the one state struct of the firmware: the wheels, then the protocol's
    session, counters and buffers. The uint8_t flags are c_bool, which has their size and
    reads as a bool."""

    _fields_ = [
        ("cfg", FwConfig), ("dt_s", ctypes.c_float), ("rad_s_per_count", ctypes.c_float),
        ("setpoint", f32x2), ("measured", f32x2), ("duty", f32x2), ("counts", i32x2), ("prev_counts", i32x2),
        ("pid", FwPid * 2), ("last_command_us", ctypes.c_uint64), ("ticks", ctypes.c_uint32),
        ("have_prev_counts", ctypes.c_bool), ("have_last_command", ctypes.c_bool), ("armed", ctypes.c_bool),
        ("watchdog_tripped", ctypes.c_bool), ("saturated", boolx2),
        ("streaming", ctypes.c_uint8), ("have_last_seq", ctypes.c_uint8), ("rejected", ctypes.c_uint8),
        ("arm_seen", ctypes.c_uint8), ("last_seq", ctypes.c_uint16), ("tx_seq", ctypes.c_uint16),
        ("telemetry_phase", ctypes.c_uint16), ("stale_commands", ctypes.c_uint32),
        ("commands_applied", ctypes.c_uint32), ("command_tick", ctypes.c_uint32), ("previous_ticks", ctypes.c_uint32),
        ("board_overruns", ctypes.c_uint32), ("tx_overruns", ctypes.c_uint32),
        ("rx", FwRxStats), ("run", ctypes.c_uint8 * RX_RUN_MAX), ("run_len", ctypes.c_uint8),
        ("discarding", ctypes.c_uint8), ("tx", ctypes.c_uint8 * TX_CAP), ("tx_head", ctypes.c_uint16),
        ("tx_count", ctypes.c_uint16),
    ]


def numpy_dtype(t: type) -> np.dtype:
    """The numpy dtype of a ctypes type, its padding included: the buffer format ctypes
    gives a structure omits the padding before an aligned field, which numpy then guesses."""
    if issubclass(t, ctypes.Structure):
        names = [name for name, _ in t._fields_]
        return np.dtype({"names": names, "formats": [numpy_dtype(ft) for _, ft in t._fields_],
                         "offsets": [getattr(t, name).offset for name in names], "itemsize": ctypes.sizeof(t)})
    if issubclass(t, ctypes.Array):
        return np.dtype((numpy_dtype(t._type_), (t._length_,)))
    return np.dtype(t)


def numpy_view(states: ctypes.Array) -> np.ndarray:
    """N structs as one numpy record array over their memory: a field is a column view."""
    return np.frombuffer(states, dtype=numpy_dtype(states._type_))


#: each mirror, by the name of its C type's layout table (fw_host.c)
MIRRORS = {"fw_state": FwState, "fw_config": FwConfig, "fw_pid": FwPid, "fw_rx_stats": FwRxStats}

_LIB: ctypes.CDLL | None = None
_TRIED = False
#: why load() returned None
why_not: str | None = None


def no_c() -> bool:
    """TWIN_NO_C=1 (or any value but 0 and empty): no compiled code where Python can do."""
    return os.environ.get("TWIN_NO_C", "") not in ("", "0")


def build_shared(*, force: bool = False) -> Path:
    """The core as a shared library: compiled if needed, cached otherwise.

    Raises CompilerMissing when there is no compiler, BuildFailed when it fails."""
    return LIBRARY.build(force=force)


def load(*, required: bool = False) -> ctypes.CDLL | None:
    """The library, built on first use. None where it cannot run (`why_not` says why), or
    with `required`, CFirmwareUnavailable; TWIN_NO_C is a reason only when not required."""
    global _LIB, _TRIED, why_not
    if not required and no_c():
        why_not = "TWIN_NO_C is set"
        return None
    if not _TRIED:
        _TRIED = True
        try:
            lib = ctypes.CDLL(str(build_shared()))
        except (CompilerMissing, BuildFailed) as e:
            why_not = str(e)
        else:
            _declare(lib)
            why_not = layout_mismatch(lib, MIRRORS, what="the C firmware", mirror="twin.firmwares.fwcore")
            _LIB = lib if why_not is None else None
    if _LIB is None and required:
        raise CFirmwareUnavailable(why_not or "the C firmware did not load")
    return _LIB


def _declare(lib: ctypes.CDLL) -> None:
    st, u8p, f32p = ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint8), ctypes.POINTER(ctypes.c_float)
    sig = {
        "fw_init": (ctypes.c_int, [st, ctypes.POINTER(FwConfig)]),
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
        "fw_dropped_frames": (ctypes.c_uint32, [st]),
        "fw_overruns": (ctypes.c_uint32, [st]),
        "fw_crc16": (ctypes.c_uint16, [ctypes.c_char_p, ctypes.c_size_t]),
        "fw_cobs_encode": (ctypes.c_size_t, [ctypes.c_char_p, ctypes.c_size_t, u8p]),
        "fw_cobs_decode": (ctypes.c_int, [u8p, ctypes.c_size_t]),
    }
    for name, (res, args) in sig.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    try:
        print(build_shared(force="--force" in args))
    except (CompilerMissing, BuildFailed) as e:
        print(f"twin.firmwares.fwcore: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
