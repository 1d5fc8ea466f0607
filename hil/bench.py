"""`twin bench`: how close the project's loops come to MuJoCo stepping the same model alone.

    figures = run_bench(quick=False)      # the dictionary `twin bench --json` prints

Figures, each timing the median of at least 5 repetitions after a warm-up (with min and
max), all in this one process so they are ratios taken side by side:
1. `raw`: the scene of the scenario, its timestep and simulated duration, stepped by
   `mj_step` alone (one call, `nstep` = every step of the run) under constant controls:
   the physics limit for this model on this machine.
2. `sim`: `twin sim` of the scenario in process, no sinks: firmware, law, metrics.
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


def time_raw(duration_s: float | None, reps: int) -> tuple[list[float], dict[str, Any]]:
    from twin.model import load_robot

    sc = _scenario(duration_s)
    robot = load_robot(sc.model, timestep_s=sc.physics_timestep_s)
    m, d = robot.model, robot.data
    n = round(sc.duration_s / m.opt.timestep)
    out = []
    for i in range(reps + 1):
        robot.reset(sc.x0_m, sc.y0_m, sc.theta0_rad)
        d.ctrl[robot.left.actuator] = 4.0  # volts: a slow arc, like the paper's runs
        d.ctrl[robot.right.actuator] = 5.0
        t = time.perf_counter()
        mujoco.mj_step(m, d, nstep=n)
        if i:
            out.append(time.perf_counter() - t)
    return out, {"timestep_s": float(m.opt.timestep), "steps": n, "duration_s": sc.duration_s}


def time_sim(duration_s: float | None, reps: int, *, rrd: bool) -> list[float]:
    from twin.sim import Simulation

    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(reps + 1):
            sinks = []
            t = time.perf_counter()
            if rrd:
                from twin.rerun_log import RerunSink, RerunTargets

                sinks = [RerunSink(RerunTargets(rrd=Path(tmp) / f"b{i}.rrd"), recording_name=SCENARIO)]
            Simulation(_scenario(duration_s), sinks=sinks).run()
            if i:
                out.append(time.perf_counter() - t)
    return out


def time_batch(n: int, duration_s: float, reps: int) -> tuple[list[float], list[float]]:
    """n robots of the scenario for duration_s: `twin.batch.BatchRun` whole (firmware,
    law, metrics), and `mujoco.batch` alone stepping the same robots under constant
    controls. Wall times, each after a warm-up."""
    import mujoco.batch

    from twin.batch import BatchRun

    sc = _scenario(duration_s)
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


def time_hil(robot_s: float) -> dict[str, Any]:
    from hil.host import Host, HostOptions

    cmd = [sys.executable, "-m", "twin.cli", "emulate", SCENARIO, "--telemetry-rate", "1000",
           "--firmware-rate", "1000", "--speed", "1"]
    emu = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        port = emu.stdout.readline().split()[1]
        sc = _scenario(None)
        from dataclasses import replace

        sc = replace(sc, duration_s=robot_s)
        host = Host(sc, HostOptions(port=port, duration_s=robot_s, shadow=False))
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


def run_bench(*, quick: bool = False, progress=None) -> dict[str, Any]:
    duration = 10.0 if quick else None
    reps = 5
    say = progress or (lambda _msg: None)
    say("raw MuJoCo stepping")
    raw, info = time_raw(duration, reps)
    say("twin sim")
    sim = time_sim(duration, reps, rrd=False)
    say("twin sim with a .rrd file")
    rrd = time_sim(duration, reps, rrd=True)
    say("twin hil against twin emulate at 1 kHz")
    hil = time_hil(2.0 if quick else 10.0)
    say("64 robots in one batch")
    batch_n, batch_duration = 64, (2.0 if quick else 10.0)
    batch, batch_raw = time_batch(batch_n, batch_duration, reps)
    say("peak memory")
    rss = peak_rss_mb(rrd=False, duration_s=duration)
    rss_rrd = peak_rss_mb(rrd=True, duration_s=duration)
    import rerun

    from twin.model import load_robot

    num = load_robot("scene").numerics
    raw_s, sim_s, rrd_s = (statistics.median(x) for x in (raw, sim, rrd))
    return {
        "raw_s": raw_s,
        "sim_s": sim_s,
        "sim_over_raw": sim_s / raw_s,
        "real_time_factor": info["duration_s"] / sim_s,
        "rrd_s": rrd_s,
        "rrd_overhead": rrd_s / sim_s - 1.0,
        "hil_latency_median_ms": hil["latency_ms"]["median"],
        "hil_latency_p99_ms": hil["latency_ms"]["p99"],
        "hil_frames_lost": hil["frames_lost"],
        "peak_rss_mb": rss,
        "peak_rss_rrd_mb": rss_rrd,
        "batch_robot_s_per_s": batch_n * batch_duration / statistics.median(batch),
        "batch_over_raw": statistics.median(batch_raw) / statistics.median(batch),
        "details": {"raw": _stats(raw), "sim": _stats(sim), "rrd": _stats(rrd), "hil": hil,
                    "batch": {**_stats(batch), "robots": batch_n, "simulated_s": batch_duration},
                    "batch_raw": _stats(batch_raw)},
        "scenario": SCENARIO,
        "quick": quick,
        "simulated_s": info["duration_s"],
        "timestep_s": info["timestep_s"],
        "firmware_rate_hz": num["firmware_rate_hz"],
        "control_rate_hz": num["control_rate_hz"],
        "machine": {"cpu": _cpu_model(), "cores": os.cpu_count(), "python": platform.python_version(),
                    "mujoco": mujoco.__version__, "numpy": np.__version__, "rerun_sdk": rerun.__version__},
    }


TARGETS = {"batch_over_raw": 0.8, "sim_over_raw": 1.3, "rrd_overhead": 0.20, "hil_latency_p99_ms": 1.0,
           "hil_frames_lost": 0, "peak_rss_mb": 150.0, "peak_rss_rrd_mb": 300.0}


def format_table(f: dict[str, Any]) -> str:
    d = f["details"]
    m = f["machine"]

    def rng(k):
        return f"{d[k]['median']:.3f} s [{d[k]['min']:.3f}, {d[k]['max']:.3f}]"

    rows = [
        ("raw: mj_step alone", rng("raw"), ""),
        ("sim: twin sim, no sinks", rng("sim"), f"sim / raw = {f['sim_over_raw']:.2f} (target <= 1.3); "
                                                 f"{f['real_time_factor']:.0f}x real time"),
        ("sim+rrd: with a .rrd file", rng("rrd"), f"overhead {100 * f['rrd_overhead']:.1f} % (target <= 20 %)"),
        ("hil: 1 kHz telemetry over a pty", f"median {f['hil_latency_median_ms']:.3f} ms, "
                                            f"p99 {f['hil_latency_p99_ms']:.3f} ms",
         f"{f['hil_frames_lost']} frames lost (target: p99 <= 1 ms, 0 lost)"),
        ("batch: 64 robots, twin.batch", f"{f['batch_robot_s_per_s']:.0f} robot-s per s",
         f"{f['batch_over_raw']:.2f} of mujoco.batch alone (target >= 0.8)"),
        ("peak RSS, sim", f"{f['peak_rss_mb']:.0f} MB", "target <= 150 MB"),
        ("peak RSS, sim+rrd", f"{f['peak_rss_rrd_mb']:.0f} MB", "target <= 300 MB"),
    ]
    head = (f"twin bench: {f['scenario']}, {f['simulated_s']:g} s simulated, timestep {f['timestep_s'] * 1e3:g} ms; "
            f"{m['cpu']}, {m['cores']} cores; mujoco {m['mujoco']}, numpy {m['numpy']}, rerun-sdk {m['rerun_sdk']}")
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    return "\n".join([head] + [f"  {a:<{w0}}  {b:<{w1}}  {c}" for a, b, c in rows])


def to_json(f: dict[str, Any]) -> str:
    return json.dumps(f, indent=2)

