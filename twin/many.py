"""Many twins at once: gain tuning (CMA-ES) and Monte Carlo sweeps, on batches, local or on Ray.

    runner = Runner(resolve_raw("hypotrochoid", ["duration_s=60.0"]), backend="local")
    best = tune(runner, names=("K1", "K2"), budget=48)
    table = sweep(runner, {"chassis_mass_kg": (0.9, 1.5)}, samples=200, seed=1)

Work is cut into chunks of at most `chunk` robots; each chunk is one `twin.batch.BatchRun`
(one `mujoco.batch.Batch`), run in this process (`local`) or as one Ray task (`ray`,
the optional `ray` extra: `ray.init(address=...)` for a cluster, a local cluster when no
address is given). The chunks are the same on both backends, and a robot's numbers do
not depend on which process ran its chunk, so a seeded sweep gives the same table on
both (a test holds it).

Tuning uses CMA-ES (the `cma` package) on the logarithms of the gains: the gains are
positive and matter by ratio, and CMA-ES needs no gradient, copes with the noise that
encoder quantization puts in the objective, and evaluates a whole generation at once,
which is one batch. Objectives (`OBJECTIVES`):
- `iae_x2`: the integral of |X2| over the run (m s), plus 0.5 m s per unit of the
  fraction of time spent saturated, so that gains buying tracking with a saturated
  motor do not win;
- `converged_at`: the time (s) from which the path error stays under 5 cm, or twice
  the duration when it never does.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .batch import BatchRun
from .errors import ScenarioError, require
from .scenario import from_dict

SATURATION_WEIGHT_M_S = 0.5


def _x2_integral(log: dict[str, np.ndarray], i: int, dt: float) -> float:
    return float(np.sum(np.abs(log["X2"][:, i])) * dt)


def objective_iae_x2(metrics: dict[str, Any], log, i: int, dt: float) -> float:
    return _x2_integral(log, i, dt) + SATURATION_WEIGHT_M_S * metrics["saturated_fraction"]


def objective_converged_at(metrics: dict[str, Any], log, i: int, dt: float) -> float:
    c = metrics["converged_at_s"]["0.05"]
    return 2.0 * metrics["duration_s"] if c is None else float(c)


OBJECTIVES: dict[str, Callable] = {"iae_x2": objective_iae_x2, "converged_at": objective_converged_at}


def _run_chunk(raw: dict[str, Any], params: dict[str, list[float]], objective: str | None,
               nthread: int, progress: Callable[[float], None] | None = None) -> list[dict]:
    """One batch: per robot, its metrics (and its objective when asked). Runs anywhere;
    `progress` (local runs only) sees the fraction of the batch's run done."""
    sc = from_dict(copy.deepcopy(raw))
    batch = BatchRun(sc, {k: np.asarray(v) for k, v in params.items()}, nthread=nthread)
    res = batch.run(progress)
    for m in res.metrics:
        m.pop("wall_time_s", None)
        m.pop("real_time_factor", None)
    dt = 1.0 / batch.control_rate_hz
    out = []
    for i, m in enumerate(res.metrics):
        row = {"metrics": m, "params": {k: float(v[i]) for k, v in res.params.items()}}
        row["x2_integral_m_s"] = _x2_integral(res.log, i, dt)
        if objective is not None:
            row["objective"] = OBJECTIVES[objective](m, res.log, i, dt)
        out.append(row)
    return out


