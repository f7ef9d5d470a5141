"""Minimal-horizon maps over initial states: where Problem 1 is feasible at t = 0, and from which horizon.

The feasible set of the quasi-infinite-horizon problem at horizon T_p is the controller's region of
attraction (Theorem 1: D, the set of states from which Problem 1 is feasible at t = 0), so the
map x0 -> shortest feasible T_p shows the paper's claim (controller A's terminal ingredients allow
shorter horizons than B's) over a whole set of initial states instead of the four of Table 1.

Per point: the shortest feasible horizon N delta, N = 1 .. N_max, found by
:func:`rti_qih.horizon.shortest_feasible` (every N checked in turn with the reference NLP's phase-1
verdict; None when no N up to N_max is feasible).  Each point is computed from its own initial
state only: no start is borrowed from a neighbouring grid point, because the phase-1 verdict is
local (SLSQP) and a borrowed start could turn an "infeasible" into "feasible" depending on which
neighbour happened to be finished first, i.e. on the worker count and the chunking.  The map is
therefore the same whatever the engine, the worker count, the chunk size or the order of
completion.  What is shared is only what cannot change a result: the OCPs of one chunk are built
once per horizon, and each worker process keeps its terminal designs.

Engines (:func:`minimal_horizon_map`):
  * ``workers=1``: in this process, point by point;
  * ``workers=N`` (default: all cores available to this process): N local processes (spawned,
    so the same on every platform), tasks are chunks of consecutive points;
  * ``scheduler=ADDRESS`` or a ``distributed.Client``: the Dask cluster's workers, the same chunks
    as tasks (needs the ``distributed`` package, the ``[dask]`` extra, and rti_qih importable on the
    workers).
The factory (horizon [s] -> OCP) goes to the workers by pickling for local processes
(``pickle``: a module-level function, a ``functools.partial`` of one, or an instance of a module-level
class such as :class:`RobotProblem` or :class:`rti_qih.problem.ProblemHorizon`, which holds a
problem file's path: the workers read the file, and its spec file, at that path) and by Dask's cloudpickle on a cluster; the OCP itself
(model kernels are modules) is built on the worker.  Spawned processes import the caller's main
module, so a script that maps with workers > 1 keeps its work under ``if __name__ == "__main__":``.

BLAS threads: SLSQP's subproblems are small dense least-squares problems, for which a
multi-threaded BLAS only adds synchronisation, which on a loaded machine costs several times the
work itself (docs/benchmarks.md, region maps).
The map therefore runs with single-threaded BLAS in every engine (threadpoolctl): in this process
for the duration of the call, in worker processes for their lifetime.  The same thread count in
every engine also keeps their floating-point operations identical.

Resume (``resume=PATH``, :class:`rti_qih.resume_log.ResumeLog`): every point is appended to the
file as its chunk arrives, one line per point; a later call with the same file computes only the
points not in it, and a file of another problem or grid is refused.  A point counts as finished
when its result has reached this process: a killed run loses at most the chunks in flight.
"""
from __future__ import annotations

import hashlib
import math
import multiprocessing
import os
import pickle
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from functools import partial
from typing import Callable

import numpy as np
from threadpoolctl import threadpool_limits

from rti_qih.horizon import shortest_feasible
from rti_qih.ocp import OCP, configuration
from rti_qih.resume_log import ResumeLog
from rti_qih.robot_example import CONTROLLERS, robot_problem
from rti_qih.validation import as_finite_array, positive_float, positive_int

#: Version of the resume file's format and of the per-point semantics it records.
RESUME_FORMAT = "rti_qih.region/1"
#: Largest number of points per task of the parallel engines.
MAX_CHUNK = 8
#: Significant digits of the numbers that identify a problem in the resume file's header.
FINGERPRINT_DIGITS = 10
#: Tasks per worker aimed at (load balance: points near the boundary of the region cost most).
CHUNKS_PER_WORKER = 4


