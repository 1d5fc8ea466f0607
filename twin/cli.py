"""The `twin` command.

    twin sim hypotrochoid --out runs/h --json
    twin sim my_run.toml --set controller.K1=0.2 --duration 30
    twin paper --out runs/paper

User errors (a `TwinError`) print one line, `twin: <what is wrong>`, and exit 2; argparse
usage errors exit 2 as well. Nothing is written for a run that fails before it ends, and
an output folder the run created is removed again if it is still empty (`RunOutputs.abort`);
what a command writes, it lists.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from .errors import ScenarioError, TwinError
from .summary import claims_table, columns, describe, fmt, paper_claims, summary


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


def runnable_raw(source: str, overrides: Sequence[str], *, duration: float | None
                 ) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """As `scenario_raw`, for a run that ends at the scenario's end (sim, tune, sweep):
    without the scenario's disturbances that start after it, and those left out; a start
    after the end that --set gave is an error."""
    from .scenario import without_late_disturbances

    items = list(overrides)
    return without_late_disturbances(scenario_raw(source, items, duration=duration), items)


def _load_checked(scenario):
    """The scenario's robot, its rates checked against it: a timestep the model refuses
    is refused before any output is opened, so it leaves nothing behind."""
    from .config import resolve
    from .model import load_robot

    robot = load_robot(scenario.model, timestep_s=scenario.physics_timestep_s)
    resolve(scenario, robot)
    return robot


def _run(scenario, *, progress: bool, sinks=(), robot=None):
    from .sim import Simulation

    sim = Simulation(scenario, sinks=sinks, robot=robot)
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


@dataclass
class RunOutputs:
    """What a run writes and where it logs, checked before the run starts."""

    out_dir: Any = None  # a twin.outputs.OutDir
    plot: Any = None
    sink: Any = None
    record: Any = None  # the session file of a HIL run (--record), checked
    #: folders made for an output file (twin.outputs.check_output_file), removed if left empty
    created: list = field(default_factory=list)

    @property
    def out(self):
        return None if self.out_dir is None else self.out_dir.path

    def abort(self, exc: BaseException | None = None) -> None:
        """After a failed run (`exc`, by default the exception being handled): what was
        logged stays, under the .partial.rrd name, and a note on `exc` names that file for
        the one line `main` prints; folders the run created and left empty go."""
        exc = sys.exception() if exc is None else exc
        try:
            if self.sink is not None:
                try:
                    self.sink.close(complete=False)
                except Exception as e:  # the run's own failure is the one to report, not hidden by this
                    if exc is not None:
                        exc.add_note(f"closing the Rerun recording failed too ({type(e).__name__}: {e})")
                finally:
                    self.sink.release_viewers()
                kept = self.sink.partial_path
                if exc is not None and kept is not None and kept.exists():
                    exc.add_note(f"the Rerun recording up to then is {kept}")
        finally:
            if self.out_dir is not None:
                self.out_dir.discard()
            from .outputs import discard_made

            discard_made(self.created)


def prepare_outputs(args: argparse.Namespace, recording_name: str) -> RunOutputs:
    """--out, --plot and the Rerun sinks of `add_output_args`, opened (or refused) now, so a
    typo costs no run time."""
    from .outputs import OutDir

    if not (math.isfinite(args.display_rate) and args.display_rate > 0):
        raise ScenarioError(f"--display-rate must be > 0 Hz, got {args.display_rate:g}")
    o = RunOutputs()
    o.out_dir = OutDir.make(args.out, arg="out") if args.out else None
    try:
        if getattr(args, "record", None):
            from .outputs import check_output_file

            # a session of a real robot may be unrepeatable: never replaced silently
            o.record = check_output_file(args.record, arg="record", overwrite=getattr(args, "force", False),
                                         created=o.created)
        if args.plot:
            from .plot import check_png_path

            o.plot = check_png_path(args.plot, o.created)
        targets = _rerun_targets(args)
        if targets is not None:
            from .rerun_log import RerunSink

            o.sink = RerunSink(targets, recording_name=recording_name, display_rate_hz=args.display_rate)
    except BaseException:
        o.abort()
        raise
    return o


def _print_written(written: Sequence[Any], *, json_mode: bool) -> None:
    """Every file a command wrote, on one line: on stdout after a table, on stderr when
    stdout is JSON."""
    if written:
        print("  wrote " + ", ".join(str(w) for w in written), file=sys.stderr if json_mode else sys.stdout)


def finish_outputs(args: argparse.Namespace, o: RunOutputs, result, rows: int, scenario,
                   extra_lines: Sequence[str] = (), *, summary_text: str | None = None) -> None:
    """Write the run's files, print its summary (`summary_text`, or the tracking summary)
    or JSON, and serve if asked."""
    from .outputs import metrics_json, write_outputs

    written = []
    rec = result.record
    # the run is done: a file that cannot be written now (a full disk, a folder removed
    # during the run) still leaves the summary printed, then one line names it
    failed: tuple[str, Any, OSError] | None = None
    try:
        if o.out is not None:
            write_outputs(o.out, result.metrics, result.log, rows, chunks=rec.chunks() if rec is not None else None)
            written += [o.out / "metrics.json", o.out / "timeseries.csv"]
    except OSError as e:
        failed = ("out", o.out, e)
    try:
        if o.plot is not None:
            from .plot import save_summary_png

            # a long run's figure draws every k-th row, read a chunk at a time
            log, n = rec.thinned() if rec is not None else (result.log, rows)
            written.append(save_summary_png(log, n, result.metrics, scenario, o.plot))
    except OSError as e:
        failed = failed or ("plot", o.plot, e)
    if o.sink is not None and o.sink.rrd_path is not None:
        written.append(o.sink.rrd_path)
    if o.record is not None and o.record.exists():
        written.append(o.record)
    if args.json:
        print(metrics_json(result.metrics))
    else:
        print(summary(result.metrics) if summary_text is None else summary_text)
        for line in extra_lines:
            print(f"  {line}")
    _print_written(written, json_mode=args.json)
    if failed is not None:
        flag, path, e = failed
        _raise_late(e, flag, path, what="the run's figures are printed above")
    if o.sink is not None and o.sink.serve_url is not None:
        _serve_until_interrupted(o.sink.serve_url, o.sink)


def cmd_sim(args: argparse.Namespace) -> int:
    from .scenario import from_dict

    # every input is checked before the run, so a typo costs no simulated time
    raw, not_applied = runnable_raw(args.scenario, args.set, duration=args.duration)
    scenario = from_dict(raw)
    robot = _load_checked(scenario)
    o = prepare_outputs(args, scenario.name)
    try:
        sim, result = _run(scenario, progress=sys.stderr.isatty(), sinks=[o.sink] if o.sink else [], robot=robot)
    except BaseException:
        o.abort()
        raise
    result.metrics["disturbances_not_applied"] = not_applied
    finish_outputs(args, o, result, sim.rows, scenario)
    return 0


def _runner(args: argparse.Namespace):
    """The Runner of tune and sweep, and the disturbances left out as after the run's end."""
    from .many import Runner

    raw, not_applied = runnable_raw(args.scenario, args.set, duration=args.duration)
    return Runner(raw, backend=args.backend, address=args.address, chunk=args.chunk), not_applied