@dataclass
class Runner:
    """Where chunks run. `backend`: "local" (this process) or "ray". `raw` is the
    scenario as `twin.scenario.resolve_raw` gives it, so a worker needs no files."""

    raw: dict[str, Any]
    backend: str = "local"
    address: str | None = None
    chunk: int = 64
    nthread: int = 0
    evaluations: int = 0
    _ray: Any = field(default=None, repr=False)
    _remote: Any = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.backend not in ("local", "ray"):
            raise ScenarioError(f" must be local or ray, got '{self.backend}'", arg="backend")
        if self.chunk < 1:
            raise ScenarioError(f" must be >= 1, got {self.chunk}", arg="chunk")
        if self.backend == "ray":
            try:
                import ray
            except ImportError:
                from .errors import install_hint

                raise ScenarioError(f"ray needs the ray extra: {install_hint('ray')}", arg="backend") from None
            if not ray.is_initialized():
                try:
                    ray.init(address=self.address, include_dashboard=False, log_to_driver=False,
                             configure_logging=False)
                except (ConnectionError, RuntimeError, ValueError) as e:
                    raise ScenarioError(f"cannot reach the Ray cluster at {self.address or 'a new local one'}: "
                                        f"{str(e).splitlines()[0]}") from None
            self._ray = ray
            self._remote = ray.remote(num_cpus=1)(_run_chunk)  # registered once, not per generation
        self.scenario = from_dict(copy.deepcopy(self.raw))  # checks it here, before any work is sent

    def start_gains(self) -> dict[str, float]:
        """The gains the scenario runs with, resolved as a run resolves them."""
        from .config import resolve
        from .model import load_robot

        sc = self.scenario
        return resolve(sc, load_robot(sc.model, timestep_s=sc.physics_timestep_s)).gains()

    def run(self, params: dict[str, np.ndarray], objective: str | None = None, *,
            progress: Callable[[float], None] | None = None) -> list[dict]:
        """Every robot's row, in the order of `params`. `progress(fraction of the robots
        done)`: locally as each batch runs (the robots of a chunk advance together), on
        Ray as each chunk finishes."""
        n = len(next(iter(params.values()))) if params else 1
        starts = list(range(0, n, self.chunk))
        chunks = [{k: [float(x) for x in np.asarray(v)[s:s + self.chunk]] for k, v in params.items()} for s in starts]
        sizes = [min(self.chunk, n - s) for s in starts]
        self.evaluations += n
        if self.backend == "local":
            rows, done = [], 0
            for c, size in zip(chunks, sizes, strict=True):
                within = None if progress is None else (lambda f, d=done, s=size: progress((d + f * s) / n))
                rows += _run_chunk(self.raw, c, objective, self.nthread, within)
                done += size
                if progress is not None:
                    progress(done / n)
            return rows
        futures = [self._remote.remote(self.raw, c, objective, 1) for c in chunks]
        if progress is not None:
            size_of = dict(zip(futures, sizes, strict=True))
            pending, done = list(futures), 0
            while pending:
                ready, pending = self._ray.wait(pending, num_returns=1)
                done += sum(size_of[f] for f in ready)
                progress(done / n)
        return [row for part in self._ray.get(futures) for row in part]

    def close(self) -> None:
        if self._ray is not None and self.address is None:
            self._ray.shutdown()


# -- tuning -------------------------------------------------------------------------------

TUNABLE = ("K1", "K2", "kp", "ki")
BOUNDS = {"K1": (1e-3, 20.0), "K2": (1e-2, 100.0), "kp": (1e-4, 1.0), "ki": (1e-3, 10.0)}


def _summary(row: dict, names: Sequence[str]) -> dict[str, Any]:
    m = row["metrics"]
    return {
        "params": {k: row["params"][k] for k in names},
        "objective": row["objective"],
        "converged_at_s": m["converged_at_s"],
        "lateral_error_final_m": m["lateral_error_final_m"],
        "lateral_error_mean_last_20s_m": m["lateral_error_mean_last_20s_m"],
        "path_error_mean_last_20s_m": m["path_error_mean_last_20s_m"],
        "x2_integral_m_s": row["x2_integral_m_s"],
        "saturated_fraction": m["saturated_fraction"],
        "max_wheel_speed_rad_s": m["max_wheel_speed_rad_s"],
    }


def tune(runner: Runner, *, names: Sequence[str] = ("K1", "K2"), budget: int = 48, objective: str = "iae_x2",
         seed: int = 1, popsize: int | None = None, progress=None) -> dict[str, Any]:
    """CMA-ES over log(gains), a generation per batch; the scenario's gains are the start
    and the baseline. Returns {"baseline", "best", "evaluations", "generations"}."""
    require("cma", "tune", "tuning")
    import cma

    if objective not in OBJECTIVES:
        raise ScenarioError(f"unknown objective '{objective}'; known: {', '.join(OBJECTIVES)}")
    for name in names:
        if name not in TUNABLE:
            raise ScenarioError(f"'{name}' cannot be tuned; tunable: {', '.join(TUNABLE)}", arg="names")
    if budget < 2:
        raise ScenarioError(f" must be >= 2 evaluations, got {budget}", arg="budget")
    start = runner.start_gains()
    x0 = [math.log(start[k]) for k in names]
    lo = [math.log(BOUNDS[k][0]) for k in names]
    hi = [math.log(BOUNDS[k][1]) for k in names]
    opts = {"seed": seed, "bounds": [lo, hi], "verbose": -9}
    if popsize:
        opts["popsize"] = popsize
    es = cma.CMAEvolutionStrategy(x0, 0.5, opts)
    used = 0
    baseline = None
    best = None
    generation = 0
    while used < budget and not es.stop():
        xs = es.ask()
        xs = xs[: max(1, budget - used)] if len(xs) > budget - used else xs
        params = {k: np.exp([x[j] for x in xs]) for j, k in enumerate(names)}
        if baseline is None:  # the paper's (the scenario's) gains ride along in the first batch
            for k in names:
                params[k] = np.append(params[k], start[k])
        rows = runner.run(params, objective)
        if baseline is None:
            baseline = rows.pop()
        used += len(xs)
        values = [r["objective"] for r in rows]
        if len(xs) == es.popsize:
            es.tell(xs, values)
        for r in rows:
            if best is None or r["objective"] < best["objective"]:
                best = r
        generation += 1
        if progress is not None:
            progress(generation, used, best["objective"])
        if len(xs) < es.popsize:
            break
    return {"baseline": _summary(baseline, names), "best": _summary(best, names),
            "evaluations": used + 1, "generations": generation, "objective": objective}


