"""The `twin` command.

    twin sim hypotrochoid --out runs/h --json
    twin sim my_run.toml --set controller.K1=0.2 --duration 30
    twin paper --out runs/paper

User errors (a `TwinError`) print one line, `twin: <what is wrong>`, and exit 2; argparse
usage errors exit 2 as well. Nothing is written for a run that fails before it ends.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from .errors import ScenarioError, TwinError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2, as for every other user error
        self.exit(2, f"twin: {message}\n")


def _progress(enabled: bool) -> Callable[[float], None] | None:
    if not enabled:
        return None
    start = time.perf_counter()
    shown = [False]

    def report(fraction: float) -> None:
        # only for runs that last: the first second stays quiet
        if time.perf_counter() - start < 1.0 and not shown[0]:
            return
        shown[0] = True
        n = int(30 * min(1.0, fraction))
        sys.stderr.write(f"\r[{'#' * n}{'.' * (30 - n)}] {100 * fraction:5.1f} %")
        sys.stderr.flush()
        if fraction >= 1.0:
            sys.stderr.write("\r" + " " * 40 + "\r")

    return report


def scenario_raw(source: str, overrides: Sequence[str], *, duration: float | None) -> dict[str, Any]:
    """The scenario a command names, as plain data (includes, --set and --duration applied)."""
    from .scenario import resolve_raw

    items = list(overrides)
    if duration is not None:
        if not (math.isfinite(duration) and duration > 0):
            raise ScenarioError(f"--duration must be a finite number of seconds > 0, got {duration:g}")
        items.append(f"duration_s={duration!r}")
    return resolve_raw(source, items)


def run_scenario(source: str, overrides: Sequence[str], *, duration: float | None):
    from .scenario import from_dict

    return from_dict(scenario_raw(source, overrides, duration=duration))


def _run(scenario, *, progress: bool, sinks=()):
    from .sim import Simulation

    sim = Simulation(scenario, sinks=sinks)
    cb = _progress(progress)
    result = sim.run(progress=cb)
    if cb is not None:
        cb(1.0)
    return sim, result


def _rerun_targets(args: argparse.Namespace):
    """The Rerun targets asked for, or None: then Rerun is not even imported."""
    if not (args.rrd or args.spawn or args.connect is not None or args.serve):
        return None
    from pathlib import Path

    from .rerun_log import RerunTargets

    for name in ("grpc_port", "web_port"):
        port = getattr(args, name)
        if not 0 < port < 65536:
            raise ScenarioError(f"--{name.replace('_', '-')} must be a TCP port (1-65535), got {port}")
    return RerunTargets(rrd=Path(args.rrd) if args.rrd else None, spawn=args.spawn, connect=args.connect,
                        serve=args.serve, bind=args.bind, grpc_port=args.grpc_port, web_port=args.web_port)


def _serve_until_interrupted(url: str, sink) -> None:
    print(f"  serving the recording at {url} ; Ctrl-C to stop", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        sink.release_viewers()


def _fmt(v: Any, unit: str = "", *, zero: float = 0.0) -> str:
    """A figure for a summary: 4 significant digits; below `zero` (what the measurement
    cannot tell from nothing) it reads 0."""
    if v is None:
        return "never"
    if isinstance(v, float):
        return f"0{unit}" if abs(v) < zero else f"{v:.4g}{unit}"
    return f"{v}{unit}"


def _mm(v: float | None) -> str:
    # a micrometre: far below an encoder count at the wheel (25 um of travel here)
    return _fmt(None if v is None else v * 1e3, " mm", zero=1e-3)


def _summary(m: dict[str, Any]) -> str:
    """The metrics as lines that say what they measure: each names its threshold and its
    window (the last 20 s is the run's last 20 s, or the whole run when shorter)."""
    dur = m["duration_s"]
    window = "last 20 s" if dur > 20.0 + 1e-9 else f"whole {dur:g} s run"
    dist = m["disturbances"]
    before = f" (before the {dist[0]['kind']} at {dist[0]['start_s']:g} s)" if dist else ""
    rows = [
        ("scenario", m["scenario"]),
        ("duration", _fmt(dur, " s")),
        ("lateral error |X2|, final", _mm(m["lateral_error_final_m"])),
        (f"lateral error |X2|, mean of the {window}", _mm(m["lateral_error_mean_last_20s_m"])),
        (f"path error, mean of the {window}", _mm(m["path_error_mean_last_20s_m"])),
    ]
    for thr, when in m["converged_at_s"].items():
        rows.append((f"on the path: within {float(thr) * 100:g} cm from", _fmt(when, " s") + before))
    for d in dist:
        at = f"{d['kind']} at {d['start_s']:g} s"
        rows.append((f"{at}: peak path error", _mm(d["peak_path_error_m"])))
        rec = d["recovered_after_s"]
        rows.append((f"{at}: back under 5 cm", "never" if rec is None else f"{_fmt(rec, ' s')} after it ended"))
    rows += [
        ("max wheel speed", _fmt(m["max_wheel_speed_rad_s"], " rad/s")),
        ("saturated", _fmt(100 * m["saturated_fraction"], " %")),
        ("wall time", f"{m['wall_time_s']:.2f} s ({m['real_time_factor']:.0f}x real time)"),
    ]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{w}}  {v}" for k, v in rows)


