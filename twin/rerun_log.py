"""Rerun logging of a run: the 3D twin beside the paper's figures, live or in a file.

    targets = RerunTargets(rrd=Path("runs/h.rrd"), spawn=False, connect=None, serve=False)
    with RerunSink(targets, recording_name="hypotrochoid") as sink:
        Simulation(scenario, sinks=[sink]).run()
    # runs/h.rrd now holds the recording and its blueprint: `rerun runs/h.rrd`

How it behaves:
- The module imports Rerun; `twin.sim` does not import this module, so a run without
  a Rerun target never loads Rerun (about 0.4 s of start-up here).
- Entity paths live in `EntityPaths` (documented in the README, "Rerun"). Time series
  are one entity per signal, grouped under `plots/` like the paper's Figures 3 and 6;
  the 3D scene is under `world/`. Every time-varying value is logged on the `sim_time`
  timeline taken from the run's own clock; Rerun's wall-clock `log_time` and `log_tick`
  timelines are switched off so a recording does not depend on how fast it was made.
- Nothing is logged per step. `on_step` copies the body poses at the display rate
  into preallocated arrays; every `flush_interval_s` of wall time (and at the end) the
  new rows go out with one `send_columns` call per entity, so a live viewer lags by
  at most that interval and a file costs a few hundred calls for a whole run.
- The truth-derived columns (X1, X2, X3, rho, path error) are filled into the run's
  table as rows are flushed, with the same functions `compute_metrics` uses, so the
  live plots and `timeseries.csv` agree.
- A `.rrd` file is written under `<stem>.partial.rrd` and renamed to its name when the
  run ends normally; an interrupted or failed run leaves the partial name, never a
  file that looks complete.
- Not thread-safe: one sink, one run, one thread.
"""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import rerun_loader_mjcf

from .errors import SinkError
from .metrics import fill_truth_errors, path_error, reference_curve
from .record import RunRecord

if TYPE_CHECKING:
    from .sim import Result

APPLICATION_ID = "twin"
TIMELINE = "sim_time"
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
#: the grid pitch of the paper's test surface (section 4, Figure 5)
GRID_PITCH_M = 0.25


@dataclass(frozen=True)
class EntityPaths:
    """Every entity path a recording uses, in one place. Units in the README."""

    world: str = "world"
    floor_grid: str = "world/floor_grid"
    robot: str = "world/robot"  # rerun-loader-mjcf: .../visual_geometries/<body>/<geom>, .../bodies/<body>
    reference_path: str = "world/reference/path"
    virtual_robot: str = "world/reference/robot_b"
    trail_true: str = "world/trail/true"
    trail_odometry: str = "world/trail/odometry"
    error_rho: str = "world/error/rho"
    disturbance_markers: str = "world/disturbances"
    position: str = "plots/pose/position"
    heading: str = "plots/pose/heading"
    v1: str = "plots/commands/v1"
    omega1: str = "plots/commands/omega1"
    hold: str = "plots/commands/steering_hold"
    states: str = "plots/states"
    path_error: str = "plots/path_error"
    lyapunov: str = "plots/lyapunov"
    wheel_left: str = "plots/wheels/left"
    wheel_right: str = "plots/wheels/right"
    duty: str = "plots/motors/duty"
    voltage: str = "plots/motors/voltage"
    current: str = "plots/motors/current"
    events: str = "events/disturbances"
    # HIL only: the shadow twin's prediction and its difference from the robot
    shadow_trail: str = "world/shadow/trail"
    divergence: str = "plots/divergence"
    link_events: str = "events/link"


PATHS = EntityPaths()
#: EntityPaths fields only a HIL recording has
HIL_ONLY = ("shadow_trail", "divergence", "link_events")

