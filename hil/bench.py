"""`twin bench`: how close the project's loops come to MuJoCo stepping the same model alone.

    figures = run_bench(quick=False)      # the dictionary `twin bench --json` prints

Figures, each timing the median of at least 5 repetitions after a warm-up (with min and
max), all in this one process so they are ratios taken side by side (the first four in
rounds of one run each, `time_loops`):
1. `raw`: the scene of the scenario, its timestep and simulated duration, stepped by
   `mj_step` alone (one call, `nstep` = every step of the run) under constant controls:
   the physics limit for this model on this machine.
2. `replay`: bare `mj_step` replaying the controls the sim itself applied, tick by tick
   (one call per firmware tick, `nstep` physics steps each): the physics work the sim
   really does, with the least Python a loop can have. `sim / replay` is the cost of the
   run core on top of its own physics.
2b. `sim`: `twin sim` of the scenario in process, no sinks: firmware, law, metrics.
3. `sim+rrd`: the same with Rerun logging to a file.
4. `hil`: `twin hil` against `twin emulate` over a pseudo-terminal at 1 kHz telemetry
   (and a 1 kHz firmware, since telemetry follows PID ticks), real time: the
   telemetry-arrival-to-command-written latency and the frames lost.
5. peak RSS of a fresh process running `sim`, and one running `sim+rrd`.
It lives in `hil` because it measures the whole stack, the HIL link included.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

SCENARIO = "hypotrochoid"


def _stats(xs: list[float]) -> dict[str, float]:
    return {"median": statistics.median(xs), "min": min(xs), "max": max(xs), "n": len(xs)}


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _scenario(duration_s: float | None):
    from twin.scenario import load_scenario

    return load_scenario(SCENARIO, [f"duration_s={duration_s!r}"] if duration_s else [])


def _raw(duration_s: float | None) -> tuple[Any, dict[str, Any]]:
    """One timed run of bare mj_step under constant controls, and what it stepped."""
    from twin.model import load_robot

    sc = _scenario(duration_s)
    robot = load_robot(sc.model, timestep_s=sc.physics_timestep_s)
    m, d = robot.model, robot.data
    n = round(sc.duration_s / m.opt.timestep)

    def once() -> float:
        robot.reset(sc.x0_m, sc.y0_m, sc.theta0_rad)
        d.ctrl[robot.left.actuator] = 4.0  # volts: a slow arc, like the paper's runs
        d.ctrl[robot.right.actuator] = 5.0
        t = time.perf_counter()
        mujoco.mj_step(m, d, nstep=n)
        return time.perf_counter() - t

    return once, {"timestep_s": float(m.opt.timestep), "steps": n, "duration_s": sc.duration_s}


def _recorded_controls(duration_s: float | None) -> tuple[np.ndarray, Any, int]:
    """The volts the sim applied at each firmware tick (both wheels), recorded by
    wrapping its firmware's tick: (ticks, 2) array, the robot, physics steps a tick."""
    from twin.sim import Simulation

    sim = Simulation(_scenario(duration_s))
    # the Python plant calls the tick this wraps (a wrapped tick keeps the compiled plant
    # off by itself; said here too), and applies the same volts to the last bit
    sim.plant.use_kernel(False)
    fw, supply = sim.firmware, sim.plant.supply_v
    inner = fw.tick
    volts: list[tuple[float, float]] = []

    def tick(cl, cr, *, now_s):
        dl, dr = inner(cl, cr, now_s=now_s)
        volts.append((dl * supply, dr * supply))
        return dl, dr

    fw.tick = tick
    sim.run()
    # the first is the power-up sample in Plant.reset, before any physics
    return np.array(volts[1:]), sim.robot, sim.plant.steps_per_tick


def _replay(duration_s: float | None) -> Any:
    """One timed run of mj_step replaying the sim's own recorded controls, one call per
    firmware tick."""
    volts, robot, nstep = _recorded_controls(duration_s)
    sc = _scenario(duration_s)
    m, d = robot.model, robot.data
    al, ar = robot.left.actuator, robot.right.actuator
    rows = volts.tolist()

    def once() -> float:
        robot.reset(sc.x0_m, sc.y0_m, sc.theta0_rad)
        ctrl, step = d.ctrl, mujoco.mj_step
        t = time.perf_counter()
        for vl, vr in rows:
            ctrl[al] = vl
            ctrl[ar] = vr
            step(m, d, nstep=nstep)
        return time.perf_counter() - t

    return once