def local_cores() -> int:
    """CPU cores available to this process."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@dataclass(frozen=True)
class RobotProblem:
    """The robot example's OCP as a function of the horizon [s] (picklable):
    ``RobotProblem("A", "paper")(1.0)`` is ``robot_problem("A", "paper", horizon=1.0)``."""

    controller: str
    config: str

    def __post_init__(self):
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller: expected one of {list(CONTROLLERS)}, got {self.controller!r}")
        configuration(self.config)

    def __call__(self, horizon_s: float) -> OCP:
        return robot_problem(self.controller, self.config, horizon=horizon_s)


@dataclass
class RegionMap:
    """Result of :func:`minimal_horizon_map`.

    min_horizon_s (n,): the shortest feasible horizon [s] per state, NaN where no horizon up to
    max_horizon_s is feasible.  horizons_s (N_max,): the candidate horizons delta, 2 delta, ...
    [s].  points: n; computed: points computed by this call (the others came from the resume
    file); wall_time_s: this call's wall time; workers: processes (local) or Dask worker threads;
    engine: "local" or "dask"; scheduler: the Dask scheduler's address or None.
    """

    min_horizon_s: np.ndarray
    horizons_s: tuple
    max_horizon_s: float
    points: int
    computed: int
    wall_time_s: float
    workers: int
    engine: str
    scheduler: str | None

    def feasible_fraction(self) -> dict[float, float]:
        """{T_p [s]: fraction of the states whose shortest feasible horizon is <= T_p} per candidate
        horizon (the share of the states from which the controller with horizon T_p starts
        feasible, counting a state once it is feasible at some horizon up to T_p)."""
        with np.errstate(invalid="ignore"):
            return {T: float(np.mean(self.min_horizon_s <= T + 1e-9)) for T in self.horizons_s}


def _horizon(N: int, delta: float) -> float:
    return round(N * delta, 12)


#: True once this worker process has set its BLAS libraries to one thread (:func:`_chunk`).
_WORKER_BLAS_SINGLE = False


def _chunk(factory: Callable[[float], OCP], delta: float, n_max: int, tol: float,
           items: list[tuple[int, list[float]]]) -> list[tuple[int, int | None]]:
    """The task of every engine: [(index, shortest feasible N or None)] for [(index, x0)].  A worker
    process whose parent has died exits before its next point instead of finishing the chunk.
    In a worker process, BLAS runs single-threaded (module docstring, "BLAS threads")."""
    ocps: dict[int, OCP] = {}

    def ocp_of(N: int) -> OCP:
        if N not in ocps:
            ocps[N] = factory(_horizon(N, delta))
        return ocps[N]

    global _WORKER_BLAS_SINGLE
    parent = multiprocessing.parent_process()  # None in the main process
    if parent is not None and not _WORKER_BLAS_SINGLE:  # a worker process: for its lifetime (see _blas)
        threadpool_limits(limits=1, user_api="blas")
        _WORKER_BLAS_SINGLE = True
    out = []
    for i, x0 in items:
        if parent is not None and not parent.is_alive():  # the coordinator was killed: stop, nothing to deliver
            os._exit(1)
        out.append((i, shortest_feasible(ocp_of, np.asarray(x0), range(1, n_max + 1), tol=tol)))
    return out


def _fingerprint(ocp: OCP) -> str:
    """SHA-256 over everything of the OCP that decides feasibility (model, terminal ingredients,
    grid, bounds), numbers to FINGERPRINT_DIGITS significant digits: the terminal level and P come
    out of an optimisation whose last bits depend on the BLAS library and its thread count, and
    a resumed run must recognise its own problem."""
    t = ocp.terminal
    numbers = [float(t.alpha), ocp.delta, ocp.h]
    for arr in (ocp.model.p, t.P, t.K, ocp.u_min, ocp.u_max, ocp.h_min, ocp.h_max):
        numbers.extend(np.asarray(arr, dtype=float).ravel().tolist())
    text = "|".join([ocp.model.name, str(int(t.kind)), str(ocp.N), str(ocp.path_on_grid)]
                    + [f"{v:.{FINGERPRINT_DIGITS}g}" for v in numbers])
    return hashlib.sha256(text.encode()).hexdigest()


def _engine(workers, scheduler):
    """(engine, scheduler address or None, client, close client after use, worker count)."""
    if scheduler is None:
        workers = local_cores() if workers is None else positive_int(workers, "workers")
        return "local", None, None, False, workers
    if workers is not None:
        raise ValueError("workers: the local process count; not with a Dask scheduler (its workers are the cluster's)")
    try:
        import distributed
    except ImportError:
        raise ValueError("scheduler: the Dask engine needs the 'distributed' package (pip install rti-qih[dask])") from None
    if isinstance(scheduler, distributed.Client):
        client, close = scheduler, False
    elif isinstance(scheduler, str):
        try:
            client, close = distributed.Client(scheduler, timeout="10s"), True
        except (OSError, TimeoutError) as exc:
            raise ValueError(f"scheduler: cannot connect to {scheduler!r}: {exc}") from None
    else:
        raise TypeError(f"scheduler: expected an address such as 'tcp://host:8786' or a distributed.Client, "
                        f"got {type(scheduler).__name__}")
    return "dask", client.scheduler.address, client, close, int(sum(client.nthreads().values()))


def _run_local(task, chunks, workers):
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(task, c) for c in chunks]
        try:
            for f in as_completed(futures):
                yield f.result()
        finally:
            for f in futures:
                f.cancel()


def _run_dask(task, chunks, client):
    import distributed

    futures = [client.submit(task, c, pure=False) for c in chunks]
    try:
        for f in distributed.as_completed(futures):
            yield f.result()
    finally:
        client.cancel(futures)


def minimal_horizon_map(factory: Callable[[float], OCP], states, max_horizon_s: float, *, tol: float = 1e-6,
                        workers: int | None = None, scheduler=None, resume=None, label: dict | None = None,
                        progress: bool = False, chunk_size: int | None = None) -> RegionMap:
    """The shortest feasible horizon of Problem 1 at t = 0 from every initial state.

    factory: horizon T_p [s] (a multiple of the OCP's delta) -> OCP; picklable for workers > 1 or
    a scheduler (module docstring).  states (n, nx): initial states in the model's coordinates.
    max_horizon_s [s]: the longest horizon tried, a multiple of delta (``factory(max_horizon_s)``
    fixes delta and N_max).  tol: the phase-1 feasibility tolerance (:func:`rti_qih.nlp.find_feasible`).
    workers: local processes (default all cores; 1 computes in this process).  scheduler: a Dask
    scheduler address or a ``distributed.Client`` (instead of workers).  resume: path of the
    append-only result file (module docstring); label: JSON-ready facts about the problem written
    into its header (e.g. the controller), so that a mismatch is reported by name.  progress: a
    tqdm progress bar on stderr (shown on a terminal only).  chunk_size: points per task (default:
    about four tasks per worker, at most MAX_CHUNK = 8 points).
    """
    t_start = time.perf_counter()
    max_horizon_s = positive_float(max_horizon_s, "max_horizon_s")
    tol = positive_float(tol, "tol")
    probe = factory(max_horizon_s)
    if not isinstance(probe, OCP):
        raise TypeError(f"factory: expected a callable horizon [s] -> rti_qih.ocp.OCP, got {type(probe).__name__} "
                        f"from factory({max_horizon_s:g})")
    delta, n_max = probe.delta, probe.N
    if abs(_horizon(n_max, delta) - max_horizon_s) > 1e-9:
        raise ValueError(f"max_horizon_s: expected a multiple of delta = {delta:g} s, got {max_horizon_s:g}")
    states = as_finite_array(states, "states", (..., probe.model.nx))
    if states.ndim != 2 or states.shape[0] < 1:
        raise ValueError(f"states: expected an array (n, {probe.model.nx}) with n >= 1, got shape {states.shape}")
    n = states.shape[0]
    if scheduler is not None or (local_cores() if workers is None else workers) != 1:
        try:
            pickle.dumps(factory)
        except Exception as exc:  # noqa: BLE001 - any pickling failure is the user's factory
            raise TypeError(f"factory: must be picklable to go to worker processes (a module-level function, a "
                            f"functools.partial of one or an instance of a module-level class; workers=1 needs no "
                            f"pickling): {exc}") from None
    result = np.full(n, np.nan)
    header = {"format": RESUME_FORMAT, "points": n, "nx": probe.model.nx,
              "states_sha256": hashlib.sha256(np.ascontiguousarray(states).tobytes()).hexdigest(),
              "problem_sha256": _fingerprint(probe), "max_horizon_s": max_horizon_s, "delta": delta, "tol": tol,
              **(label or {})}
    log = ResumeLog(resume, header) if resume is not None else None
    client = close_client = None
    try:
        engine, address, client, close_client, n_workers = _engine(workers, scheduler)
        if log is not None:
            for i, rec in log.done.items():
                result[i] = np.nan if rec["N"] is None else _horizon(rec["N"], delta)
        todo = [i for i in range(n) if log is None or i not in log.done]
        if chunk_size is None:
            chunk_size = 1 if engine == "local" and n_workers == 1 else \
                max(1, min(MAX_CHUNK, math.ceil(len(todo) / (CHUNKS_PER_WORKER * max(1, n_workers)))))
        chunk_size = positive_int(chunk_size, "chunk_size")
        chunks = [[(i, states[i].tolist()) for i in todo[k:k + chunk_size]] for k in range(0, len(todo), chunk_size)]
        task = partial(_chunk, factory, delta, n_max, tol)
        if engine == "dask":
            results = _run_dask(task, chunks, client)
        elif n_workers == 1:
            results = map(task, chunks)
        else:
            results = _run_local(task, chunks, min(n_workers, max(1, len(chunks))))
        from tqdm import tqdm

        with threadpool_limits(limits=1, user_api="blas"), tqdm(total=n, initial=n - len(todo), unit="point", file=sys.stderr, dynamic_ncols=True,
                  disable=None if progress else True, desc="minimal horizons") as bar:
            for done in results:
                for i, N in done:
                    result[i] = np.nan if N is None else _horizon(N, delta)
                    if log is not None:
                        log.record({"i": i, "N": N, "min_horizon_s": None if N is None else _horizon(N, delta)})
                bar.update(len(done))
    finally:
        if log is not None:
            log.close()
        if close_client:
            client.close()
    return RegionMap(result, tuple(_horizon(N, delta) for N in range(1, n_max + 1)), max_horizon_s, n, len(todo),
                     time.perf_counter() - t_start, n_workers, engine, address)


def robot_region(controller: str, config: str, phi_deg, r, *, dphi: float = 0.0, dr: float = 0.0,
                 max_horizon_s: float = 4.0, **options) -> dict:
    """The map of the robot example over the grid phi_deg (n_phi,) [deg, physical angle] x r (n_r,)
    [m] with velocities dphi [rad/s], dr [m/s]; options go to :func:`minimal_horizon_map`
    (``workers``, ``scheduler``, ``resume``, ``progress``, ``tol``, ``chunk_size``).

    Returns the JSON-ready dict of ``rti-qih region --json``: controller, config, phi_deg, r, dphi,
    dr, min_horizon_s [i_phi][j_r] (None where infeasible up to max_horizon_s), max_horizon_s,
    feasible_fraction {"T_p": fraction} (:meth:`RegionMap.feasible_fraction`, keys formatted
    with %g), points, wall_time_s, workers, engine, scheduler.
    """
    from rti_qih.models import robot_arm_cart

    phi_deg = as_finite_array(phi_deg, "phi_deg", (...,))
    r = as_finite_array(r, "r", (...,))
    for name, arr in (("phi_deg", phi_deg), ("r", r)):
        if arr.ndim != 1 or arr.size < 1:
            raise ValueError(f"{name}: expected a 1-D grid with at least one point, got shape {arr.shape}")
    if r.min() <= 0.0:
        raise ValueError(f"r: expected arm radii > 0 m, got {r.min():g}")
    dphi, dr = (float(as_finite_array(v, name, ())) for name, v in (("dphi", dphi), ("dr", dr)))
    P, R = np.meshgrid(phi_deg, r, indexing="ij")
    phys = np.stack([P.ravel(), np.full(P.size, dphi), R.ravel(), np.full(P.size, dr)], axis=1)
    label = {"controller": controller, "config": config, "phi_deg": phi_deg.tolist(), "r": r.tolist(),
             "dphi": dphi, "dr": dr}
    m = minimal_horizon_map(RobotProblem(controller, config), robot_arm_cart.to_deviation(phys), max_horizon_s,
                            label=label, **options)
    return _map_report(label, m, (phi_deg.size, r.size))


def problem_region(path, axes, x0, *, max_horizon_s: float = 4.0, tol: float = 1e-6, workers: int | None = None,
                   scheduler=None, resume=None, progress: bool = False, chunk_size: int | None = None) -> dict:
    """The map of a problem file's OCP over two state axes, the other states those of x0.

    path: the problem file (:class:`rti_qih.problem.ProblemHorizon` builds the OCP of every horizon
    from it, also on the workers).  axes: two pairs (state index, grid (n_i,)) in the model's
    coordinates, different states; x0 (nx,): the state the grid varies, in the model's coordinates.
    tol, workers, scheduler, resume, progress, chunk_size: those of :func:`minimal_horizon_map`.

    Returns the JSON-ready dict of ``rti-qih region --problem FILE --json``: controller, config,
    axes [{"state" (its name), "index", "unit" (the spec's), "values"}] (two), x0, min_horizon_s [i][j] (None where
    infeasible up to max_horizon_s), max_horizon_s, feasible_fraction, points, wall_time_s,
    workers, engine, scheduler.
    """
    from rti_qih.problem import ProblemHorizon, load_cached

    problem = load_cached(path)
    nx = problem.model.nx
    x0 = as_finite_array(x0, "x0", (nx,))
    axes = list(axes)
    if len(axes) != 2:
        raise ValueError(f"axes: expected two (state index, grid) pairs, got {len(axes)}")
    grids = []
    for k, (index, values) in enumerate(axes):
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < nx:
            raise ValueError(f"axes[{k}]: expected a state index 0..{nx - 1}, got {index!r}")
        values = as_finite_array(values, f"axes[{k}]", (...,))
        if values.ndim != 1 or values.size < 1:
            raise ValueError(f"axes[{k}]: expected a 1-D grid with at least one point, got shape {values.shape}")
        grids.append((int(index), values))
    (i, a), (j, b) = grids
    if i == j:
        raise ValueError(f"axes: expected two different states, got state {problem.model.state_names[i]} twice")
    A, B = np.meshgrid(a, b, indexing="ij")
    states = np.repeat(x0[None, :], A.size, axis=0)
    states[:, i], states[:, j] = A.ravel(), B.ravel()
    names = problem.model.state_names
    label = {"controller": problem.controller, "config": problem.config,
             "axes": [{"state": names[k], "index": k, "unit": problem.model.units.get(names[k], ""),
                       "values": v.tolist()} for k, v in grids], "x0": x0.tolist()}
    m = minimal_horizon_map(ProblemHorizon(str(problem.path)), states, max_horizon_s, tol=tol, workers=workers,
                            scheduler=scheduler, resume=resume, label=label, progress=progress, chunk_size=chunk_size)
    return _map_report(label, m, (a.size, b.size))


def _map_report(label: dict, m, shape: tuple[int, int]) -> dict:
    """The JSON-ready report of a minimal-horizon map over a 2-D grid of ``shape``: the label's keys,
    then min_horizon_s [i][j] (None where infeasible up to max_horizon_s), max_horizon_s,
    feasible_fraction, points, wall_time_s, workers, engine, scheduler."""
    grid = m.min_horizon_s.reshape(shape)
    return {**label,
            "min_horizon_s": [[None if math.isnan(v) else float(v) for v in row] for row in grid],
            "max_horizon_s": m.max_horizon_s,
            "feasible_fraction": {f"{T:g}": f for T, f in m.feasible_fraction().items()},
            "points": m.points, "wall_time_s": m.wall_time_s, "workers": m.workers, "engine": m.engine,
            "scheduler": m.scheduler}