@dataclass
class RunOutputs:
    """What a run writes and where it logs, checked before the run starts."""

    out: Any = None
    plot: Any = None
    sink: Any = None

    def abort(self) -> None:
        if self.sink is not None:
            self.sink.close(complete=False)  # what was logged stays, under the .partial.rrd name
            self.sink.release_viewers()


def prepare_outputs(args: argparse.Namespace, recording_name: str) -> RunOutputs:
    """--out, --plot and the Rerun sinks of `add_output_args`, opened (or refused) now, so a
    typo costs no run time."""
    from .outputs import prepare_out_dir

    if not (math.isfinite(args.display_rate) and args.display_rate > 0):
        raise ScenarioError(f"--display-rate must be > 0 Hz, got {args.display_rate:g}")
    o = RunOutputs()
    o.out = prepare_out_dir(args.out) if args.out else None
    if args.plot:
        from .plot import check_png_path

        o.plot = check_png_path(args.plot)
    targets = _rerun_targets(args)
    if targets is not None:
        from .rerun_log import RerunSink

        o.sink = RerunSink(targets, recording_name=recording_name, display_rate_hz=args.display_rate)
    return o


def finish_outputs(args: argparse.Namespace, o: RunOutputs, result, rows: int, scenario,
                   extra_lines: Sequence[str] = ()) -> None:
    """Write the run's files, print its summary or JSON, and serve if asked."""
    from .outputs import metrics_json, write_outputs

    written = []
    rec = result.record
    if o.out is not None:
        write_outputs(o.out, result.metrics, result.log, rows,
                      chunks=rec.chunks() if rec is not None and rec.on_disk else None)
        written += [o.out / "metrics.json", o.out / "timeseries.csv"]
    if o.plot is not None:
        from .plot import save_summary_png

        # a long run's figure draws every k-th row, read a chunk at a time
        log, n = rec.thinned() if rec is not None else (result.log, rows)
        written.append(save_summary_png(log, n, result.metrics, scenario, o.plot))
    if o.sink is not None and o.sink.rrd_path is not None:
        written.append(o.sink.rrd_path)
    if args.json:
        print(metrics_json(result.metrics))
    else:
        print(_summary(result.metrics))
        for line in extra_lines:
            print(f"  {line}")
        if written:
            print("  wrote " + ", ".join(str(w) for w in written))
    if o.sink is not None and o.sink.serve_url is not None:
        _serve_until_interrupted(o.sink.serve_url, o.sink)


def cmd_sim(args: argparse.Namespace) -> int:
    # every input is checked before the run, so a typo costs no simulated time
    scenario = run_scenario(args.scenario, args.set, duration=args.duration)
    o = prepare_outputs(args, scenario.name)
    try:
        sim, result = _run(scenario, progress=sys.stderr.isatty(), sinks=[o.sink] if o.sink else [])
    except BaseException:
        o.abort()
        raise
    finish_outputs(args, o, result, sim.rows, scenario)
    return 0


def _runner(args: argparse.Namespace):
    from .many import Runner

    return Runner(scenario_raw(args.scenario, args.set, duration=args.duration), backend=args.backend,
                  address=args.address, chunk=args.chunk)