def _sim(duration_s: float | None, *, rrd: Path | None) -> Any:
    """One timed `twin sim` run in process (building the Simulation included)."""
    from twin.sim import Simulation

    def once() -> float:
        sinks = []
        t = time.perf_counter()
        if rrd is not None:
            from twin.rerun_log import RerunSink, RerunTargets

            sinks = [RerunSink(RerunTargets(rrd=rrd), recording_name=SCENARIO)]
        Simulation(_scenario(duration_s), sinks=sinks).run()
        return time.perf_counter() - t

    return once


def time_loops(duration_s: float | None, reps: int) -> tuple[dict[str, list[float]], dict[str, Any]]:
    """raw, replay, sim and sim+rrd timed in rounds, one run of each a round, after a
    warm-up round: a slow spell of the machine (another tenant of a shared host) then
    falls on the four alike, not on one figure's block (timed one block after another,
    raw could come out slower than replay, the same physics plus Python)."""
    with tempfile.TemporaryDirectory() as tmp:
        raw, info = _raw(duration_s)
        runs = {"raw": raw, "replay": _replay(duration_s), "sim": _sim(duration_s, rrd=None),
                "rrd": _sim(duration_s, rrd=Path(tmp) / "b.rrd")}
        out: dict[str, list[float]] = {k: [] for k in runs}
        for i in range(reps + 1):
            for k, once in runs.items():
                t = once()
                if i:
                    out[k].append(t)
    return out, info


def time_batch(n: int, duration_s: float, reps: int, *, scenario=None) -> tuple[list[float], list[float]]:
    """n robots of the scenario for duration_s: `twin.batch.BatchRun` whole (firmware,
    law, metrics), and `mujoco.batch` alone stepping the same robots under constant
    controls. Wall times, each after a warm-up."""
    import mujoco.batch

    from twin.batch import BatchRun

    sc = scenario if scenario is not None else _scenario(duration_s)
    twin_runs, raw_runs = [], []
    for i in range(reps + 1):
        t = time.perf_counter()
        BatchRun(sc, n=n).run()
        if i:
            twin_runs.append(time.perf_counter() - t)
        run = BatchRun(sc, n=n)
        r = run.robot
        b = mujoco.batch.Batch(r.model, nsim=n, nthread=min(run.nthread, n))
        b.reset(keyframe=np.full(n, r.home_key))
        ctrl = b.bind("ctrl")
        ctrl[:, r.left.actuator] = 4.0
        ctrl[:, r.right.actuator] = 5.0
        t = time.perf_counter()
        b.step(nstep=round(duration_s / r.model.opt.timestep))
        if i:
            raw_runs.append(time.perf_counter() - t)
    return twin_runs, raw_runs


def time_control_step(duration_s: float | None, reps: int) -> list[float]:
    """Microseconds a control period costs `twin sim` beside its physics: the odometry
    readings, the law (`control_step`) and the record, i.e. the loop's time less the
    plant's advance between control instants (timed around each call), over the
    periods. One figure per run."""
    from twin.sim import Simulation

    out = []
    for i in range(reps + 1):
        sim = Simulation(_scenario(duration_s))
        pl = sim.plant
        marks: dict[str, float] = {"advance": 0.0}
        advance, reset, stop = pl.advance_steps, pl.reset, pl.stop_disturbances

        def timed_advance(n, advance=advance, marks=marks):
            t = time.perf_counter()
            advance(n)
            marks["advance"] += time.perf_counter() - t

        def timed_reset(*a, reset=reset, marks=marks):
            reset(*a)
            marks["start"] = time.perf_counter()

        def timed_stop(stop=stop, marks=marks):
            marks["end"] = time.perf_counter()
            stop()

        pl.advance_steps, pl.reset, pl.stop_disturbances = timed_advance, timed_reset, timed_stop
        sim.run()
        if i:
            loop = marks["end"] - marks["start"] - marks["advance"]
            out.append(loop / (sim.n_control + 1) * 1e6)
    return out