def _not_applied_lines(not_applied: Sequence[dict[str, Any]], duration_s: float) -> list[str]:
    from .summary import not_applied_line

    return [": ".join(not_applied_line(d, duration_s)) for d in not_applied]


def cmd_tune(args: argparse.Namespace) -> int:
    import json

    from .many import tune, tuned_toml

    names = tuple(n.strip() for n in args.params.split(",") if n.strip())
    save = None
    created: list = []
    if args.save:
        from pathlib import Path

        from .outputs import check_output_file

        if args.scenario.endswith(".toml") and Path(args.save).resolve() == Path(args.scenario).resolve():
            raise ScenarioError(f" '{args.save}' is the scenario being tuned: the saved file includes the scenario it "
                                "tunes, so it cannot replace it; give another name", arg="save")
        save = check_output_file(args.save, arg="save", suffix=".toml", created=created)
    try:
        runner, not_applied = _runner(args)
    except BaseException:
        from .outputs import discard_made

        discard_made(created)
        raise
    try:
        def progress(gen: int, used: int, best: float) -> None:
            if not args.json:
                print(f"  generation {gen}: {used} evaluated, best objective {best:.6g}", file=sys.stderr)

        result = tune(runner, names=names, budget=args.budget, objective=args.objective, seed=args.seed,
                      popsize=args.popsize, progress=progress)
    except BaseException:
        from .outputs import discard_made

        discard_made(created)
        raise
    finally:
        runner.close()
    # the gains are printed whether or not the file can be written: a late write failure
    # (a full disk, a folder removed during the run) must not lose the result
    failed = _write_late(save, lambda: tuned_toml(result, include=_include_path(args.scenario),
                                                  command="twin " + " ".join(sys.argv[1:])))
    result["disturbances_not_applied"] = not_applied
    written = [save] if save is not None and failed is None else []
    if args.json:
        print(json.dumps(result, indent=2))
        _print_written(written, json_mode=True)
        _raise_late(failed, "save", save)
        return 0
    b, base = result["best"], result["baseline"]
    duration = runner.scenario.duration_s
    unit = {"iae_x2": " m s", "converged_at": " s"}.get(result["objective"], "")
    rows = [("", "starting gains", "best")]
    for k in b["params"]:
        rows.append((k, fmt(base["params"][k]), fmt(b["params"][k])))
    rows.append((f"objective ({result['objective']})", fmt(base["objective"], unit), fmt(b["objective"], unit)))
    names = ["x2_integral_m_s", *(f"converged_at_s.{thr}" for thr in base["converged_at_s"]),
             "lateral_error_final_m", "lateral_error_mean_last_20s_m", "path_error_mean_last_20s_m",
             "saturated_fraction", "max_wheel_speed_rad_s"]
    for name in names:
        label, show = describe(name, duration_s=duration)
        rows.append((label, show(_tuned_value(base, name)), show(_tuned_value(b, name))))
    print(columns(rows))
    for line in _not_applied_lines(not_applied, duration):
        print(f"  {line}")
    print(f"  {result['evaluations']} evaluations in {result['generations']} generations")
    _print_written(written, json_mode=False)
    _raise_late(failed, "save", save)
    return 0