def tuned_toml(result: dict[str, Any], *, include: str, command: str) -> str:
    """A scenario file with the best gains: run it, or include it from another."""
    b, base = result["best"], result["baseline"]
    lines = [
        f"# {command}",
        f"# objective {result['objective']}: {b['objective']:.6g} (the starting gains: {base['objective']:.6g}), "
        f"{result['evaluations']} evaluations",
        f'include = "{include}"',
        "",
    ]
    ctl = {k: v for k, v in b["params"].items() if k in ("K1", "K2")}
    fw = {k: v for k, v in b["params"].items() if k in ("kp", "ki")}
    if ctl:
        lines += ["[controller]"] + [f"{k} = {v!r}" for k, v in ctl.items()] + [""]
    if fw:
        lines += ["[firmware]"] + [f"{k} = {v!r}" for k, v in fw.items()] + [""]
    return "\n".join(lines)


# -- sweeps -------------------------------------------------------------------------------

SWEEP_METRICS = ("lateral_error_final_m", "lateral_error_mean_last_20s_m", "path_error_mean_last_20s_m",
                 "converged_at_s.0.05", "max_wheel_speed_rad_s", "saturated_fraction", "x2_integral_m_s")


def sweep_metrics(scenario) -> tuple[str, ...]:
    """SWEEP_METRICS, then each disturbance's peak path error and recovery time per robot
    (`disturbances.<i>.<key>`: the order of the scenario's disturbances by start time)."""
    dist = sorted(scenario.disturbances, key=lambda d: d.start_s)
    extra = tuple(f"disturbances.{i}.{k}" for i in range(len(dist))
                  for k in ("peak_path_error_m", "recovered_after_s"))
    return SWEEP_METRICS + extra


def _metric(row: dict, name: str) -> float:
    if name == "x2_integral_m_s":
        return row["x2_integral_m_s"]
    if name.startswith("converged_at_s."):
        v = row["metrics"]["converged_at_s"][name.split(".", 1)[1]]
    elif name.startswith("disturbances."):
        _, i, key = name.split(".", 2)
        v = row["metrics"]["disturbances"][int(i)][key]
    else:
        v = row["metrics"][name]
    return math.nan if v is None else float(v)


def sweep(runner: Runner, vary: dict[str, tuple[float, float]], *, samples: int, seed: int,
          progress: Callable[[float], None] | None = None) -> dict[str, Any]:
    """Uniform samples of the varied parameters (seeded); the distribution of each metric.
    `progress` as for `Runner.run`."""
    if samples < 1:
        raise ScenarioError(f" must be >= 1, got {samples}", arg="samples")
    rng = np.random.default_rng(seed)
    draws = {k: rng.uniform(lo, hi, samples) for k, (lo, hi) in vary.items()}
    rows = runner.run(draws, progress=progress)
    names = sweep_metrics(runner.scenario)
    table = {name: np.array([_metric(r, name) for r in rows]) for name in names}
    conv = table["converged_at_s.0.05"]
    summary = {}
    for name, v in table.items():
        ok = v[np.isfinite(v)]
        summary[name] = ({"median": float(np.median(ok)), "p05": float(np.percentile(ok, 5)),
                          "p95": float(np.percentile(ok, 95))} if len(ok) else
                         {"median": None, "p05": None, "p95": None})
    return {"samples": samples, "seed": seed, "vary": {k: list(v) for k, v in vary.items()},
            "converged_fraction": float(np.mean(np.isfinite(conv))), "metrics": summary,
            "metric_names": list(names),
            "rows": [{"params": r["params"], **{n: _metric(r, n) for n in names}} for r in rows]}