def cmd_tune(args: argparse.Namespace) -> int:
    import json

    from .many import tune, tuned_toml

    names = tuple(n.strip() for n in args.params.split(",") if n.strip())
    if args.save:
        from pathlib import Path

        save = Path(args.save)
        if save.suffix != ".toml" or save.is_dir():
            raise ScenarioError(f"--save: the file name must end in .toml, got '{save}'")
    runner = _runner(args)
    try:
        def progress(gen: int, used: int, best: float) -> None:
            if not args.json:
                print(f"  generation {gen}: {used} evaluated, best objective {best:.6g}", file=sys.stderr)

        result = tune(runner, names=names, budget=args.budget, objective=args.objective, seed=args.seed,
                      popsize=args.popsize, progress=progress)
    finally:
        runner.close()
    if args.save:
        from .outputs import atomic_write

        include = args.scenario if not args.scenario.endswith(".toml") else str(Path(args.scenario).resolve())
        text = tuned_toml(result, include=include, command="twin " + " ".join(sys.argv[1:]))
        atomic_write(save, lambda f: f.write(text))
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    b, base = result["best"], result["baseline"]
    rows = [("", "starting gains", "best")]
    for k in b["params"]:
        rows.append((k, f"{base['params'][k]:.4g}", f"{b['params'][k]:.4g}"))
    rows += [
        (f"objective ({result['objective']})", f"{base['objective']:.5g}", f"{b['objective']:.5g}"),
        ("integral of abs(X2) (m s)", f"{base['x2_integral_m_s']:.4g}", f"{b['x2_integral_m_s']:.4g}"),
    ]
    for thr in base["converged_at_s"]:
        rows.append((f"on the path within {float(thr) * 100:g} cm from",
                     _fmt(base["converged_at_s"][thr], " s"), _fmt(b["converged_at_s"][thr], " s")))
    rows += [
        ("abs(X2) mean of last 20 s", _fmt(base["lateral_error_mean_last_20s_m"] * 1e3, " mm"),
         _fmt(b["lateral_error_mean_last_20s_m"] * 1e3, " mm")),
        ("saturated", _fmt(100 * base["saturated_fraction"], " %"), _fmt(100 * b["saturated_fraction"], " %")),
        ("max wheel speed", _fmt(base["max_wheel_speed_rad_s"], " rad/s"), _fmt(b["max_wheel_speed_rad_s"], " rad/s")),
    ]
    w = [max(len(r[i]) for r in rows) for i in range(3)]
    print("\n".join(f"  {a:<{w[0]}}  {c:>{w[1]}}  {d:>{w[2]}}" for a, c, d in rows))
    print(f"  {result['evaluations']} evaluations in {result['generations']} generations"
          + (f"; wrote {args.save}" if args.save else ""))
    return 0


def parse_vary(items: Sequence[str], scenario=None) -> dict[str, tuple[float, float]]:
    """--vary name=low:high items; the names a batch of this scenario's firmware varies."""
    from .batch import PARAMS
    from .batch import params as batch_params

    known = batch_params(scenario) if scenario is not None else PARAMS
    out = {}
    for item in items:
        name, sep, rng = item.partition("=")
        lo_s, sep2, hi_s = rng.partition(":")
        if not sep or not sep2:
            raise ScenarioError(f"--vary needs name=low:high, got '{item}'")
        if name not in known:
            import difflib

            close = difflib.get_close_matches(name, known, n=1)
            raise ScenarioError(f"--vary: unknown parameter '{name}'" + (f" (did you mean '{close[0]}'?)" if close
                                                                          else "") + f"; known: {', '.join(known)}")
        try:
            lo, hi = float(lo_s), float(hi_s)
        except ValueError:
            raise ScenarioError(f"--vary {name}: low and high must be numbers, got '{rng}'") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ScenarioError(f"--vary {name}: need low <= high, got {lo:g}:{hi:g}")
        out[name] = (lo, hi)
    if not out:
        raise ScenarioError("sweep needs at least one --vary name=low:high")
    return out