def time_hil(robot_s: float, *, rrd: bool = False) -> dict[str, Any]:
    """`twin hil` against `twin emulate` at 1 kHz telemetry for `robot_s` of robot time;
    with `rrd`, logging to a Rerun file as `--rrd` does."""
    from hil.host import Host, HostOptions

    cmd = [sys.executable, "-m", "twin.cli", "emulate", SCENARIO, "--telemetry-rate", "1000",
           "--firmware-rate", "1000", "--speed", "1"]
    emu = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        port = emu.stdout.readline().split()[1]
        sc = _scenario(None)
        from dataclasses import replace

        sc = replace(sc, duration_s=robot_s)
        with tempfile.TemporaryDirectory() as tmp:
            sinks = []
            if rrd:
                from twin.rerun_log import RerunSink, RerunTargets

                sinks = [RerunSink(RerunTargets(rrd=Path(tmp) / "h.rrd"), recording_name=SCENARIO)]
            host = Host(sc, HostOptions(port=port, duration_s=robot_s, shadow=False), sinks=sinks)
            result = host.run()
        link = result.metrics["link"]
        lat = sorted(x * 1e3 for x in host.latency_s)
        expected = round(robot_s * 1000)
        return {
            "latency_ms": {"median": statistics.median(lat), "p99": float(np.percentile(lat, 99)),
                           "max": max(lat), "n": len(lat)},
            "frames_lost": link["seq_gaps"] + link["queue_dropped"],
            "control_rate_hz": len(lat) / robot_s,
            "frames_expected": expected,
        }
    finally:
        emu.terminate()
        emu.wait(timeout=10)
        emu.stdout.close()


def time_calibrate() -> dict[str, Any] | None:
    """Wall time of `twin calibrate` on a 30 s excitation session of a robot 20-25 % off
    the twin (simulated, every firmware tick recorded): the fit alone, not the recording.
    None where the sysid extra is missing."""
    import importlib.util

    if importlib.util.find_spec("scipy") is None or importlib.util.find_spec("absl") is None:
        return None
    from twin.calibrate import calibrate, record, write_model
    from twin.excite import excitation
    from twin.model import load_robot

    nominal = load_robot("scene")
    hidden = {"motor_resistance_ohm": float(nominal.motor_resistance[0]) * 1.2,
              "motor_constant_nm_a": float(nominal.motor_constant[0]) * 0.9,
              "rotor_armature_kgm2": float(nominal.model.actuator_armature[nominal.left.actuator]) * 1.25}
    with tempfile.TemporaryDirectory() as tmp:
        model = write_model(hidden, Path(tmp) / "hidden.xml")[0]
        ex = excitation(30.0, wheel_speed_max_rad_s=nominal.numerics["wheel_speed_max_rad_s"])
        rec = record(ex, ex.duration_s, model=model, name="bench")
        t = time.perf_counter()
        cal = calibrate([rec])
        wall = time.perf_counter() - t
    worst = max(abs(cal.values[n] / v - 1.0) for n, v in hidden.items())
    return {"wall_s": wall, "worst_relative_error": worst, "free": list(cal.free)}


def time_text_link(n: int) -> dict[str, Any]:
    """ROSArduinoBridge's `e` and `m` at 57600 baud against `twin emulate --firmware
    ros_arduino_bridge` over a pty: request to reply, ms."""
    from .ros_arduino_bridge import RabClient, measure_latency

    cmd = [sys.executable, "-m", "twin.cli", "emulate", "line", "--firmware", "ros_arduino_bridge",
           "--set", "firmware.encoder_cpr=3436"]
    emu = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        port = emu.stdout.readline().split()[1]
        with RabClient.open(port) as board:
            board.connect()
            return measure_latency(board, n=n)
    finally:
        emu.terminate()
        emu.wait(timeout=10)
        emu.stdout.close()


_RSS_PROBE = """
import resource, sys, tempfile
from pathlib import Path
from twin.scenario import load_scenario
from twin.sim import Simulation
sinks = []
d = tempfile.mkdtemp()
if sys.argv[1] == "rrd":
    from twin.rerun_log import RerunSink, RerunTargets
    sinks = [RerunSink(RerunTargets(rrd=Path(d) / "p.rrd"), recording_name="probe")]
sc = load_scenario("hypotrochoid", sys.argv[2:])
Simulation(sc, sinks=sinks).run()
# VmHWM: this process's own peak. ru_maxrss would not do: Linux carries the parent's
# peak at fork into the child's, so a probe started from a big process reads big.
try:
    hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")][0]
    print(int(hwm.split()[1]))
except (OSError, IndexError):
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // (1 if sys.platform.startswith("linux") else 1024))
"""


def peak_rss_mb(*, rrd: bool, duration_s: float | None) -> float:
    args = [f"duration_s={duration_s!r}"] if duration_s else []
    r = subprocess.run([sys.executable, "-c", _RSS_PROBE, "rrd" if rrd else "plain", *args],
                       capture_output=True, text=True, timeout=600, check=True)
    return int(r.stdout.strip().splitlines()[-1]) / 1024.0  # KiB


