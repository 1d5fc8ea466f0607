"""The compiled plant: firmware ticks and MuJoCo steps between control instants, in C.

    from twin import kernel
    lib = kernel.load()              # None: no compiler, a failed build, or TWIN_KERNEL=python
    lib.tw_advance(ctypes.byref(plant_state), n_steps)   # plant_state: a PlantState

Why: `twin sim`'s Python between two control instants (two firmware ticks, their PIDs, the
encoder reads and the duty writes around ten `mj_step`s) costs about 10 us a period, a fifth
of the run beside MuJoCo's own work. `twin/csrc/plant.c` does the same operations in the same
order in IEEE doubles, so a run on it equals the Python path's to the last bit
(tests/test_kernel.py); `twin.plant.Plant` uses it where it can and falls back to Python
where a disturbance acts or encoder noise is drawn, tick by tick.

How it behaves: built on first use with the C compiler (`twin.cbuild`, cached under
~/.cache/diffbot-twin, 0.4 s once), against the headers and the library that the
installed `mujoco` wheel ships, so the kernel's `mj_step` is the very one the bindings call.
With no compiler, a build that fails, or `TWIN_KERNEL=python` in the environment, `load()`
returns None and everything runs in Python: the same numbers, slower. The library is
loaded with `ctypes.PyDLL`, so the GIL stays held through a call: the firmware's state
and the plant's arrays are Python's too, and no other thread may write them mid-tick (the
bindings' own `mj_step` releases it; this loop does not). Other threads (the HIL link's reader) wait
for one call, about 70 us for a control period of the hypotrochoid.

One difference remains: a MuJoCo fatal error inside the compiled loop meets MuJoCo's
default handler, which prints `ERROR: ...` and exits the process with status 1, where
the bindings' own calls raise `mujoco.FatalError`. That includes a Python warning
handler that raises (the bindings turn its exception into `mju_error`). None of this
model's runs raises one; a divergence is a warning, and is reported as in Python.
"""

from __future__ import annotations

import ctypes
import os
from pathlib import Path

from .cbuild import BASE_CFLAGS, BuildFailed, CLibrary, CompilerMissing

ROOT = Path(__file__).resolve().parent / "csrc"

#: tw_advance's results
DONE, DIVERGED, PYTHON = 0, 1, 2
#: the most steps one call takes (its count is a C int)
MAX_STEPS = 2**31 - 1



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


class _d2(_Pair, ctypes.c_double * 2):
    pass


class _i2(_Pair, ctypes.c_int64 * 2):
    pass


class _b2(_Pair, ctypes.c_bool * 2):
    pass



class DsPicState(ctypes.Structure):
    """tw_dspic: the paper's firmware for one robot (`twin.firmwares.dspic`), field for field."""

    _fields_ = [
        ("sp", _d2), ("meas", _d2), ("duty", _d2), ("integ", _d2), ("deriv", _d2), ("perr", _d2),
        ("rad_per_count_tick", ctypes.c_double),
        ("kp", ctypes.c_double), ("ki", ctypes.c_double), ("kd", ctypes.c_double), ("dt", ctypes.c_double),
        ("umin", ctypes.c_double), ("umax", ctypes.c_double), ("nfilt", ctypes.c_double),
        ("counts", _i2), ("prev", _i2),
        ("last_cmd_us", ctypes.c_int64), ("watchdog_us", ctypes.c_int64), ("ticks", ctypes.c_int64),
        ("armed", ctypes.c_bool), ("tripped", ctypes.c_bool), ("has_prev", ctypes.c_bool),
        ("has_cmd", ctypes.c_bool), ("sat", _b2), ("pad_", ctypes.c_uint8 * 2),
    ]


class PlantState(ctypes.Structure):
    """tw_plant: what one robot's tick reads of the plant, and where the plant is."""

    _fields_ = [
        ("m", ctypes.c_void_p), ("d", ctypes.c_void_p), ("fw", ctypes.c_void_p), ("tick", ctypes.c_void_p),
        ("counts_per_rad", ctypes.c_double), ("supply_v", ctypes.c_double), ("vf", _d2), ("gear_k", _d2),
        ("period_s", ctypes.c_double), ("next_start_s", ctypes.c_double),
        ("step_count", ctypes.c_int64), ("ticks", ctypes.c_int64), ("steps_per_tick", ctypes.c_int64),
        ("qpos_l", ctypes.c_int32), ("qpos_r", ctypes.c_int32), ("dof_l", ctypes.c_int32),
        ("dof_r", ctypes.c_int32), ("act_l", ctypes.c_int32), ("act_r", ctypes.c_int32),
        ("open_circuit", _b2), ("pad_", ctypes.c_uint8 * 6),
    ]


