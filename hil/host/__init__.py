"""The PC side of the paper (its Figure 2): the Lyapunov law on the host, the PIDs on the robot.

    host = Host(scenario, HostOptions(port="/dev/ttyUSB0", duration_s=150, record=Path("s.twinsession")))
    result = host.run()                      # metrics like twin sim's, plus link statistics

Per TELEMETRY frame (one per control period): odometry from the encoder counts since the
last frame, the reference at the robot's own timestamp, the law, saturation and inverse
kinematics (`controllers.tracking.tracking_step`, the function `twin sim` calls), and a
COMMAND back. The reference clock is the robot's: trajectory time 0 is the first frame
that reports the robot armed, so a robot (or an emulator at `--speed N`) running fast or
slow is followed, not fought.

`HostCore` is that computation with no I/O; the live `Host` feeds it frames as they
arrive and `twin replay` feeds it the frames of a session file, which is why a replay
reproduces the live run's numbers. Beside the law, the core keeps two twins:
- the mirror: a MuJoCo model whose chassis pose is the robot's odometry and whose wheel
  angles are its encoder counts, forwarded kinematically (no physics), logged to Rerun
  on the same entity paths as `twin sim`;
- the shadow: a physics twin (`twin.core.plant.Plant`) fed the same setpoints at the same
  robot times; its predicted wheel speeds and pose beside the measured ones, and their
  difference, show where the robot stops behaving like its model.

The record has `twin.core.record.COLUMNS` (with x, y, theta the odometry pose, since a real
robot's true pose is unknown to the PC; the `*_true` wheel speeds hold the measured
ones) plus `HilExtra`.

Two rooms: `hil.host.core` (the computation, no I/O) and `hil.host.live` (the link, the
protocol's steps, the loop); this package gives both's names.
"""

from hil.host.core import (
    HIL_COLUMNS,
    HIL_EXTRA,
    NAN,
    HilExtra,
    HilInputError,
    HostCore,
    LinkFailure,
    RobotLink,
    RobotSample,
    end_session,
    f32_round,
    firmware_settings,
)
from hil.host.live import SINK_STEP_BUDGET_S, Host, HostOptions

__all__ = ["HIL_COLUMNS", "HIL_EXTRA", "NAN", "SINK_STEP_BUDGET_S", "HilExtra", "HilInputError", "Host", "HostCore",
           "HostOptions", "LinkFailure", "RobotLink", "RobotSample", "end_session", "f32_round",
           "firmware_settings"]