def _include_path(scenario: str) -> str:
    from pathlib import Path

    return scenario if not scenario.endswith(".toml") else str(Path(scenario).resolve())


def _write_late(path, text: Callable[[], str]) -> OSError | None:
    """Write a finished result's file; the error, if the write failed, for `_raise_late`
    after the result itself is printed."""
    if path is None:
        return None
    from .outputs import atomic_write

    try:
        atomic_write(path, lambda f: f.write(text()))
    except OSError as e:
        return e
    return None


def _raise_late(failed: OSError | None, arg: str, path, *, what: str = "the result is printed above") -> None:
    if failed is not None:
        from .errors import SinkError

        raise SinkError(f"cannot write '{path}' ({failed.strerror or failed}); {what}", arg=arg)


def _tuned_value(row: dict[str, Any], name: str):
    if name.startswith("converged_at_s."):
        return row["converged_at_s"][name.split(".", 1)[1]]
    return row[name]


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
    runner, not_applied = _runner(args)
    out_dir = None
    try:
        if args.out:
            from .outputs import OutDir

            out_dir = OutDir.make(args.out, arg="out")
        cb = _progress(sys.stderr.isatty())
        result = sweep(runner, vary, samples=args.samples, seed=args.seed, progress=cb)
        if cb is not None:
            cb(1.0)
    except BaseException:
        if out_dir is not None:
            out_dir.discard()
        raise
    finally:
        runner.close()
    result["disturbances_not_applied"] = not_applied
    written = []
    if out_dir is not None:
        from .outputs import atomic_write

        out = out_dir.path

        def write_csv(f):
            w = csv.writer(f)
            names = list(vary)
            w.writerow([*names, *result["metric_names"]])
            for r in result["rows"]:
                w.writerow([repr(r["params"][n]) for n in names] + [repr(r[m]) for m in result["metric_names"]])

        atomic_write(out / "sweep.csv", write_csv)
        atomic_write(out / "summary.json", lambda f: f.write(json.dumps(
            {k: v for k, v in result.items() if k != "rows"}, indent=2) + "\n"))
        written = [out / "sweep.csv", out / "summary.json"]
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "rows"}, indent=2))
        _print_written(written, json_mode=True)
        return 0
    sc = runner.scenario
    dist = [(d.kind, d.start_s) for d in sorted(sc.disturbances, key=lambda d: d.start_s)]
    rows = [("", "median", "5th percentile", "95th percentile")]
    for name, d in result["metrics"].items():
        label, show = describe(name, duration_s=sc.duration_s, disturbances=dist)
        # a quantile over no finite value: a time no run reached reads "never"
        rows.append((label, *(show(d[q]) for q in ("median", "p05", "p95"))))
    print(f"  {result['samples']} samples (seed {result['seed']}), varying "
          + ", ".join(f"{k} {lo:g}..{hi:g}" for k, (lo, hi) in vary.items()))
    print(columns(rows))
    for line in _not_applied_lines(not_applied, sc.duration_s):
        print(f"  {line}")
    print(f"  converged (path error < 5 cm): {100 * result['converged_fraction']:.0f} % of the runs"
          " (the times above are of the runs that got there)")
    _print_written(written, json_mode=False)
    return 0