_CLI_RSS_PROBE = """
import contextlib, io, sys
from twin.cli import main
with contextlib.redirect_stdout(io.StringIO()):
    rc = main(sys.argv[1:])
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")][0]
print(rc, int(hwm.split()[1]))
"""


def long_run_rss(command: list[str], durations_s: tuple[float, float], *, hours: float,
                 timeout_s: float = 900) -> dict[str, Any] | None:
    """Peak RSS (MB, VmHWM) of one `twin` command at two durations, both past RAM_ROWS
    (so both take the long run's path), and the straight line through them carried to
    `hours` of run: what a run of that length would peak at, if its memory grew at all.
    None where /proc/self/status is not there (not Linux)."""
    if not Path("/proc/self/status").exists():
        return None
    peaks = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, d in enumerate(durations_s):
            argv = [*command, "--duration", f"{d:g}", "--out", str(Path(tmp) / f"o{i}")]
            r = subprocess.run([sys.executable, "-c", _CLI_RSS_PROBE, *argv], capture_output=True, text=True,
                               timeout=timeout_s, check=True)
            rc, kib = r.stdout.split()[-2:]
            if rc != "0":
                raise RuntimeError(f"twin {' '.join(argv)} exited {rc}: {r.stderr.strip()[-300:]}")
            peaks.append(int(kib) / 1024.0)
    (d1, d2), (m1, m2) = durations_s, peaks
    slope = (m2 - m1) / (d2 - d1)  # MB per second of run
    return {"command": " ".join(command), "durations_s": list(durations_s), "peak_rss_mb": peaks,
            "growth_mb_per_hour": slope * 3600.0, "hours": hours,
            "extrapolated_peak_rss_mb": m2 + max(0.0, slope) * (hours * 3600.0 - d2)}