class BatchState(ctypes.Structure):
    """tw_batch: N robots of a mujoco.batch.Batch, for one firmware tick each."""

    _fields_ = [
        ("fw", ctypes.c_void_p), ("tick", ctypes.c_void_p), ("qpos", ctypes.c_void_p), ("ctrl", ctypes.c_void_p),
        ("counts_per_rad", ctypes.c_void_p), ("supply_v", ctypes.c_double), ("now_s", ctypes.c_double),
        ("n", ctypes.c_int64), ("row", ctypes.c_int64),
        ("qpos_l", ctypes.c_int32), ("qpos_r", ctypes.c_int32), ("act_l", ctypes.c_int32), ("act_r", ctypes.c_int32),
    ]


_LIB: ctypes.PyDLL | None = None
_TRIED = False
#: why load() returned None, for `twin bench` and the tests' skip lines
why_not: str | None = None


def _library() -> CLibrary:
    import mujoco

    pkg = Path(mujoco.__file__).resolve().parent
    libs = sorted(p.name for p in pkg.glob("libmujoco*") if p.is_file())
    if not libs or not (pkg / "include" / "mujoco" / "mujoco.h").is_file():
        raise BuildFailed(f"the compiled plant needs mujoco's headers and library, not found in {pkg}")
    link = (f"-I{pkg / 'include'}", f"-L{pkg}", f"-l:{libs[0]}", f"-Wl,-rpath,{pkg}", "-lm")
    return CLibrary("libdiffbot_plant", ROOT, ("plant.c",), cflags=BASE_CFLAGS, link=link,
                    key=f"mujoco {mujoco.__version__} {pkg / libs[0]}", what="the compiled plant")


def load() -> ctypes.PyDLL | None:
    """The kernel, built on first use; None (and `why_not` says why) where it cannot run."""
    global _LIB, _TRIED, why_not
    if os.environ.get("TWIN_KERNEL", "").lower() == "python":
        why_not = "TWIN_KERNEL=python"
        return None
    if _TRIED:
        return _LIB
    _TRIED = True
    try:
        path = _library().build()
    except (CompilerMissing, BuildFailed) as e:
        why_not = str(e)
        return None
    lib = ctypes.PyDLL(str(path))
    # no argtypes on tw_advance: called with (byref(PlantState), int) only, whose default
    # conversions are the C prototype's (a pointer, an int), and a declared prototype costs
    # 0.4 us a call in from_param checks
    lib.tw_advance.restype = ctypes.c_int
    # likewise (byref(BatchState)), with the tick's time in the struct
    lib.tw_batch_tick.restype = None
    lib.tw_dspic_tick.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64, ctypes.c_double,
                                  ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double)]
    lib.tw_dspic_tick.restype = None
    bad = layout_mismatch(lib)
    if bad:
        why_not = bad
        return None
    _LIB = lib
    return lib


def layout_mismatch(lib: ctypes.CDLL, structs: dict[str, type[ctypes.Structure]] | None = None) -> str | None:
    """None when each ctypes structure (by default this module's three) has its C struct's
    size and field offsets; else a line naming the first thing that differs."""
    structs = structs or {"dspic": DsPicState, "plant": PlantState, "batch": BatchState}
    for c_name, struct in structs.items():
        py_name = struct.__name__
        size = getattr(lib, f"tw_{c_name}_size")
        size.restype = ctypes.c_size_t
        if size() != ctypes.sizeof(struct):
            return (f"the compiled plant's tw_{c_name} is {size()} bytes, "
                    f"twin.kernel's {py_name} {ctypes.sizeof(struct)}")
        # read up to its NULL name only: the 64 is a bound, not the table's length
        table = (_CField * 64).in_dll(lib, f"tw_{c_name}_fields")
        c_fields = {}
        for f in table:
            if f.name is None:
                break
            c_fields[f.name.decode()] = f.offset
        names = [f[0] for f in struct._fields_]
        if sorted(names) != sorted(c_fields):
            return (f"the compiled plant's tw_{c_name} has fields {sorted(c_fields)}, "
                    f"twin.kernel's {py_name} {sorted(names)}")
        for name in names:
            if getattr(struct, name).offset != c_fields[name]:
                return (f"the compiled plant's tw_{c_name}.{name} is at byte {c_fields[name]}, "
                        f"twin.kernel's at {getattr(struct, name).offset}")
    return None


class _CField(ctypes.Structure):
    _fields_ = [("name", ctypes.c_char_p), ("offset", ctypes.c_size_t)]


def tick_address(lib: ctypes.PyDLL, name: str) -> int:
    """A firmware tick's C function, as the address tw_advance takes."""
    return ctypes.cast(getattr(lib, name), ctypes.c_void_p).value or 0