def cmd_paper(args: argparse.Namespace) -> int:
    import json

    from .outputs import OutDir, write_outputs

    if (args.rrd or args.plot) and not args.out:
        raise ScenarioError("--rrd and --plot of twin paper write under --out DIR; give --out")
    out_dir = OutDir.make(args.out, arg="out") if args.out else None
    results = {}
    written: list[Any] = []
    try:
        for name in ("hypotrochoid", "lissajous"):
            print(f"running {name} ...", file=sys.stderr)
            scenario = run_scenario(name, [], duration=None)
            sink = None
            if args.rrd and out_dir is not None:
                from .rerun_log import RerunSink, RerunTargets

                sink = RerunSink(RerunTargets(rrd=out_dir.subdir(name) / f"{name}.rrd"), recording_name=name)
            try:
                sim, res = _run(scenario, progress=sys.stderr.isatty(), sinks=[sink] if sink else [])
            except BaseException:
                RunOutputs(sink=sink).abort()
                raise
            results[name] = (sim, res)
            if out_dir is not None:
                where = out_dir.subdir(name)
                write_outputs(where, res.metrics, res.log, sim.rows)
                written += [where / "metrics.json", where / "timeseries.csv"]
                if args.plot:
                    from .plot import save_summary_png

                    written.append(save_summary_png(res.log, sim.rows, res.metrics, scenario, where / f"{name}.png"))
                if sink is not None and sink.rrd_path is not None:
                    written.append(sink.rrd_path)
    except BaseException:
        if out_dir is not None:
            out_dir.discard()  # only what is still empty: a finished experiment's files stay
        raise
    hyp, lis = results["hypotrochoid"][1], results["lissajous"][1]
    claims = paper_claims(hyp.metrics, lis.metrics, hyp.log)
    if args.json:
        print(json.dumps({"claims": [c.as_json() for c in claims]}, indent=2))
    else:
        print(claims_table(claims))
    _print_written(written, json_mode=args.json)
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
    pp.add_argument("--json", action="store_true",
                    help="print the table as JSON: each claim, the paper's figure, the twin's (value, unit), the "
                         "threshold and the verdict")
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
_FLAGS = {"display_rate_hz": "--display-rate", "duration_s": "--duration", "names": "--params",
          "telemetry_rate_hz": "--telemetry-rate", "firmware_rate_hz": "--firmware-rate"}


def flag_of(arg: str) -> str:
    """The flag a user types for a library argument (errors name arguments, the CLI flags)."""
    return _FLAGS.get(arg, "--" + arg.replace("_", "-"))


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be, so the same cleanup runs (a HIL run
    commands the robot to zero, a recording keeps its .partial name)."""


def _on_sigterm(signum, frame):
    raise Terminated


def _notes(e: BaseException) -> str:
    """What the cleanup kept, noted on the exception (`RunOutputs.abort`), on the same line."""
    return "".join(f"; {n}" for n in getattr(e, "__notes__", ()))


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
        print(f"twin: {e.render(flag_of)}{_notes(e)}", file=sys.stderr)
        return getattr(e, "exit_code", 2)
    except KeyboardInterrupt as e:
        how = "terminated" if isinstance(e, Terminated) else "interrupted"
        print(f"twin: {how}; no output files were written for the unfinished run{_notes(e)}", file=sys.stderr)
        return 143 if isinstance(e, Terminated) else 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())

