"""Scalar-or-array dispatch for the per-step functions of this package.

Every block here takes a Python float (one robot, the hot per-step path of `twin sim`)
or a numpy array (a batch of robots). numpy ufuncs on a float cost about a microsecond
each; `math` costs a tenth of that. `ops(x)` returns the namespace that suits `x`, so one
function body serves both without a second copy of the law.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

#: a NamedTuple built from a tuple without its keyword-parsing __new__, a third of the
#: call: `new_tuple(PIDState, (i, d, e))`. The per-period paths build several a period
new_tuple = tuple.__new__

_SCALAR = SimpleNamespace(
    sin=math.sin,
    cos=math.cos,
    atan2=math.atan2,
    hypot=math.hypot,
    sqrt=math.sqrt,
    floor=math.floor,
    fabs=abs,
    minimum=min,
    maximum=max,
    where=lambda c, a, b: a if c else b,
    pi=math.pi,
)
_ARRAY = SimpleNamespace(
    sin=np.sin,
    cos=np.cos,
    atan2=np.arctan2,
    hypot=np.hypot,
    sqrt=np.sqrt,
    floor=np.floor,
    fabs=np.abs,
    minimum=np.minimum,
    maximum=np.maximum,
    where=np.where,
    pi=math.pi,
)

_SCALAR_TYPES = (float, int, np.floating, np.integer)


# `type(x) is float` first: these run a few hundred thousand times a simulated run, and
# the exact-type test costs a third of isinstance against a tuple


def is_scalar(*xs: object) -> bool:
    """True when every argument is a plain number (not an array)."""
    for x in xs:  # noqa: SIM110 - a loop: all() over a generator costs twice as much a call
        if type(x) is not float and not isinstance(x, _SCALAR_TYPES):
            return False
    return True


def ops(*xs: object) -> SimpleNamespace:
    """The math namespace for these arguments: `math` if all are scalars, else numpy."""
    for x in xs:
        if type(x) is not float and not isinstance(x, _SCALAR_TYPES):
            return _ARRAY
    return _SCALAR


def clip(x, lo, hi):
    """Clip a scalar or an array to [lo, hi] (the bounds are scalars or arrays)."""
    if (type(x) is float and type(lo) is float and type(hi) is float) or is_scalar(x, lo, hi):
        return lo if x < lo else hi if x > hi else x
    return np.clip(x, lo, hi)


def wrap_angle(a):
    """Wrap an angle (rad) to [-pi, pi)."""
    o = ops(a)
    return a - 2.0 * math.pi * o.floor((a + math.pi) / (2.0 * math.pi))