def cmd_sweep(args: argparse.Namespace) -> int:
    import csv
    import json

    from .many import sweep

    vary = parse_vary(args.vary, run_scenario(args.scenario, args.set, duration=args.duration))
    out = None
    if args.out:
        from .outputs import prepare_out_dir

        out = prepare_out_dir(args.out)
    runner = _runner(args)
    try:
        result = sweep(runner, vary, samples=args.samples, seed=args.seed)
    finally:
        runner.close()
    if out is not None:
        from .outputs import atomic_write

        def write_csv(f):
            w = csv.writer(f)
            names = list(vary)
            w.writerow([*names, *result["metric_names"]])
            for r in result["rows"]:
                w.writerow([repr(r["params"][n]) for n in names] + [repr(r[m]) for m in result["metric_names"]])

        atomic_write(out / "sweep.csv", write_csv)
        atomic_write(out / "summary.json", lambda f: f.write(json.dumps(
            {k: v for k, v in result.items() if k != "rows"}, indent=2) + "\n"))
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "rows"}, indent=2))
        return 0
    rows = [("metric", "median", "p05", "p95")]
    for name, d in result["metrics"].items():
        rows.append((name, *(("n/a" if d[q] is None else f"{d[q]:.4g}") for q in ("median", "p05", "p95"))))
    w = [max(len(r[i]) for r in rows) for i in range(4)]
    print(f"  {result['samples']} samples (seed {result['seed']}), varying "
          + ", ".join(f"{k} {lo:g}..{hi:g}" for k, (lo, hi) in vary.items()))
    print("\n".join(f"  {a:<{w[0]}}  {b:>{w[1]}}  {c:>{w[2]}}  {d:>{w[3]}}" for a, b, c, d in rows))
    print(f"  converged (path error < 5 cm): {100 * result['converged_fraction']:.0f} % of the runs"
          + (f"; wrote {out / 'sweep.csv'}" if out else ""))
    return 0


def paper_claims(hyp: dict[str, Any], lis: dict[str, Any], hyp_log=None) -> list[tuple[str, str, str, bool]]:
    """Each claim of the paper as (claim, paper's figure, twin's figure, holds?)."""
    import numpy as np

    rows: list[tuple[str, str, str, bool]] = []
    mean20 = hyp["lateral_error_mean_last_20s_m"]
    final = hyp["lateral_error_final_m"]
    rows.append(("hypotrochoid: abs(X2) mean of last 20 s <= 3 mm", "< 1.2 mm at the end", f"{mean20 * 1e3:.2f} mm",
                 mean20 <= 0.003))
    rows.append(("hypotrochoid: abs(X2) final <= 5 mm", "< 1.2 mm", f"{final * 1e3:.2f} mm", final <= 0.005))
    if hyp_log is not None:
        t, x2 = hyp_log["t"], np.abs(hyp_log["X2"])
        early = float(np.mean(x2[(t >= 40) & (t < 60)]))
        rows.append(("hypotrochoid: lateral error decays", "decreasing",
                     f"{early * 1e3:.1f} mm (40-60 s) -> {mean20 * 1e3:.2f} mm (last 20 s)", mean20 < early))
    conv = hyp["converged_at_s"]["0.05"]
    rows.append(("hypotrochoid: transient (path error < 5 cm from)", "about 60 s", _fmt(conv, " s"),
                 conv is not None and conv <= 60.0))
    trail = hyp["trailing_fraction_after_first_lap"]
    rows.append(("hypotrochoid: robot trails B after the first round (X1 > 0)", "always behind",
                 f"{100 * trail:.0f} % of the time", trail is not None and trail > 0.5))
    wmax = hyp["max_wheel_speed_rad_s"]
    rows.append(("hypotrochoid: wheel speeds within the limit", "<= 9.9 rad/s", f"{wmax:.2f} rad/s", wmax <= 9.9))
    c01 = lis["converged_at_s"]["0.1"]
    rows.append(("lissajous: on the path (within 10 cm) from", "< 20 s", _fmt(c01, " s"),
                 c01 is not None and c01 <= 20))
    block = next((d for d in lis["disturbances"] if d["kind"] == "wheel_block"), None)
    if block is not None:
        dev = block["peak_path_error_m"] - block["path_error_before_m"]
        rows.append(("lissajous: the 70 s block deviates the robot (>= 1 cm)", "visible deviation",
                     f"+{dev * 1e2:.1f} cm", dev >= 0.01))
        rec = block["recovered_after_s"]
        rows.append(("lissajous: back on the path (< 5 cm) after the block", "a few seconds", _fmt(rec, " s"),
                     rec is not None and rec <= 10))
    return rows