def run_bench(*, quick: bool = False, progress=None) -> dict[str, Any]:
    duration = 10.0 if quick else None
    reps = 5
    say = progress or (lambda _msg: None)
    say("raw MuJoCo stepping, the replay of the sim's controls, twin sim, and twin sim with a .rrd file, in rounds")
    loops, info = time_loops(duration, reps)
    raw, replay, sim, rrd = loops["raw"], loops["replay"], loops["sim"], loops["rrd"]
    say("the control step alone")
    control = time_control_step(duration, reps)
    say("twin hil against twin emulate at 1 kHz, then with a .rrd file")
    hil = time_hil(2.0 if quick else 10.0)
    hil_rrd = time_hil(2.0 if quick else 10.0, rrd=True)
    say("64 robots in one batch")
    batch_n, batch_duration = 64, (2.0 if quick else 10.0)
    batch, batch_raw = time_batch(batch_n, batch_duration, reps)
    say("64 robots of the Lissajous with its block, in one batch")
    from twin.scenario import load_scenario

    # the hand on the right wheel moved from 70 s to 1 s, so a short run holds it
    dist_sc = load_scenario("lissajous", [f"duration_s={batch_duration!r}", "disturbances.0.start_s=1.0"])
    batch_dist, _ = time_batch(batch_n, batch_duration, reps, scenario=dist_sc)
    say("ROSArduinoBridge's text link at 57600 baud")
    text = time_text_link(200 if quick else 1000)
    # quick mode leaves out what takes the longest: the calibration fit and the long
    # runs' memory (a minute between them), which only the full run gives
    cal = None
    if not quick:
        say("calibrating a 30 s session")
        cal = time_calibrate()
    say("peak memory")
    rss = peak_rss_mb(rrd=False, duration_s=duration)
    rss_rrd = peak_rss_mb(rrd=True, duration_s=duration)
    # both durations past the 65 536 rows a run holds in RAM (655 s at 100 Hz)
    long_sim = long_hil = None
    if not quick:
        say("peak memory of long runs (twin sim line, twin hil line), extrapolated")
        long_sim = long_run_rss(["sim", "line"], (1000.0, 4000.0), hours=24.0)
        long_hil = long_run_rss(["hil", "line", "--speed", "10"], (700.0, 1400.0), hours=2.0)
    import rerun

    from twin import kernel
    from twin.model import load_robot

    num = load_robot("scene").numerics
    raw_s, sim_s, rrd_s, replay_s = (statistics.median(x) for x in (raw, sim, rrd, replay))
    return {
        "raw_s": raw_s,
        "replay_s": replay_s,
        "sim_s": sim_s,
        "sim_over_raw": sim_s / raw_s,
        "sim_over_replay": sim_s / replay_s,
        "real_time_factor": info["duration_s"] / sim_s,
        "rrd_s": rrd_s,
        "rrd_overhead": rrd_s / sim_s - 1.0,
        "hil_latency_median_ms": hil["latency_ms"]["median"],
        "hil_latency_p99_ms": hil["latency_ms"]["p99"],
        "hil_frames_lost": hil["frames_lost"],
        "hil_latency_p99_rrd_ms": hil_rrd["latency_ms"]["p99"],
        "hil_frames_lost_rrd": hil_rrd["frames_lost"],
        "control_step_us": statistics.median(control),
        "peak_rss_mb": rss,
        "peak_rss_rrd_mb": rss_rrd,
        "sim_24h_peak_rss_mb": long_sim["extrapolated_peak_rss_mb"] if long_sim else None,
        "hil_2h_peak_rss_mb": long_hil["extrapolated_peak_rss_mb"] if long_hil else None,
        "batch_robot_s_per_s": batch_n * batch_duration / statistics.median(batch),
        "batch_over_raw": statistics.median(batch_raw) / statistics.median(batch),
        "batch_disturbed_robot_s_per_s": batch_n * batch_duration / statistics.median(batch_dist),
        "text_link_reply_median_ms": text["e_ms_median"],
        "text_link_reply_p99_ms": text["e_ms_p99"],
        "calibrate_s": cal["wall_s"] if cal else None,
        "details": {"raw": _stats(raw), "replay": _stats(replay), "sim": _stats(sim), "rrd": _stats(rrd),
                    "hil": hil, "hil_rrd": hil_rrd, "control_step_us": _stats(control),
                    "batch": {**_stats(batch), "robots": batch_n, "simulated_s": batch_duration},
                    "batch_raw": _stats(batch_raw),
                    "batch_disturbed": {**_stats(batch_dist), "robots": batch_n, "simulated_s": batch_duration,
                                        "scenario": "lissajous, the wheel block from 1 s for 1.5 s"},
                    "text_link": text, "calibrate": cal, "long_sim": long_sim, "long_hil": long_hil},
        "scenario": SCENARIO,
        "quick": quick,
        "simulated_s": info["duration_s"],
        "timestep_s": info["timestep_s"],
        "firmware_rate_hz": num["firmware_rate_hz"],
        "control_rate_hz": num["control_rate_hz"],
        "machine": {"cpu": _cpu_model(), "cores": os.cpu_count(), "python": platform.python_version(),
                    "mujoco": mujoco.__version__, "numpy": np.__version__, "rerun_sdk": rerun.__version__},
        # which plant the sim and batch figures ran on: the figures differ by a tenth
        "compiled_plant": kernel.load() is not None,
        "compiled_plant_why_not": kernel.why_not,
    }


#: figure -> (rule, bound): what each figure should be on this kind of machine
TARGETS = {"sim_over_raw": ("<=", 1.3), "sim_over_replay": ("<=", 1.3), "rrd_overhead": ("<=", 0.20),
           "hil_latency_p99_ms": ("<=", 1.0), "hil_frames_lost": ("<=", 0), "hil_latency_p99_rrd_ms": ("<=", 1.0),
           "hil_frames_lost_rrd": ("<=", 0), "batch_over_raw": (">=", 0.85),
           "peak_rss_mb": ("<=", 150.0), "peak_rss_rrd_mb": ("<=", 300.0), "calibrate_s": ("<=", 60.0),
           "sim_24h_peak_rss_mb": ("<=", 300.0), "hil_2h_peak_rss_mb": ("<=", 300.0)}


def verdicts(f: dict[str, Any]) -> dict[str, bool]:
    """Each target met or not."""
    return {k: (f[k] <= bound if rule == "<=" else f[k] >= bound) for k, (rule, bound) in TARGETS.items()
            if f.get(k) is not None}