# (group path attribute, leaf, log column, legend, colour): one scalar entity each
_BLUE, _ORANGE, _GREEN, _RED, _GREY = (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (127, 127, 127)
SERIES: tuple[tuple[str, str, str, str, tuple[int, int, int]], ...] = (
    ("position", "x", "x", "x (robot A)", _BLUE),
    ("position", "x_ref", "x_ref", "x2 (virtual B)", _GREY),
    ("position", "y", "y", "y (robot A)", _ORANGE),
    ("position", "y_ref", "y_ref", "y2 (virtual B)", (90, 90, 90)),
    ("heading", "theta", "theta", "theta (robot A)", _BLUE),
    ("heading", "theta_ref", "theta_ref", "theta2 (virtual B)", _GREY),
    ("v1", "raw", "v1_raw", "v1 before saturation", _GREY),
    ("v1", "saturated", "v1", "v1 sent", _BLUE),
    ("omega1", "raw", "omega1_raw", "Omega1 before hold and saturation", _GREY),
    ("omega1", "saturated", "omega1", "Omega1 sent", _ORANGE),
    ("states", "X1", "X1", "X1", _BLUE),
    ("states", "X2", "X2", "X2 (lateral)", _RED),
    ("states", "X3", "X3", "X3", _GREEN),
    ("states", "rho", "rho", "rho", _GREY),
    ("path_error", "", "path_error", "distance to the reference curve", _RED),
    ("lyapunov", "V", "V", "V", _BLUE),
    ("lyapunov", "Vdot", "Vdot", "dV/dt", _ORANGE),
    ("wheel_left", "cmd", "wL_cmd", "left, commanded", _GREY),
    ("wheel_left", "measured", "wL_meas", "left, measured", _BLUE),
    ("wheel_right", "cmd", "wR_cmd", "right, commanded", _GREY),
    ("wheel_right", "measured", "wR_meas", "right, measured", _ORANGE),
    ("duty", "left", "duty_L", "left duty", _BLUE),
    ("duty", "right", "duty_R", "right duty", _ORANGE),
    ("voltage", "left", "volt_L", "left voltage", _BLUE),
    ("voltage", "right", "volt_R", "right voltage", _ORANGE),
    ("current", "left", "current_L", "left current", _BLUE),
    ("current", "right", "current_R", "right current", _ORANGE),
)
HOLD_SERIES = ("hold", "", "held", "Omega1 held (paper's steering hold)", _RED)
SHADOW_SERIES: tuple[tuple[str, str, str, str, tuple[int, int, int]], ...] = (
    ("wheel_left", "shadow", "wL_shadow", "left, shadow twin", _GREEN),
    ("wheel_right", "shadow", "wR_shadow", "right, shadow twin", _GREEN),
    ("divergence", "position", "div_pos", "shadow minus robot: position (m)", _RED),
    ("divergence", "wheel_left", "div_wL", "shadow minus robot: left wheel (rad/s)", _BLUE),
    ("divergence", "wheel_right", "div_wR", "shadow minus robot: right wheel (rad/s)", _ORANGE),
)


def series_path(group: str, leaf: str, paths: EntityPaths = PATHS) -> str:
    base = getattr(paths, group)
    return f"{base}/{leaf}" if leaf else base


def entity_paths(paths: EntityPaths = PATHS) -> dict[str, str]:
    """Name -> entity path for every entity of the recording (scalar series expanded)."""
    out = {f.name: getattr(paths, f.name) for f in fields(paths)}
    for group, leaf, col, _, _ in (*SERIES, HOLD_SERIES, *SHADOW_SERIES):
        out[f"series:{col}"] = series_path(group, leaf, paths)
    return out


# -- where the recording goes ---------------------------------------------------------


@dataclass(frozen=True)
class RerunTargets:
    """Where to send a recording; any mix. All false/None means no Rerun at all."""

    rrd: Path | None = None
    spawn: bool = False
    connect: str | None = None
    serve: bool = False
    bind: str = "127.0.0.1"
    grpc_port: int = DEFAULT_GRPC_PORT
    web_port: int = DEFAULT_WEB_PORT

    @property
    def any(self) -> bool:
        return self.rrd is not None or self.spawn or self.connect is not None or self.serve


def normalize_url(url: str | None) -> str:
    """A viewer address as Rerun wants it: `rerun+http://host:port/proxy`. Accepts a
    bare port, `host:port`, or a full URL."""
    if not url:
        return f"rerun+http://127.0.0.1:{DEFAULT_GRPC_PORT}/proxy"
    if url.isdigit():
        return f"rerun+http://127.0.0.1:{url}/proxy"
    if "://" not in url:
        return f"rerun+http://{url}/proxy"
    return url


def _host_port(url: str) -> tuple[str, int]:
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as e:
        raise SinkError(f"'{url}' is not a viewer address ({e})", arg="connect") from None
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or not parts.hostname or parts.path != "/proxy":
        raise SinkError(f"'{url}' is not a viewer address; expected rerun+http://HOST:PORT/proxy", arg="connect")
    return parts.hostname, port if port is not None else (443 if parts.scheme == "rerun+https" else 80)


def _listening(host: str, port: int, timeout_s: float = 1.0) -> OSError | None:
    """None if something accepts TCP connections at host:port, else the error."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except OSError as e:
        return e


def _rerun_cli() -> list[str]:
    """The Rerun binary that ships in rerun-sdk's `rerun_cli` package, found the way its
    own launcher finds it. Run directly, not through `python -m rerun_cli`: that launcher
    is a parent process, and stopping it would leave the server running."""
    import rerun_cli

    if "RERUN_CLI_PATH" in os.environ:
        return [os.environ["RERUN_CLI_PATH"]]
    here = Path(rerun_cli.__file__).parent
    bundled = here / "Rerun.app" / "Contents" / "MacOS" / "Rerun"
    exe = bundled if sys.platform == "darwin" and bundled.exists() else here / "rerun"
    if sys.platform.startswith("win"):
        exe = exe.with_suffix(".exe")
    if not exe.exists():
        raise SinkError(f"the Rerun viewer binary is missing from the rerun-sdk install (looked for {exe})")
    return [str(exe)]


def _start_rerun_process(args: list[str], host: str, port: int, what: str, *, detach: bool) -> subprocess.Popen:
    """Start the Rerun binary and wait until it listens. `detach`: in a session of its own,
    so a viewer window outlives twin and the terminal's Ctrl-C."""
    env = dict(os.environ, RERUN_APP_ONLY="true")  # no analytics prompt in a child process
    # stderr goes to a file, not a pipe: a long-lived server would fill a pipe nobody reads
    # (the child keeps its own descriptor of the file once ours is closed)
    with tempfile.TemporaryFile() as log:
        proc = subprocess.Popen(_rerun_cli() + args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=log, env=env, start_new_session=detach)
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline:
            if _listening(host, port, 0.2) is None:
                return proc
            if proc.poll() is not None:
                log.seek(0)
                lines = [ln.strip() for ln in log.read().decode(errors="replace").splitlines() if ln.strip()]
                last = lines[-1] if lines else f"exit code {proc.returncode}"
                raise SinkError(f"{what}: the Rerun process exited at start: {last[-200:]}")
            time.sleep(0.05)
        proc.kill()
        proc.wait()
        raise SinkError(f"{what}: the Rerun process did not listen on {host}:{port} within 15 s")


def _stop(proc: subprocess.Popen | None) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=3.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


# -- the layout ------------------------------------------------------------------------


def _history(timeline: str = TIMELINE) -> rrb.VisibleTimeRanges:
    """Everything from the start of the run up to the time cursor: how trails build up."""
    return rrb.VisibleTimeRanges(timeline=timeline, start=rrb.TimeRangeBoundary.infinite(),
                                 end=rrb.TimeRangeBoundary.cursor_relative())


def build_blueprint(paths: EntityPaths = PATHS, *, steering_hold: bool = False, shadow: bool = False,
                    timeline: str = TIMELINE, frame_xy: np.ndarray | None = None) -> rrb.Blueprint:
    """The 3D twin on the left; the paper's panels on the right (Fig. 6 top to bottom:
    pose against the virtual robot, v1 and Omega1, X1..X3 and rho, V and dV/dt; Fig. 3:
    the wheels), then the motors and the event log.

    `frame_xy`, shape (N, 2) in m: the floor points the 3D view opens on (the reference
    path and the robot's start). Without it the viewer frames the scene's bounds, which
    is the whole floor grid, with the robot a few pixels wide in its middle."""
    eye = None
    if frame_xy is not None and len(frame_xy):
        xy = np.asarray(frame_xy, dtype=float)
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        cx, cy = (lo + hi) / 2.0
        # 0.3 m at least: a robot's length on each side, so a short path is not a close-up
        half = max(float(np.max(hi - lo)) / 2.0, 0.3)
        # from the -y side, 55 degrees up: the floor reads as a plan with some depth, and
        # +x runs left to right as in the paper's figures; 3.4 half-widths away fits the
        # path in the tall, narrow 3D panel with a margin
        dist, up = 3.4 * half, math.radians(55.0)
        eye = rrb.EyeControls3D(position=[cx, cy - dist * math.cos(up), dist * math.sin(up)],
                                look_target=[cx, cy, 0.0], eye_up=[0.0, 0.0, 1.0])
    scene = rrb.Spatial3DView(
        origin=paths.world, name="twin (3D)",
        overrides={paths.trail_true: _history(timeline), paths.trail_odometry: _history(timeline),
                   paths.disturbance_markers: _history(timeline), paths.shadow_trail: _history(timeline)},
        eye_controls=eye,
    )

    def ts(path: str, name: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin=path, name=name)

    omega = [ts(paths.omega1, "Omega1 (rad/s), before and after saturation")]
    if steering_hold:
        omega.append(ts(paths.hold, "steering hold on (1)"))
    figure6 = rrb.Vertical(
        rrb.Horizontal(ts(paths.position, "position (m), robot A and virtual B"),
                       ts(paths.heading, "heading (rad)")),
        rrb.Horizontal(ts(paths.v1, "v1 (m/s), before and after saturation"), *omega),
        rrb.Horizontal(ts(paths.states, "X1, X2, X3 (m, m, rad) and rho (m)"),
                       ts(paths.path_error, "path error (m)")),
        ts(paths.lyapunov, "V and dV/dt"),
        name="Figure 6: tracking",
    )
    figure3 = rrb.Vertical(
        ts(paths.wheel_left, "left wheel (rad/s), commanded and measured"),
        ts(paths.wheel_right, "right wheel (rad/s), commanded and measured"),
        name="Figure 3: wheels",
    )
    motors = rrb.Vertical(
        ts(paths.duty, "duty (-1..1)"), ts(paths.voltage, "voltage (V)"), ts(paths.current, "current (A)"),
        name="motors",
    )
    tabs = [figure6, figure3, motors]
    if shadow:
        tabs.append(rrb.Vertical(
            ts(paths.divergence, "shadow twin minus robot"),
            ts(paths.wheel_left, "left wheel: commanded, measured, shadow"),
            ts(paths.wheel_right, "right wheel: commanded, measured, shadow"),
            name="shadow twin",
        ))
    logs = [rrb.TextLogView(origin=paths.events, name="disturbances")]
    if shadow:
        logs.append(rrb.TextLogView(origin=paths.link_events, name="link"))
    right = rrb.Vertical(rrb.Tabs(*tabs), rrb.Horizontal(*logs), row_shares=[5, 1])
    return rrb.Blueprint(rrb.Horizontal(scene, right, column_shares=[2, 3]), collapse_panels=True)


# -- the sink --------------------------------------------------------------------------


class RerunSink:
    """A `twin.sim` sink that logs the run to Rerun. Opens its targets on construction
    (bad addresses fail here, before the run starts); `close()` ends the recording."""

    def __init__(self, targets: RerunTargets, *, recording_name: str, display_rate_hz: float = 50.0,
                 flush_interval_s: float = 0.25, paths: EntityPaths = PATHS) -> None:
        if not targets.any:
            raise ValueError("RerunSink needs at least one target")
        if not (math.isfinite(display_rate_hz) and display_rate_hz > 0):
            raise SinkError(f" must be > 0 Hz, got {display_rate_hz:g}", arg="display_rate_hz")
        self.targets = targets
        self.paths = paths
        self.display_rate_hz = display_rate_hz
        self.flush_interval_s = flush_interval_s
        self.rrd_path: Path | None = None
        self._partial: Path | None = None
        self._procs: list[subprocess.Popen] = []
        self.serve_url: str | None = None
        self._closed = False
        self._sim: RunRecord | None = None
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4(), send_properties=True)
        self.rec.set_log_time_enabled(False)
        self.rec.set_log_tick_enabled(False)
        try:
            self.rec.set_sinks(*self._open_sinks(targets))
        except BaseException:
            self._teardown()
            raise
        self.rec.send_recording_name(recording_name)

    # targets ------------------------------------------------------------------------

    def _open_sinks(self, tg: RerunTargets) -> list[Any]:
        sinks: list[Any] = []
        urls: list[str] = []
        if tg.rrd is not None:
            path = Path(tg.rrd)
            if path.suffix != ".rrd":
                raise SinkError(f"the file name must end in .rrd, got '{path}'", arg="rrd")
            if path.is_dir():
                raise SinkError(f"'{path}' is a folder", arg="rrd")
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise SinkError(f"cannot create the folder '{path.parent}': {e.strerror}", arg="rrd") from None
            if not os.access(path.parent, os.W_OK):
                raise SinkError(f"the folder '{path.parent}' is not writable", arg="rrd")
            self.rrd_path = path
            self._partial = path.with_name(path.stem + ".partial.rrd")
            sinks.append(rr.FileSink(str(self._partial)))
        if tg.connect is not None:
            url = normalize_url(tg.connect)
            host, port = _host_port(url)
            err = _listening(host, port)
            if err is not None:
                reason = err.strerror or type(err).__name__
                raise SinkError(f"no Rerun viewer is listening at {url} ({reason})", arg="connect")
            urls.append(url)
        if tg.spawn:
            url = f"rerun+http://127.0.0.1:{tg.grpc_port}/proxy"
            if _listening("127.0.0.1", tg.grpc_port, 0.2) is not None:
                screen = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
                if sys.platform.startswith("linux") and not screen:
                    raise SinkError(" needs a screen and neither DISPLAY nor WAYLAND_DISPLAY is set; "
                                    "save a recording (rrd) or watch in a browser (serve) instead", arg="spawn")
                self._procs.append(_start_rerun_process(["--port", str(tg.grpc_port)], "127.0.0.1",
                                                        tg.grpc_port, "--spawn", detach=True))
            urls.append(url)
        if tg.serve:
            host = tg.bind
            # a wildcard bind is reached, and shown to the user, through loopback
            local = "127.0.0.1" if host in ("0.0.0.0", "::") else host
            for port, what in ((tg.grpc_port, "gRPC"), (tg.web_port, "web")):
                if _listening(local, port, 0.2) is None:
                    raise SinkError(f"the {what} port {port} is already in use; pick another "
                                    f"({'grpc' if what == 'gRPC' else 'web'}_port)", arg="serve")
            self._procs.append(_start_rerun_process(
                ["--serve-web", "--bind", host, "--port", str(tg.grpc_port), "--web-viewer-port", str(tg.web_port)],
                local, tg.grpc_port, "--serve", detach=False))
            grpc = f"rerun+http://{local}:{tg.grpc_port}/proxy"
            self.serve_url = f"http://{local}:{tg.web_port}/?url={grpc}"
            urls.append(grpc)
        for url in dict.fromkeys(urls):  # --spawn and --connect may name the same viewer
            sinks.append(rr.GrpcSink(url))
        return sinks

    def _teardown(self) -> None:
        for p in self._procs:
            _stop(p)
        self._procs.clear()

    # the Sink protocol --------------------------------------------------------------

    def on_start(self, sim: RunRecord) -> None:
        rec, p, sc = self.rec, self.paths, sim.scenario
        self._sim = sim
        self._steering_hold = sc.steering_hold
        self._shadow = "wL_shadow" in sim.log and sim.shadow_model is not None
        #: (timeline, log column, "duration" | "timestamp"): time axes beside sim_time
        self._timelines = tuple(sim.timelines)
        poly, tree = reference_curve(sc.trajectory, sc.duration_s)
        frame = np.vstack([poly, [[sc.x0_m, sc.y0_m]]])
        rec.send_blueprint(build_blueprint(p, steering_hold=sc.steering_hold, shadow=self._shadow, frame_xy=frame))
        rec.log(p.world, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for group, leaf, _, name, color in self._series():
            rec.log(series_path(group, leaf, p), rr.SeriesLines(names=name, colors=[color]), static=True)
        self._log_floor(sim)
        self._poly, self._tree = poly, tree
        lift = 0.002  # above the floor quad so the viewer does not z-fight the two
        rec.log(p.reference_path, rr.LineStrips3D([np.column_stack([poly, np.full(len(poly), lift)])],
                                                  colors=[_GREEN], radii=[0.003]), static=True)
        rec.set_time(TIMELINE, duration=0.0)
        self.mjcf = rerun_loader_mjcf.MJCFLogger(sim.model, entity_path_prefix=p.robot)
        self.mjcf.log_model(recording=rec)
        m = sim.model
        # body poses batched like rerun_loader_mjcf.MJCFRecorder does, but on every timeline
        self._body_paths = [self.mjcf.paths.body_path(m.body(b).name or f"body_{b}") for b in range(m.nbody)]
        self._xpos: list[np.ndarray] = []
        self._xquat: list[np.ndarray] = []
        # display frames: every `decim`-th control row
        self.decim = max(1, round(sim.control_rate_hz / self.display_rate_hz))
        self._data = sim.data
        self._rows_sent = 0
        self._frame_rows: list[int] = []
        self._frames_sent = 0
        self._pending = sorted(sc.disturbances, key=lambda d: d.start_s)
        self._open_dist: list = []
        self._n_markers = 0
        self._next_flush = time.perf_counter() + self.flush_interval_s

    def _series(self):
        return SERIES + ((HOLD_SERIES,) if self._steering_hold else ()) + (SHADOW_SERIES if self._shadow else ())

    def _index(self, log: dict[str, np.ndarray], rows) -> list:
        index = [rr.TimeColumn(TIMELINE, duration=log["t"][rows])]
        for name, col, kind in self._timelines:
            index.append(rr.TimeColumn(name, **{kind: log[col][rows]}))
        return index

    def on_step(self, sim: RunRecord, k: int) -> None:
        if k % self.decim == 0:
            # xpos and xquat are from the start of the last physics step: 1 ms behind the
            # logged pose, 0.1 mm at the paper's speeds, and free (no extra mj_kinematics)
            self._xpos.append(self._data.xpos.copy())
            self._xquat.append(self._data.xquat.copy())
            self._frame_rows.append(k)
        if time.perf_counter() >= self._next_flush:
            self.flush(sim)
            self._next_flush = time.perf_counter() + self.flush_interval_s

    def on_finish(self, sim: RunRecord, result: Result) -> None:
        self.flush(sim)
        self.close(complete=True)

    # the work -----------------------------------------------------------------------

    def flush(self, sim: RunRecord) -> None:
        """Send the rows and frames logged since the last flush."""
        lo, hi = self._rows_sent, sim.rows
        if hi <= lo:
            return
        rec, p, log = self.rec, self.paths, sim.log
        fill_truth_errors(sim, lo, hi)
        xy = np.column_stack([log["x"][lo:hi], log["y"][lo:hi]])
        log["path_error"][lo:hi] = path_error(xy, self._poly, tree=self._tree)
        t = log["t"][lo:hi]
        index = self._index(log, slice(lo, hi))
        for group, leaf, col, _, _ in self._series():
            rec.send_columns(series_path(group, leaf, p), indexes=index,
                             columns=rr.Scalars.columns(scalars=log[col][lo:hi]))
        self._flush_frames(sim)
        self._log_events(sim, float(t[0]), float(t[-1]))
        self._rows_sent = hi

    def _flush_frames(self, sim: RunRecord) -> None:
        rows = np.asarray(self._frame_rows[self._frames_sent:], dtype=int)
        if len(rows) == 0:
            return
        rec, p, log = self.rec, self.paths, sim.log
        index = self._index(log, rows)
        xpos, xquat = np.array(self._xpos), np.array(self._xquat)
        self._xpos.clear()
        self._xquat.clear()
        for b, path in enumerate(self._body_paths):
            q = xquat[:, b]
            rec.send_columns(path, indexes=index, columns=rr.Transform3D.columns(
                translation=xpos[:, b], quaternion=np.column_stack([q[:, 1], q[:, 2], q[:, 3], q[:, 0]])))
        z = np.full(len(rows), 0.004)
        a = np.column_stack([log["x"][rows], log["y"][rows], z])
        b = np.column_stack([log["x_ref"][rows], log["y_ref"][rows], z])
        odo = np.column_stack([log["x_odom"][rows], log["y_odom"][rows], z])
        th = log["theta_ref"][rows]
        length = 0.12  # about the chassis: B reads as a robot-sized arrow
        heading = np.column_stack([length * np.cos(th), length * np.sin(th), np.zeros(len(rows))])
        n = len(rows)

        def colour(rgb):
            return np.tile(rgb, (n, 1))

        rec.send_columns(p.virtual_robot, indexes=index,
                         columns=rr.Arrows3D.columns(origins=b, vectors=heading, colors=colour(_GREEN)))
        rec.send_columns(p.error_rho, indexes=index,
                         columns=rr.Arrows3D.columns(origins=a, vectors=b - a, colors=colour(_RED)))
        rec.send_columns(p.trail_true, indexes=index,
                         columns=rr.Points3D.columns(positions=a, colors=colour(_BLUE), radii=np.full(n, 0.004)))
        rec.send_columns(p.trail_odometry, indexes=index,
                         columns=rr.Points3D.columns(positions=odo, colors=colour(_ORANGE), radii=np.full(n, 0.003)))
        if self._shadow:
            sh = np.column_stack([log["x_shadow"][rows], log["y_shadow"][rows], z])
            rec.send_columns(p.shadow_trail, indexes=index,
                             columns=rr.Points3D.columns(positions=sh, colors=colour(_GREEN), radii=np.full(n, 0.003)))
        self._frames_sent = len(self._frame_rows)

    def _log_events(self, sim: RunRecord, t_lo: float, t_hi: float) -> None:
        rec, p, log = self.rec, self.paths, sim.log
        eps = 1e-9
        while self._pending and self._pending[0].start_s <= t_hi + eps:
            d = self._pending.pop(0)
            k = min(round(d.start_s * sim.control_rate_hz), sim.rows - 1)
            self._set_time(log, k, d.start_s)
            rec.log(p.events, rr.TextLog(f"start: {d.describe()}", level=rr.TextLogLevel.WARN))
            rec.log(f"{p.disturbance_markers}/{self._n_markers}_{d.kind}",
                    rr.Points3D([[log["x"][k], log["y"][k], 0.03]], radii=[0.02], colors=[_RED],
                                labels=[f"{d.kind} at {d.start_s:g} s"], show_labels=True))
            self._open_dist.append(d)
            self._n_markers += 1
        for d in list(self._open_dist):
            if d.end_s <= t_hi + eps:
                self._set_time(log, min(round(d.end_s * sim.control_rate_hz), sim.rows - 1), d.end_s)
                rec.log(p.events, rr.TextLog(f"end: {d.describe()}", level=rr.TextLogLevel.INFO))
                self._open_dist.remove(d)

    def _set_time(self, log: dict[str, np.ndarray], k: int, t: float) -> None:
        self.rec.set_time(TIMELINE, duration=t)
        for name, col, kind in self._timelines:
            self.rec.set_time(name, **{kind: float(log[col][k])})

    def log_event(self, text: str, *, level: str = "WARN") -> None:
        """A link event (HIL: a gap, a reconnect, a watchdog trip), at the last row's time."""
        sim = self._sim
        if sim is None:
            return
        if sim.rows:
            k = sim.rows - 1
            self._set_time(sim.log, k, float(sim.log["t"][k]))
        else:
            self.rec.set_time(TIMELINE, duration=0.0)
        self.rec.log(self.paths.link_events, rr.TextLog(text, level=getattr(rr.TextLogLevel, level)))

    def _log_floor(self, sim: RunRecord) -> None:
        """The 0.25 m grid as lines over the floor geom, clipped to the floor's size."""
        m = sim.model
        half = 2.0
        for g in range(m.ngeom):
            if m.geom_type[g] == 0 and m.geom_size[g, 0] > 0:  # mjGEOM_PLANE
                half = float(min(m.geom_size[g, 0], m.geom_size[g, 1]))
        ticks = np.arange(-half, half + 1e-9, GRID_PITCH_M)
        z = 0.001
        strips = [[[x, -half, z], [x, half, z]] for x in ticks] + [[[-half, y, z], [half, y, z]] for y in ticks]
        self.rec.log(self.paths.floor_grid, rr.LineStrips3D(strips, colors=[(80, 80, 80)], radii=[0.0015]),
                     static=True)

    # ending ------------------------------------------------------------------------------

    def close(self, *, complete: bool = False) -> None:
        """End the recording. With complete=True the .rrd takes its final name."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._sim is not None:
                self.flush(self._sim)  # a failed run keeps everything up to the failure
            self.rec.flush(timeout_sec=30.0)
        finally:
            self.rec.disconnect()
        if complete and self._partial is not None and self.rrd_path is not None and self._partial.exists():
            os.replace(self._partial, self.rrd_path)

    def release_viewers(self) -> None:
        """Stop any Rerun process this sink started (the --serve web viewer, a spawned
        viewer is left running: it is the user's window)."""
        for p in self._procs:
            if "--serve-web" in p.args:
                _stop(p)

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(complete=False)