def cmd_paper(args: argparse.Namespace) -> int:
    from .outputs import prepare_out_dir, write_outputs

    if (args.rrd or args.plot) and not args.out:
        raise ScenarioError("--rrd and --plot of twin paper write under --out DIR; give --out")
    out = prepare_out_dir(args.out) if args.out else None
    results = {}
    for name in ("hypotrochoid", "lissajous"):
        print(f"running {name} ...", file=sys.stderr)
        scenario = run_scenario(name, [], duration=None)
        sink = None
        if args.rrd and out is not None:
            from pathlib import Path

            from .rerun_log import RerunSink, RerunTargets

            (out / name).mkdir(exist_ok=True)
            sink = RerunSink(RerunTargets(rrd=Path(out / name / f"{name}.rrd")), recording_name=name)
        try:
            sim, res = _run(scenario, progress=sys.stderr.isatty(), sinks=[sink] if sink else [])
        except BaseException:
            RunOutputs(sink=sink).abort()
            raise
        results[name] = (sim, res)
        if out is not None:
            (out / name).mkdir(exist_ok=True)
            write_outputs(out / name, res.metrics, res.log, sim.rows)
            if args.plot:
                from .plot import save_summary_png

                save_summary_png(res.log, sim.rows, res.metrics, scenario, out / name / f"{name}.png")
    hyp, lis = results["hypotrochoid"][1], results["lissajous"][1]
    rows = paper_claims(hyp.metrics, lis.metrics, hyp.log)
    header = ("claim", "paper", "twin", "")
    table = [header] + [(c, p, t, "pass" if ok else "MISS") for c, p, t, ok in rows]
    widths = [max(len(r[i]) for r in table) for i in range(4)]
    lines = ["| " + " | ".join(r[i].ljust(widths[i]) for i in range(4)) + " |" for r in table]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    print("\n".join(lines))
    if out is not None:
        print(f"wrote {out}/hypotrochoid and {out}/lissajous")
    return 0


def add_output_args(s: argparse.ArgumentParser) -> None:
    """--out, --json, --plot and the Rerun sinks, shared by sim, hil and replay."""
    s.add_argument("--out", metavar="DIR", help="write metrics.json and timeseries.csv here")
    s.add_argument("--json", action="store_true", help="print metrics.json to stdout")
    s.add_argument("--plot", metavar="FILE.png", help="write a summary figure (paths, errors, controls, wheels)")
    r = s.add_argument_group("Rerun (any mix; none means Rerun is not loaded at all)")
    r.add_argument("--rrd", metavar="FILE.rrd", help="save the recording; open it with `rerun FILE.rrd`")
    r.add_argument("--spawn", action="store_true", help="start a local Rerun viewer and stream to it")
    r.add_argument("--connect", nargs="?", const="", metavar="URL",
                   help="stream to a running viewer (default rerun+http://127.0.0.1:9876/proxy; a port or host:port)")
    r.add_argument("--serve", action="store_true",
                   help="serve the web viewer and the recording until Ctrl-C (see --bind, --web-port)")
    r.add_argument("--bind", default="127.0.0.1", metavar="ADDR",
                   help="address --serve listens on (default 127.0.0.1: this machine only)")
    r.add_argument("--grpc-port", type=int, default=9876, metavar="PORT", help="viewer gRPC port (default 9876)")
    r.add_argument("--web-port", type=int, default=9090, metavar="PORT", help="--serve web page port (default 9090)")
    r.add_argument("--display-rate", type=float, default=50.0, metavar="HZ",
                   help="3D poses per second of sim time (default 50; time series keep the control rate)")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("diffbot-twin")
    except PackageNotFoundError:  # a source tree that was never installed
        return "unknown (not installed)"