def format_table(f: dict[str, Any]) -> str:
    d = f["details"]
    m = f["machine"]
    ok = verdicts(f)

    def rng(k):
        return f"{d[k]['median']:.3f} s [{d[k]['min']:.3f}, {d[k]['max']:.3f}]"

    def v(*keys):
        return "met" if all(ok.get(k, True) for k in keys) else "MISSED"

    rows = [
        ("figure", "measured (median [min, max])", "against its target", "verdict"),
        ("raw: mj_step alone", rng("raw"), "", ""),
        ("replay: the sim's controls, mj_step", rng("replay"), "", ""),
        ("sim: twin sim, no sinks", rng("sim"), f"sim / raw = {f['sim_over_raw']:.2f} (<= 1.3); sim / replay = "
                                                 f"{f['sim_over_replay']:.2f} (<= 1.3); "
                                                 f"{f['real_time_factor']:.0f}x real time",
         v("sim_over_raw", "sim_over_replay")),
        ("sim+rrd: with a .rrd file", rng("rrd"), f"overhead {100 * f['rrd_overhead']:.1f} % (<= 20 %)",
         v("rrd_overhead")),
        ("hil: 1 kHz telemetry over a pty", f"median {f['hil_latency_median_ms']:.3f} ms, "
                                            f"p99 {f['hil_latency_p99_ms']:.3f} ms",
         f"{f['hil_frames_lost']} frames lost (p99 <= 1 ms, 0 lost)", v("hil_latency_p99_ms", "hil_frames_lost")),
        ("control step: readings, law, record",
         f"{f['control_step_us']:.2f} us a period [{d['control_step_us']['min']:.2f}, "
         f"{d['control_step_us']['max']:.2f}]", "", ""),
        ("hil+rrd: the same, logging to a .rrd", f"median {d['hil_rrd']['latency_ms']['median']:.3f} ms, "
                                                 f"p99 {f['hil_latency_p99_rrd_ms']:.3f} ms",
         f"{f['hil_frames_lost_rrd']} frames lost (p99 <= 1 ms, 0 lost)",
         v("hil_latency_p99_rrd_ms", "hil_frames_lost_rrd")),
        ("batch: 64 robots, twin.batch", f"{f['batch_robot_s_per_s']:.0f} robot-s per s",
         f"{f['batch_over_raw']:.2f} of mujoco.batch alone (>= 0.85)", v("batch_over_raw")),
        ("batch: 64 robots, Lissajous with its block", f"{f['batch_disturbed_robot_s_per_s']:.0f} robot-s per s",
         "", ""),
        ("text link: ROSArduinoBridge e, 57600 baud", f"median {f['text_link_reply_median_ms']:.2f} ms, "
                                                     f"p99 {f['text_link_reply_p99_ms']:.2f} ms",
         f"the wire alone: {d['text_link']['e_wire_ms_median']:.2f} ms", ""),
        ("calibrate: one 30 s session", ("n/a (quick mode)" if f["quick"] else
                                         "n/a (the sysid extra is not installed)") if f["calibrate_s"] is None
         else f"{f['calibrate_s']:.1f} s", "<= 60 s", v("calibrate_s") if f["calibrate_s"] is not None else ""),
        ("peak RSS, sim", f"{f['peak_rss_mb']:.0f} MB", "<= 150 MB", v("peak_rss_mb")),
        ("peak RSS, sim+rrd", f"{f['peak_rss_rrd_mb']:.0f} MB", "<= 300 MB", v("peak_rss_rrd_mb")),
    ]
    for key, name in (("long_sim", "sim_24h_peak_rss_mb"), ("long_hil", "hil_2h_peak_rss_mb")):
        x = d.get(key)
        if x is not None:
            runs = " and ".join(f"{m:.0f} MB at {s:g} s" for s, m in zip(x["durations_s"], x["peak_rss_mb"],
                                                                      strict=True))
            rows.append((f"peak RSS, twin {x['command']}, {x['hours']:g} h", f"{f[name]:.0f} MB (extrapolated)",
                         f"{runs}: {x['growth_mb_per_hour']:+.1f} MB/h (<= 300 MB)", v(name)))
    head = (f"twin bench: {f['scenario']}, {f['simulated_s']:g} s simulated, timestep {f['timestep_s'] * 1e3:g} ms; "
            f"{m['cpu']}, {m['cores']} cores; mujoco {m['mujoco']}, numpy {m['numpy']}, rerun-sdk {m['rerun_sdk']}")
    head += ("\n  plant: compiled (twin/csrc/plant.c)" if f.get("compiled_plant")
             else f"\n  plant: Python ({f.get('compiled_plant_why_not')})")
    if f["quick"]:
        head += ("\n  quick mode: 10 s runs, 2 s of HIL, no calibration and no long-run memory; indicative only, "
                 "the targets are for the full run")
    w = [max(len(r[i]) for r in rows) for i in range(3)]
    return "\n".join([head] + [f"  {a:<{w[0]}}  {b:<{w[1]}}  {c:<{w[2]}}  {e}" for a, b, c, e in rows])


def to_json(f: dict[str, Any]) -> str:
    return json.dumps(f, indent=2)

