"""What a run records: one named row per control period, and the run around the rows.

    rec = control_step(...)[0]          # a Record: rec.X2, rec.wL_cmd, ... (twin.step)
    run.log["X2"][:run.rows]            # the same columns over the run (RunRecord)

`Record` is a NamedTuple, so a row is built by name and stored as a plain tuple (a row
of the run's table in one assignment); `COLUMNS` is its field order, so reordering a
field cannot misalign a log. Units: the README's "Outputs" table. A column no one
measured is NaN (a HIL robot has no true pose; the truth-derived X1..rho and path_error
are filled after the loop, or by a live sink as rows are flushed).

`RunRecord` is the run as metrics, the summary figure and Rerun read it, whoever ran it
(`twin sim`, one robot of a batch, the HIL host, a replay): the scenario, the log, the
rates, the gains in force, the chassis limits, and (for drawing) the MuJoCo model and
data whose bodies show the robot. There are no stand-ins: every producer fills one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

if TYPE_CHECKING:
    import mujoco

    from .scenario import Scenario


class Record(NamedTuple):
    t: float
    x_ref: float
    y_ref: float
    theta_ref: float
    x: float
    y: float
    theta: float
    x_odom: float
    y_odom: float
    theta_odom: float
    X1: float
    X2: float
    X3: float
    rho: float
    path_error: float
    X1_ctrl: float
    X2_ctrl: float
    X3_ctrl: float
    V: float
    Vdot: float
    v1_raw: float
    omega1_raw: float
    v1: float
    omega1: float
    held: float
    wheel_scale: float
    wL_cmd: float
    wR_cmd: float
    wL_meas: float
    wR_meas: float
    wL_true: float
    wR_true: float
    duty_L: float
    duty_R: float
    volt_L: float
    volt_R: float
    current_L: float
    current_R: float


#: the timeseries columns, in row order
COLUMNS: tuple[str, ...] = Record._fields


@dataclass(frozen=True)
class Limits:
    """The chassis and wheel limits in force (the model's numerics)."""

    v1_max_m_s: float
    omega1_max_rad_s: float
    wheel_speed_max_rad_s: float


@dataclass(eq=False)
class RunRecord:
    """A run's rows and what they mean. `log[c][:rows]` are the recorded rows."""

    scenario: Scenario
    columns: tuple[str, ...]
    table: np.ndarray  # (capacity, len(columns)); log[c] are its column views
    timestep_s: float
    firmware_rate_hz: float
    control_rate_hz: float
    gains: dict[str, float]
    limits: Limits
    firmware_kind: str = "dspic"
    #: the model whose bodies draw the robot (the sim's own, or the HIL mirror's)
    model: mujoco.MjModel | None = None
    data: mujoco.MjData | None = None
    #: HIL: the shadow twin's model and data, drawn beside the mirror
    shadow_model: mujoco.MjModel | None = None
    shadow_data: mujoco.MjData | None = None
    #: extra Rerun timelines: (name, column, kind) with kind "duration" or "timestamp"
    timelines: tuple[tuple[str, str, str], ...] = ()
    #: what produced it: "sim", "batch", "hil", "replay"
    source: str = "sim"
    rows: int = 0
    log: dict[str, np.ndarray] = field(init=False)

    def __post_init__(self) -> None:
        self.log = {c: self.table[:, i] for i, c in enumerate(self.columns)}

    @classmethod
    def empty(cls, scenario: Scenario, capacity: int, *, columns: tuple[str, ...] = COLUMNS, **kw: Any) -> RunRecord:
        return cls(scenario, columns, np.full((capacity, len(columns)), np.nan), **kw)

    def append(self, row: tuple) -> None:
        self.table[self.rows] = row
        self.rows += 1

    @property
    def truth_known(self) -> bool:
        """A simulated run knows the robot's true pose; a HIL run has odometry only."""
        return self.source in ("sim", "batch")