def _negative_values(argv: Sequence[str]) -> list[str]:
    """`--gains -1,0,0` as `--gains=-1,0,0`: argparse reads a value that starts with '-'
    as an option unless it is one plain number, so the range check never got to speak."""
    out: list[str] = []
    it = iter(argv)
    for a in it:
        out.append(a)
        if a.startswith("--") and "=" not in a:
            nxt = next(it, None)
            if nxt is None:
                break
            if len(nxt) > 1 and nxt[0] == "-" and (nxt[1].isdigit() or nxt[1] == "."):
                out[-1] = f"{a}={nxt}"
            else:
                out.append(nxt)
    return out


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="twin", description="Digital twin of a two-wheeled robot under a Lyapunov tracking law.")
    p.add_argument("--version", action="version", version=f"twin {_version()}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    s = sub.add_parser("sim", help="run one scenario headless and print its metrics")
    s.add_argument("scenario", nargs="?", default="hypotrochoid",
                   help="a built-in scenario (lissajous, hypotrochoid, circle, figure_eight, line, shove) or a .toml "
                        "file; default: hypotrochoid")
    s.add_argument("--duration", type=float, metavar="S", help="simulated time in s (overrides the scenario)")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key, e.g. controller.K1=0.2 (repeatable)")
    add_output_args(s)
    s.set_defaults(func=cmd_sim)
    pp = sub.add_parser("paper", help="run the paper's two experiments and print paper versus twin")
    pp.add_argument("--out", metavar="DIR", help="write each run's files under DIR/<experiment>/")
    pp.add_argument("--rrd", action="store_true",
                    help="with --out: a Rerun recording of each, DIR/<experiment>/<experiment>.rrd")
    pp.add_argument("--plot", action="store_true",
                    help="with --out: a summary figure of each, DIR/<experiment>/<experiment>.png")
    pp.set_defaults(func=cmd_paper)

    def many_args(q: argparse.ArgumentParser) -> None:
        q.add_argument("scenario", help="a built-in scenario or a .toml file (its disturbances act on every robot)")
        q.add_argument("--duration", type=float, metavar="S", help="simulated time in s (overrides the scenario)")
        q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario key")
        q.add_argument("--backend", default="local", choices=("local", "ray"),
                       help="run the batches here, or as Ray tasks (the ray extra)")
        q.add_argument("--address", metavar="ADDR", help="Ray cluster address (default: a local cluster)")
        q.add_argument("--chunk", type=int, default=64, metavar="N", help="robots per batch (default 64)")
        q.add_argument("--seed", type=int, default=1, help="random seed")
        q.add_argument("--json", action="store_true", help="print the result as JSON")

    t = sub.add_parser("tune", help="find gains that minimise an objective, a CMA-ES generation per batch")
    many_args(t)
    t.add_argument("--params", default="K1,K2", help="gains to tune, from K1,K2,kp,ki (default K1,K2)")
    t.add_argument("--budget", type=int, default=48, metavar="N", help="evaluations (robots simulated), default 48")
    t.add_argument("--objective", default="iae_x2", help="iae_x2 (default) or converged_at")
    t.add_argument("--popsize", type=int, metavar="N", help="CMA-ES population (default: its own, 6 for two gains)")
    t.add_argument("--save", metavar="FILE.toml", help="write the best gains as a scenario file to run or include")
    t.set_defaults(func=cmd_tune)

    w = sub.add_parser("sweep", help="Monte Carlo over model perturbations and initial poses")
    many_args(w)
    w.add_argument("--vary", action="append", default=[], metavar="NAME=LOW:HIGH",
                   help="a parameter and its range (repeatable): K1, K2, kp, ki, x0_m, y0_m, theta0_rad, "
                        "chassis_mass_kg, wheel_friction, motor_resistance_ohm, encoder_cpr")
    w.add_argument("--samples", type=int, default=64, metavar="N", help="number of runs (default 64)")
    w.add_argument("--out", metavar="DIR", help="write sweep.csv (one row per run) and summary.json here")
    w.set_defaults(func=cmd_sweep)
    # commands of packages that build on twin (the HIL ones: emulate, hil, replay,
    # bench) register themselves through an entry-point group, so twin imports none of them
    from importlib.metadata import entry_points

    for ep in sorted(entry_points(group="twin.commands"), key=lambda e: e.name):
        ep.load()(sub)
    return p


#: library argument names whose flag is not simply --name-with-dashes
_FLAGS = {"display_rate_hz": "--display-rate", "names": "--params", "telemetry_rate_hz": "--telemetry-rate",
          "firmware_rate_hz": "--firmware-rate"}


def flag_of(arg: str) -> str:
    """The flag a user types for a library argument (errors name arguments, the CLI flags)."""
    return _FLAGS.get(arg, "--" + arg.replace("_", "-"))


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be, so the same cleanup runs (a HIL run
    commands the robot to zero, a recording keeps its .partial name)."""


def _on_sigterm(signum, frame):
    raise Terminated


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(_negative_values(sys.argv[1:] if argv is None else argv))
    except SystemExit as e:  # a usage error (its one line is printed) or --help
        return e.code if isinstance(e.code, int) else 2
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return int(args.func(args))
    except TwinError as e:
        print(f"twin: {e.render(flag_of)}", file=sys.stderr)
        return getattr(e, "exit_code", 2)
    except KeyboardInterrupt as e:
        how = "terminated" if isinstance(e, Terminated) else "interrupted"
        print(f"twin: {how}; no output files were written for the unfinished run "
              "(a Rerun recording stays as <name>.partial.rrd)", file=sys.stderr)
        return 143 if isinstance(e, Terminated) else 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())

