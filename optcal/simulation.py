"""The paper's Monte-Carlo calibration study (Section 5.3, Figure 10; evaluation of Section 5.4).

One *run* for one design (a fixed set of measurement configurations):

1. actual parameters = nominal + errors (:func:`optcal.measurements.parameter_errors`; the paper's
   4-DOF study: 0.1° on angles, 0.01 m on lengths, here with a random sign per parameter by default);
2. measurements of the design's configurations with the actual parameters, encoder noise on the
   joints and measurement noise on positions and orientations
   (:func:`optcal.measurements.simulate_measurements`; noise presets and the reading of the paper's
   "N(0, 10⁻³)" in :mod:`optcal.measurements`);
3. identification from the nominal parameters (:func:`optcal.identify`, LLS by default), weighted by
   the measurement σ (for the ``paper`` preset this equals the paper's unweighted least squares in mm
   and rad, because σ_pos = 10⁻³ mm and σ_rot = 10⁻³ rad are equal in those units);
4. evaluation:
   - identification accuracy (eq. 34) ``P_Ω[i] = |Ω_c[i] − Ω_true[i]| / |δΩ[i]| · 100 %`` over the
     declared parameters; per run its mean and (population) variance over the parameters;
   - position error (eq. 35) ``δ_D = ‖p(q, Ω_c) − p(q, Ω_true)‖`` [mm] on the validation
     configurations (100 drawn once per study from the candidate pool, the same for every design and
     run); per run its mean and variance.

Randomness: one ``np.random.SeedSequence`` per study; the validation set and each run get their own
spawned child, so run ``r`` draws the same actual parameters (and, for designs of equal size, the same
noise) for every design (common random numbers), and no result depends on how runs are distributed over
workers. Runs go through any :class:`concurrent.futures.Executor` (``executor=``; e.g. a Dask client's
``get_executor()``) or a process pool of ``workers`` processes (spawned, with single-threaded BLAS;
``workers="auto"`` chooses the number from the measured cost of a run, see :func:`simulate_study`).
An error or interruption (KeyboardInterrupt, or SIGTERM under :func:`optcal.cli.main`) terminates the
pool's workers before it propagates (each wait bounded: a worker still starting up does not hang the
stop); a worker killed from outside (the out-of-memory killer, a user) ends the study with
:class:`optcal.errors.WorkerError` saying how it ended.

A run whose identification fails (rank-deficient design, no convergence) is recorded as failed (NaN
metrics) and counted; summaries use the successful runs.
"""

from __future__ import annotations

import concurrent.futures
import concurrent.futures.process
import contextlib
import dataclasses
import math
import multiprocessing
import os
import signal
import threading
import time
import warnings

import numpy as np

from . import _checks, _signals
from .errors import OptcalError, SolverError, WorkerError
from .identification import identify, min_measurements
from .indices import observability_indices
from .measurements import PAPER_ERRORS, parameter_errors, simulate_measurements
from .noise import NOISE_PRESETS, noise_levels, noise_ppm
from .problem import Problem
from .results import Result, _jsonable

__all__ = ["StudySettings", "DesignStudy", "StudyResult", "simulate_study", "size_sweep", "SweepResult",
           "random_configurations"]

MAX_RUNS = 1_000_000
"""Most Monte-Carlo runs per design or size."""

_METRICS = ("delta_mean", "delta_var", "p_mean", "p_var")
_LABELS = {"delta_mean": "mean δ_D [mm]", "delta_var": "var δ_D [mm²]",
           "p_mean": "mean P_Ω [%]", "p_var": "var P_Ω [%²]"}
_BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


# ----------------------------------------------------------------------------------------------
# settings and seeds


@dataclasses.dataclass(frozen=True)
class _Settings:
    sigma_pos: float
    sigma_rot: float
    sigma_enc: float
    angle_error: float
    length_error: float
    error_distribution: str
    method: str
    weight_pos: float
    weight_rot: float
    sigma_pos_ppm: float = 0.0
    weight_pos_ppm: float = 0.0

    def as_dict(self):
        return dataclasses.asdict(self)


def _settings(noise, sigma_pos, sigma_rot, sigma_enc, angle_error, length_error, error_distribution, method,
              weighting, sigma_pos_ppm=None):
    s_pos, s_rot, s_enc = noise_levels(noise, sigma_pos, sigma_rot, sigma_enc)
    ppm = noise_ppm(noise, sigma_pos_ppm)
    method = _checks.choice(method, ("lls", "ipopt"), "identification method")   # any case, as identify
    weighting = _checks.choice(weighting, ("sigma", "unweighted"), "weighting")
    error_distribution = _checks.choice(error_distribution, ("sign", "normal"), "error distribution")
    if weighting == "sigma":
        w_pos = s_pos if s_pos > 0 else 1e-6
        w_rot = s_rot if s_rot > 0 else 1e-3
        w_ppm = ppm
    elif weighting == "unweighted":
        w_pos, w_rot, w_ppm = 1.0, 1.0, 0.0
    for what, v in (("angle error", angle_error), ("length error", length_error)):
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise OptcalError(f"{what} must be a positive number, got {v!r}")
    return _Settings(s_pos, s_rot, s_enc, float(angle_error), float(length_error), error_distribution, method,
                     w_pos, w_rot, ppm, w_ppm)


def _seed_sequence(rng):
    if isinstance(rng, np.random.SeedSequence):
        return rng
    if isinstance(rng, np.random.Generator):
        return np.random.SeedSequence(int(rng.integers(2**63)))
    if rng is None:
        return np.random.SeedSequence()
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) and rng >= 0:
        return np.random.SeedSequence(int(rng))
    raise OptcalError(f"seed must be a non-negative integer, a Generator or None, got {rng!r}")


def random_configurations(problem: Problem, n, rng=None, pool=None):
    """``n`` distinct configurations drawn uniformly from the candidate pool, shape (n, d) [rad].

    ``pool`` (N, d): the candidate configurations to draw from (default: the problem's grid).
    """
    pool = problem.candidates() if pool is None else np.asarray(pool, dtype=float)
    if not (isinstance(n, (int, np.integer)) and 1 <= n <= len(pool)):
        raise OptcalError(f"a random design needs 1 <= n <= {len(pool)} configurations, got {n!r}")
    rng = np.random.default_rng(rng)
    return pool[np.sort(rng.choice(len(pool), int(n), replace=False))]


# ----------------------------------------------------------------------------------------------
# one run, and chunks of runs (the unit of work sent to an executor)


def _portable(problem):
    """A copy of the problem without its cached CasADi model (so it pickles)."""
    return dataclasses.replace(problem)


_WORKER_PROBLEMS = {}


def _local_problem(problem):
    """One problem object (so one compiled model) and candidate pool per distinct problem and process."""
    cached = _WORKER_PROBLEMS.get(problem)
    if cached is None:
        if len(_WORKER_PROBLEMS) >= 4:
            _WORKER_PROBLEMS.clear()
        cached = _WORKER_PROBLEMS[problem] = (problem, [None])
    return cached


def _one_run(problem, pool_box, settings, q_valid, design, size, seed, keep):
    g = np.random.default_rng(seed)
    delta = parameter_errors(problem, angle=settings.angle_error, length=settings.length_error,
                             distribution=settings.error_distribution, rng=g)
    model = problem.model
    p_true = model.nominal + delta
    if design is None:
        if pool_box[0] is None:
            pool_box[0] = problem.candidates()
        pool = pool_box[0]
        design = pool[np.sort(g.choice(len(pool), size, replace=False))]
    meas = simulate_measurements(problem, design, p_true, sigma_pos=settings.sigma_pos,
                                 sigma_rot=settings.sigma_rot, sigma_enc=settings.sigma_enc,
                                 sigma_pos_ppm=settings.sigma_pos_ppm, rng=g)
    out = {"success": False, "nit": 0, **{k: math.nan for k in _METRICS}}
    try:
        res = identify(problem, design, meas, method=settings.method, sigma_pos=settings.weight_pos,
                       sigma_rot=settings.weight_rot, sigma_pos_ppm=settings.weight_pos_ppm, check_limits=False)
    except (OptcalError, SolverError):
        return out
    out["nit"] = res.nit
    if not res.success:
        return out
    idx = problem.param_index
    P = np.abs(res.x - p_true[idx]) / np.abs(delta[idx]) * 100.0
    pos_id = model.fk_batch(q_valid, res.p)[:, :3, 3]
    pos_true = model.fk_batch(q_valid, p_true)[:, :3, 3]
    dD = np.linalg.norm(pos_id - pos_true, axis=1) * 1e3
    out.update(success=True, delta_mean=float(dD.mean()), delta_var=float(dD.var()), p_mean=float(P.mean()),
               p_var=float(P.var()))
    if keep:
        out["typical_delta"] = dD
        out["typical_p"] = P
    return out


def _run_chunk(problem, settings, q_valid, design, size, seeds, first):
    problem, pool_box = _local_problem(problem)
    return [_one_run(problem, pool_box, settings, q_valid, design, size, s, keep=(first and k == 0))
            for k, s in enumerate(seeds)]


def _warning_setup():
    """What a worker needs to print warnings as this process does (the initializer's arguments): the
    command whose one-line format :func:`optcal.cli.main` installed (or None), and the compile-cache
    directories already warned about here (checked now: that warning is printed once, not per worker)."""
    from . import _compile

    return getattr(warnings.showwarning, "optcal_command", None), _compile.cache_warnings()


def _worker_warnings(command, warned):
    """In a worker: print warnings as the main process does (see :func:`_warning_setup`)."""
    if command is not None:  # one line, as the CLI's main process prints them, not Python's two
        from .cli import _one_line_warnings

        warnings.showwarning = _one_line_warnings(command)
    if warned:
        from . import _compile

        _compile.share_cache_warnings(warned)


def _init_worker(command=None, warned=frozenset()):
    for key in _BLAS_ENV:
        os.environ[key] = "1"
    _worker_warnings(command, warned)
    # Ctrl-C reaches the whole process group: the parent stops the workers, they print no tracebacks
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True, name="optcal-orphan").start()


def _exit_with_parent(parent, interval=0.5):
    """In a worker: exit once the parent is gone (even SIGKILLed it cannot stop us; we would block forever)."""
    while os.getppid() == parent:
        time.sleep(interval)
    os._exit(1)


@contextlib.contextmanager
def _single_thread_blas():
    """Spawned workers inherit this environment, so their numpy starts with one BLAS thread."""
    old = {k: os.environ.get(k) for k in _BLAS_ENV}
    for k in _BLAS_ENV:
        os.environ[k] = "1"
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# Worker choice (``workers="auto"``). Measured on the 2-core development machine: a spawned worker
# needs 0.5-1.1 s before its first result (interpreter start, importing numpy/casadi/optcal, building
# and loading the compiled model; 0.6-0.7 s when the machine is otherwise idle, the case in which a
# second worker is used at all, see _calibrate), while one LLS run of the paper problems costs 2-8 ms.
_WORKER_START = 0.7       # s, start-up of one worker process
_TASK_SECONDS = 0.2       # s, least work per task sent to a worker (amortises the pickling round trip)
_CALIBRATION_SECONDS = 0.1   # s, timed runs in this process before choosing


def _available_cpus():
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not on Linux
        return max(1, os.cpu_count() or 1)


def _choose_workers(work, start, max_workers):
    """Workers for ``work`` seconds of serial runs when each worker costs ``start`` seconds to start.

    The predicted wall time with w > 1 workers is ``start + work / w``. The fastest such w is used only
    when it saves at least one more start-up against running everything here (``work``): the estimate
    is rough, and a process pool also costs CPU. Otherwise 1 (in this process).
    """
    best = min(range(2, max_workers + 1), key=lambda w: start + work / w, default=None)
    if best is not None and work - (start + work / best) >= start:
        return best
    return 1


def _chunk_size(cost, runs, workers):
    """Runs per task: at least ``_TASK_SECONDS`` of work, but every worker gets a task."""
    size = math.ceil(_TASK_SECONDS / max(cost, 1e-6))
    return max(1, min(size, math.ceil(runs / max(1, workers))))


def _worker_count(workers):
    """``workers`` as "auto" or an int capped to the CPUs available (warning when capped)."""
    if workers is None:
        return 1
    if isinstance(workers, str):
        return "auto"
    cpus = _available_cpus()
    if workers > cpus:
        warnings.warn(f"workers={workers} capped to {cpus}, the CPUs available", RuntimeWarning, stacklevel=4)
        return cpus
    return int(workers)


def _cpu_times():
    """``(idle, total)`` CPU time of the whole machine in clock ticks (Linux /proc/stat), or None."""
    try:
        with open("/proc/stat") as fh:
            values = [int(v) for v in fh.readline().split()[1:9]]
        return values[3] + values[4], sum(values)  # idle + iowait; user ... steal
    except (OSError, ValueError, IndexError):
        return None


def _calibrate(problem, jobs, seeds, rows):
    """Run the first runs here (they are results, not wasted), timing them.

    Order: run 0 of every job, then run 1 of every job, ... so several designs/sizes are sampled.
    The first run is not timed (it builds or loads the model in this process). Returns the median
    cost of one run [s] and the CPUs usable by workers: this process's one plus those the machine
    left idle meanwhile (other programs' load counts; where /proc/stat is missing, all of them).
    """
    local, box = _local_problem(problem)
    times = []
    before = _cpu_times()

    def result():
        cpus = _available_cpus()
        after = _cpu_times()
        if before is not None and after is not None and after[1] > before[1]:
            idle = (after[0] - before[0]) / (after[1] - before[1]) * (os.cpu_count() or cpus)
            cpus = max(1, min(cpus, 1 + int(idle + 0.5)))
        return (float(np.median(times)) if times else 0.0), cpus

    for k in range(len(seeds)):
        for j, job in enumerate(jobs):
            t0 = time.perf_counter()
            rows[j][k] = _one_run(local, box, *job, seeds[k], keep=(k == 0))
            if j or k:
                times.append(time.perf_counter() - t0)
            if len(times) >= 3 and sum(times) >= _CALIBRATION_SECONDS:
                return result()
    return result()


def _execute(problem, jobs, seeds, executor, workers, chunk, progress):
    """Every run of every job; one list of result rows (in run order) per job.

    ``jobs``: tuples ``(settings, q_valid, design, size)``; every job has one run per seed. Runs go to
    ``executor``, to a pool of ``workers`` spawned processes, or (1 / None) run here. ``workers="auto"``
    times a few runs here first and chooses with :func:`_choose_workers`; ``chunk=None`` chooses the
    runs per task with :func:`_chunk_size`. Neither changes results: every run has its own seed.
    """
    n_runs = len(seeds)
    rows = [[None] * n_runs for _ in jobs]
    executor = _checks.executor(executor)
    if executor is None:
        workers = _worker_count(workers)
        if workers == 1:
            _run_here(problem, jobs, seeds, rows, progress)
            return rows
    if workers == "auto" or chunk is None:
        cost, usable = _calibrate(problem, jobs, seeds, rows)
        left = sum(r is None for job_rows in rows for r in job_rows)
        if left == 0:
            return rows
        if executor is None and workers == "auto":
            workers = _choose_workers(cost * left, _WORKER_START, usable)
            if workers == 1:
                _run_here(problem, jobs, seeds, rows, progress)
                return rows
        if chunk is None:
            width = workers if executor is None else _executor_width(executor)
            chunk = _chunk_size(cost, left, width)
    chunk = max(1, int(chunk))
    portable = _portable(problem)
    tasks = []  # (job, first run, end); each job's runs not done yet are a contiguous tail
    for j, job_rows in enumerate(rows):
        start = next((k for k, r in enumerate(job_rows) if r is None), n_runs)
        tasks += [(j, a, min(n_runs, a + chunk)) for a in range(start, n_runs, chunk)]
    own = executor is None
    if own:
        executor = concurrent.futures.ProcessPoolExecutor(
            max_workers=int(workers), mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker,
            initargs=_warning_setup())
    finished = stopped = False
    try:
        # Workers are spawned inside submit: single-threaded BLAS in their environment, an interrupt held
        # back until each is registered with the pool (one arriving inside the spawn left a worker the
        # pool did not know, blocked in its start-up, holding the task pipe: the stop path hung), and
        # SIGINT blocked in them from the start (a Ctrl-C reaches them too; _init_worker ignores it).
        spawning = _signals.deferred(block=(signal.SIGINT,)) if own else contextlib.nullcontext()
        with _single_thread_blas(), spawning:
            futures = {executor.submit(_run_chunk, portable, *jobs[j], seeds[a:b], a == 0): (j, a, b)
                       for j, a, b in tasks}
        for f in _progress(concurrent.futures.as_completed(futures), progress, total=len(futures)):
            j, a, b = futures[f]
            rows[j][a:b] = f.result()
        finished = True
    except concurrent.futures.process.BrokenProcessPool:
        processes = _stop_pool(executor, False) if own else []  # stopped and joined: every exit code known
        stopped = True
        raise WorkerError(_worker_death(processes)) from None
    finally:
        if own and not stopped:
            _stop_pool(executor, finished)
    return rows


_KILLING_SIGNALS = {getattr(signal, n) for n in ("SIGKILL", "SIGTERM", "SIGINT", "SIGHUP", "SIGQUIT")
                    if hasattr(signal, n)}


def _worker_death(processes):
    """One line saying how a worker of a broken process pool ended (``processes``: its stopped workers)."""
    codes = []
    for p in processes:
        with contextlib.suppress(Exception):
            if p.exitcode is not None:
                codes.append((p.pid, p.exitcode))
    # the pool terminates (SIGTERM) the other workers once one has died: prefer any other ending
    codes.sort(key=lambda c: c[1] == -signal.SIGTERM)
    advice = "run the study again (with fewer workers if memory is short)"
    if not codes:
        return f"a worker process ended unexpectedly; {advice}"
    pid, code = codes[0]
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = "unknown signal"
        if -code in _KILLING_SIGNALS:
            who = "the out-of-memory killer or a user" if -code == signal.SIGKILL else "another program or a user"
            return f"a worker process (pid {pid}) was killed (signal {-code}, {name}) from outside optcal, " \
                   f"probably by {who}; {advice}"
        return f"a worker process (pid {pid}) died of signal {-code} ({name}); {advice}"
    return f"a worker process (pid {pid}) exited unexpectedly (exit code {code}); {advice}"


def _executor_width(executor):
    """How many tasks an executor runs at once: its ``_max_workers``, a Dask cluster's threads, else our CPUs."""
    width = getattr(executor, "_max_workers", None)
    client = getattr(executor, "_client", None)  # distributed.cfexecutor.ClientExecutor
    if width is None and client is not None:
        with contextlib.suppress(Exception):
            width = sum(client.nthreads().values()) or None
    return int(width) if width else _available_cpus()


def _run_here(problem, jobs, seeds, rows, progress):
    local, box = _local_problem(problem)
    for j, job in enumerate(_progress(jobs, progress)):
        for k, seed in enumerate(seeds):
            if rows[j][k] is None:
                rows[j][k] = _one_run(local, box, *job, seed, keep=(k == 0))


_STOP_GRACE = 2.0  # s, for stopped workers to exit (and again after SIGKILL) and for the pool's threads


def _stop_pool(executor, finished, grace=_STOP_GRACE):
    """Shut a process pool down (returning its worker processes); after an error or interruption, stop its
    workers first, never waiting forever.

    ``shutdown(cancel_futures=True)`` does not stop a worker in the middle of a task (it would finish
    its chunk, and an interrupted parent would leave it running), so the workers are terminated, then
    killed if they linger. ``shutdown(wait=True)`` is not used on that path: it waits for the task
    queue's feeder thread, which can be blocked writing a large task into a pipe no worker reads any
    more (a worker stopped during its start-up); that wait is cancelled, and every join is bounded.
    """
    processes = list((getattr(executor, "_processes", None) or {}).values())
    if finished:
        executor.shutdown(wait=True)
        return processes
    manager = getattr(executor, "_executor_manager_thread", None)
    call_queue = getattr(executor, "_call_queue", None)
    for p in processes:
        with contextlib.suppress(Exception):
            p.terminate()
    if call_queue is not None:
        with contextlib.suppress(Exception):
            call_queue.cancel_join_thread()  # the pool's manager thread must not wait for the feeder
    executor.shutdown(wait=False, cancel_futures=True)
    deadline = time.monotonic() + grace
    for p in processes:
        with contextlib.suppress(Exception):
            p.join(max(0.0, deadline - time.monotonic()))
    for p in processes:
        with contextlib.suppress(Exception):
            if p.is_alive():
                p.kill()
                p.join(grace)
    if manager is not None:  # it notices the dead workers, fails the pending futures and closes the queues
        manager.join(grace)
    return processes


def _progress(iterable, progress, total=None):
    if not progress:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc="runs", unit="chunk", leave=False)


# ----------------------------------------------------------------------------------------------
# results


def _summary(values):
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {k: math.nan for k in ("mean", "var", "p5", "p25", "median", "p75", "p95")}
    p = np.percentile(v, [5, 25, 50, 75, 95])
    return {"mean": float(v.mean()), "var": float(v.var()), "p5": float(p[0]), "p25": float(p[1]),
            "median": float(p[2]), "p75": float(p[3]), "p95": float(p[4])}


def _run_status(run_success):
    """Common result fields of a set of runs: status 0 all succeeded, 1 some failed, -2 all failed."""
    runs, ok = int(run_success.size), int(np.sum(run_success))
    status = 0 if ok == runs else (1 if ok else -2)
    return {"success": ok > 0, "status": status, "nit": runs,
            "message": f"{ok} of {runs} runs identified the parameters" + ("" if ok == runs else
                                                                           f" ({runs - ok} failed, left out)")}


@dataclasses.dataclass(kw_only=True, repr=False)
class DesignStudy(Result):
    """Per-run results for one design (a :class:`~optcal.results.Result`: ``nit`` = runs, status 1 when some
    runs failed, -2 when all did).

    Attributes
    ----------
    name : str
    q : ndarray, shape (n, d) or None
        The design [rad] (None for random designs drawn per run).
    n : int
    delta_mean, delta_var : ndarray, shape (R,)
        Mean [mm] and variance [mm²] of δ_D over the validation configurations, per run (NaN: failed).
    p_mean, p_var : ndarray, shape (R,)
        Mean [%] and variance [%²] of P_Ω over the parameters, per run.
    run_success : ndarray of bool, shape (R,)
    run_nit : ndarray of int, shape (R,)       identification iterations per run
    typical_delta : ndarray, shape (n_validation,)
        δ_D per validation configuration in run 0 (Figure 13 style).
    typical_p : ndarray, shape (m,)
        P_Ω per parameter in run 0 (Figure 14 style).
    indices : dict
        O1 … O5 of the design at the nominal parameters (fixed designs only).
    """

    name: str
    q: np.ndarray | None
    n: int
    delta_mean: np.ndarray
    delta_var: np.ndarray
    p_mean: np.ndarray
    p_var: np.ndarray
    run_success: np.ndarray
    run_nit: np.ndarray
    typical_delta: np.ndarray | None = None
    typical_p: np.ndarray | None = None
    indices: dict | None = None

    @property
    def failures(self):
        return int((~self.run_success).sum())

    def summary(self):
        """``{metric: {mean, var, p5, p25, median, p75, p95}}`` over the successful runs."""
        return {k: _summary(getattr(self, k)) for k in _METRICS}

    def to_dict(self, per_run=True):
        """A JSON-ready dict: the summary, and with ``per_run`` (the default; :meth:`from_dict` needs it) every
        run's metrics, success flag and iterations (NaN as null)."""
        data = {"name": self.name, "n": self.n, "runs": int(self.run_success.size), "failures": self.failures,
                "summary": self.summary(), "success": self.success, "status": self.status, "message": self.message,
                "nit": self.nit}
        if self.indices is not None:
            data["indices"] = {k: float(v) for k, v in self.indices.items()}
        if self.q is not None:
            data["configurations_deg"] = np.degrees(self.q).tolist()
        if per_run:
            data["per_run"] = {k: [None if not np.isfinite(v) else float(v) for v in getattr(self, k)]
                               for k in _METRICS}
            data["per_run"].update(success=[bool(v) for v in self.run_success], nit=[int(v) for v in self.run_nit])
        if self.typical_delta is not None:
            data["typical_run"] = {"delta_D_mm": self.typical_delta.tolist(),
                                   "P_percent": None if self.typical_p is None else self.typical_p.tolist()}
        return _jsonable(data)

    @classmethod
    def from_dict(cls, data):
        """A design's study back from :meth:`to_dict` (written with ``per_run``); malformed is an OptcalError."""
        if not isinstance(data, dict):
            raise OptcalError(f"DesignStudy: expected a JSON object, got {type(data).__name__}")
        runs = data.get("per_run")
        if not isinstance(runs, dict) or "success" not in runs:
            raise OptcalError(f"DesignStudy {data.get('name')!r}: no per-run results (written with per_run=False?)")
        try:
            typical = data.get("typical_run") or {}
            q = data.get("configurations_deg")
            arrays = {k: np.array(runs[k], dtype=float) for k in _METRICS}
            return cls(name=data["name"], n=data["n"], q=None if q is None else np.radians(np.array(q, dtype=float)),
                       run_success=np.array(runs["success"], dtype=bool), run_nit=np.array(runs["nit"], dtype=int),
                       typical_delta=(None if typical.get("delta_D_mm") is None
                                      else np.array(typical["delta_D_mm"], dtype=float)),
                       typical_p=None if typical.get("P_percent") is None else np.array(typical["P_percent"], dtype=float),
                       indices=data.get("indices"), success=data["success"], status=data["status"],
                       message=data["message"], nit=data["nit"], **arrays)
        except (KeyError, TypeError, ValueError) as exc:
            raise OptcalError(f"DesignStudy: missing or malformed field ({exc})") from None


def _collect(name, q, n, rows, indices):
    rows = list(rows)
    arr = {k: np.array([r[k] for r in rows], dtype=float) for k in _METRICS}
    first = rows[0] if rows else {}
    ok = np.array([r["success"] for r in rows], dtype=bool)
    return DesignStudy(name=name, q=q, n=n, run_success=ok, run_nit=np.array([r["nit"] for r in rows], dtype=int),
                       typical_delta=first.get("typical_delta"), typical_p=first.get("typical_p"), indices=indices,
                       **_run_status(ok), **arr)


@dataclasses.dataclass(kw_only=True, repr=False)
class StudyResult(Result):
    """Result of :func:`simulate_study`: one :class:`DesignStudy` per design, plus the settings (a
    :class:`~optcal.results.Result` over all runs of all designs)."""

    problem: str
    designs: list
    settings: dict
    runs: int
    q_validation: np.ndarray
    parameters: tuple

    def to_dict(self, per_run=True):
        """A JSON-ready dict (``per_run``: see :meth:`DesignStudy.to_dict`; :meth:`from_dict` needs it)."""
        return _jsonable({"problem": self.problem, "runs": self.runs, "n_validation": int(self.q_validation.shape[0]),
                          "q_validation": self.q_validation, "settings": self.settings,
                          "parameters": list(self.parameters), "designs": [d.to_dict(per_run) for d in self.designs],
                          "success": self.success, "status": self.status, "message": self.message, "nit": self.nit})

    @classmethod
    def from_dict(cls, data):
        """A study back from :meth:`to_dict`; malformed is an OptcalError."""
        if not isinstance(data, dict):
            raise OptcalError(f"StudyResult: expected a JSON object, got {type(data).__name__}")
        try:
            return cls(problem=data["problem"], runs=data["runs"], settings=dict(data["settings"]),
                       parameters=tuple(data["parameters"]), q_validation=np.array(data["q_validation"], dtype=float),
                       designs=[DesignStudy.from_dict(d) for d in data["designs"]], success=data["success"],
                       status=data["status"], message=data["message"], nit=data["nit"])
        except (KeyError, TypeError, ValueError) as exc:
            raise OptcalError(f"StudyResult: missing or malformed field ({exc})") from None

    def comparison(self, reference=None, *, z_significant=1.96):
        """Mean δ_D with its Monte-Carlo standard error, and paired differences against a reference design.

        Run r draws the same actual parameters for every design (and the same noise for designs of equal
        size), so differences are compared run by run: the standard error of a mean difference is
        std(δ_design,r − δ_reference,r)/√R over the runs where both succeeded, far smaller than that of
        either mean when the designs' errors are correlated.

        Parameters
        ----------
        reference : str, optional
            Name of the reference design (default: the first).
        z_significant : float
            |difference| / standard error above which a difference is called significant (1.96: 5 %
            two-sided).

        Returns
        -------
        list of dict, one per design, in order: ``name``, ``n``, ``runs`` (successful), ``delta_mean``
        (mean over runs of the per-run mean δ_D [mm]), ``delta_se``, ``delta_p95`` (95th percentile over
        runs of the per-run mean δ_D), ``delta_rms`` (√ of the mean over runs and validation
        configurations of δ_D² [mm]), ``p_mean`` [%], ``p_se``, and against the reference
        ``ratio`` (delta_mean / reference's), ``diff_mean``, ``diff_se``, ``z`` and ``significant``.
        """
        names = [d.name for d in self.designs]
        ref_name = names[0] if reference is None else reference
        if ref_name not in names:
            raise OptcalError(f"unknown reference design {ref_name!r}; the designs are {', '.join(names)}")
        ref = self.designs[names.index(ref_name)]
        out = []
        for d in self.designs:
            ok = d.run_success & np.isfinite(d.delta_mean)
            dm, dv, pm = d.delta_mean[ok], d.delta_var[ok], d.p_mean[ok]
            k = max(int(ok.sum()), 1)
            row = {"name": d.name, "n": d.n, "runs": int(ok.sum()),
                   "delta_mean": float(dm.mean()) if dm.size else math.nan,
                   "delta_se": float(dm.std(ddof=1) / math.sqrt(k)) if dm.size > 1 else math.nan,
                   "delta_p95": float(np.percentile(dm, 95)) if dm.size else math.nan,
                   "delta_rms": float(math.sqrt(np.mean(dm ** 2 + dv))) if dm.size else math.nan,
                   "p_mean": float(pm.mean()) if pm.size else math.nan,
                   "p_se": float(pm.std(ddof=1) / math.sqrt(k)) if pm.size > 1 else math.nan}
            both = ok & ref.run_success & np.isfinite(ref.delta_mean)
            diff = d.delta_mean[both] - ref.delta_mean[both]
            se = float(diff.std(ddof=1) / math.sqrt(diff.size)) if diff.size > 1 else math.nan
            mean = float(diff.mean()) if diff.size else math.nan
            row.update(reference=ref_name, ratio=row["delta_mean"] / float(ref.delta_mean[both].mean())
                       if diff.size else math.nan, diff_mean=mean, diff_se=se,
                       z=mean / se if se and math.isfinite(se) and se > 0 else (0.0 if mean == 0 else math.nan))
            row["significant"] = bool(math.isfinite(row["z"]) and abs(row["z"]) > z_significant)
            out.append(row)
        return out

    def comparison_table(self, reference=None):
        """:meth:`comparison` as a text table (δ_D in mm, P_Ω in %)."""
        rows = self.comparison(reference)
        ref = rows[0]["reference"] if rows else ""
        lines = [f"{'design':<26}{'n':>4}{'mean dD':>11}{'+-SE':>10}{'p95 dD':>11}{'mean P':>9}"
                 f"{'vs ' + ref[:12]:>18}{'z':>8}"]
        for r in rows:
            vs = "-" if r["name"] == ref else f"{100 * (r['ratio'] - 1):+.1f} %"
            z = "" if r["name"] == ref else f"{r['z']:.1f}" + ("*" if r["significant"] else "")
            lines.append(f"{r['name']:<26}{r['n']:>4}{r['delta_mean']:>11.4g}{r['delta_se']:>10.2g}"
                         f"{r['delta_p95']:>11.4g}{r['p_mean']:>9.3g}{vs:>18}{z:>8}")
        lines.append("mean dD, p95 dD: mean and 95th percentile over runs of the per-run mean position error [mm]; "
                     "P: mean P_Omega [%]; z: paired difference / its standard error (* |z| > 1.96)")
        return "\n".join(lines)

    def table(self):
        """Text tables: one block per design, metrics × (mean, var, percentiles) over the runs."""
        blocks = []
        for d in self.designs:
            head = f"{d.name}: n = {d.n}, runs = {d.run_success.size}, failed = {d.failures}"
            if d.indices is not None:
                head += f", O1 = {d.indices['O1']:.4f}, O3 = {d.indices['O3']:.4f}"
            lines = [head, f"  {'metric':<16}{'mean':>11}{'var':>11}{'p5':>11}{'median':>11}{'p95':>11}"]
            for k, s in d.summary().items():
                lines.append(f"  {_LABELS[k]:<16}" + "".join(f"{s[c]:>11.4g}" for c in ("mean", "var", "p5", "median", "p95")))
            blocks.append("\n".join(lines))
        return "\n\n".join(blocks)


@dataclasses.dataclass(kw_only=True, repr=False)
class SweepResult(Result):
    """Result of :func:`size_sweep`: random designs of each size (Figures 11–12; a
    :class:`~optcal.results.Result` over all runs)."""

    problem: str
    sizes: np.ndarray
    studies: list
    settings: dict
    runs: int

    def to_dict(self):
        """A JSON-ready dict: one entry of ``results`` per size (:meth:`DesignStudy.to_dict`, with its runs)."""
        return _jsonable({"problem": self.problem, "runs": self.runs, "settings": self.settings,
                          "sizes": [int(s) for s in self.sizes], "results": [s.to_dict() for s in self.studies],
                          "success": self.success, "status": self.status, "message": self.message, "nit": self.nit})

    @classmethod
    def from_dict(cls, data):
        """A sweep back from :meth:`to_dict`; malformed is an OptcalError."""
        if not isinstance(data, dict):
            raise OptcalError(f"SweepResult: expected a JSON object, got {type(data).__name__}")
        try:
            return cls(problem=data["problem"], runs=data["runs"], settings=dict(data["settings"]),
                       sizes=np.array(data["sizes"], dtype=int),
                       studies=[DesignStudy.from_dict(d) for d in data["results"]], success=data["success"],
                       status=data["status"], message=data["message"], nit=data["nit"])
        except (KeyError, TypeError, ValueError) as exc:
            raise OptcalError(f"SweepResult: missing or malformed field ({exc})") from None

    def table(self):
        lines = [f"random designs, {self.runs} runs per size (mean over runs; failed runs excluded)",
                 f"{'n':>4}{'mean δ_D mm':>14}{'p95 δ_D mm':>13}{'mean P_Ω %':>13}{'p95 P_Ω %':>12}{'failed':>8}"]
        for s in self.studies:
            sm = s.summary()
            lines.append(f"{s.n:>4}{sm['delta_mean']['mean']:>14.4g}{sm['delta_mean']['p95']:>13.4g}"
                         f"{sm['p_mean']['mean']:>13.4g}{sm['p_mean']['p95']:>12.4g}{s.failures:>8}")
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# public entry points


@dataclasses.dataclass(frozen=True, kw_only=True)
class StudySettings:
    """What a Monte-Carlo study simulates (validated on construction; ``replace`` makes variants).

    Attributes
    ----------
    runs : int                          runs per design (or per size)
    n_validation : int                  validation configurations drawn from the candidate pool
    noise : {"paper", "paper-variance", "tracker", "none"}, sigma_pos, sigma_rot, sigma_enc
        Noise preset and overrides [m], [rad], [rad] (:func:`optcal.measurements.noise_levels`).
    sigma_pos_ppm : float or None       distance-dependent position noise [ppm] (default: the preset's;
                                        :func:`optcal.measurements.noise_ppm`), in the data and, with
                                        ``weighting="sigma"``, in the weights
    angle_error, length_error : float   parameter error sizes [rad], [m] (default 0.1°, 0.01 m)
    error_distribution : {"sign", "normal"}
    method : {"lls", "ipopt"}           identification method in each run
    weighting : {"sigma", "unweighted"} identification weights: the noise σ, or 1 m / 1 rad
    """

    runs: int = 500
    n_validation: int = 100
    noise: str = "paper"
    sigma_pos: float | None = None
    sigma_rot: float | None = None
    sigma_enc: float | None = None
    sigma_pos_ppm: float | None = None
    angle_error: float = PAPER_ERRORS["angle"]
    length_error: float = PAPER_ERRORS["length"]
    error_distribution: str = "sign"
    method: str = "lls"
    weighting: str = "sigma"

    def __post_init__(self):
        object.__setattr__(self, "runs", _checks.whole(self.runs, "runs", minimum=1, maximum=MAX_RUNS))
        object.__setattr__(self, "n_validation", _checks.whole(self.n_validation, "n_validation", minimum=1))
        r = self.resolved()  # validates noise, errors, method and weighting
        object.__setattr__(self, "method", r.method)   # the canonical spellings (names match in any case)
        object.__setattr__(self, "error_distribution", r.error_distribution)
        object.__setattr__(self, "weighting", _checks.choice(self.weighting, ("sigma", "unweighted"), "weighting"))
        object.__setattr__(self, "noise", _checks.choice(self.noise, tuple(NOISE_PRESETS), "noise preset"))

    def resolved(self):
        """The noise levels and identification weights the runs use (an internal, picklable record)."""
        return _settings(self.noise, self.sigma_pos, self.sigma_rot, self.sigma_enc, self.angle_error,
                         self.length_error, self.error_distribution, self.method, self.weighting,
                         self.sigma_pos_ppm)

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)


def _study_settings(settings, overrides):
    base = StudySettings() if settings is None else settings
    if not isinstance(base, StudySettings):
        raise OptcalError(f"settings must be an optcal.StudySettings, got {type(base).__name__}")
    known = {f.name for f in dataclasses.fields(StudySettings)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise OptcalError(f"unknown study setting(s) {', '.join(unknown)}; expected some of {', '.join(sorted(known))}")
    return base.replace(**overrides) if overrides else base


def _common(problem, s, rng, workers):
    if not isinstance(problem, Problem):
        raise OptcalError(f"expected an optcal.Problem, got {type(problem).__name__}")
    if workers is not None and workers != "auto":
        _checks.whole(workers, "workers", minimum=1)
    root = _seed_sequence(rng)
    valid_ss, runs_ss = root.spawn(2)
    pool_size = problem.pool_size
    if s.n_validation > pool_size:
        raise OptcalError(f"n_validation must be between 1 and {pool_size}, got {s.n_validation}")
    q_valid = random_configurations(problem, s.n_validation, np.random.default_rng(valid_ss))
    seeds = runs_ss.spawn(s.runs)
    return s.resolved(), q_valid, seeds


def simulate_study(problem: Problem, designs, settings=None, *, rng=None, executor=None, workers=None, chunk=None,
                   progress=False, **overrides):
    """Monte-Carlo calibration study of fixed designs side by side (paper Section 5.3, Figures 13–16).

    Parameters
    ----------
    problem : Problem
    designs : dict {name: array (n, d) [rad]} or sequence of (name, array)
    settings : StudySettings, optional
        What is simulated (default ``StudySettings()``: the paper's 500 runs, 100 validation
        configurations, paper noise and errors, LLS weighted by σ); ``overrides`` (any StudySettings
        field, e.g. ``runs=50``) change single settings.
    rng : int, SeedSequence, Generator or None
    executor : concurrent.futures.Executor or distributed.Client, optional
        Where runs execute (any Executor: thread or process pool, a Dask client's ``get_executor()``, or
        the Dask client itself). The problem and settings are pickled to it; results are the same as
        serial, bit for bit (every run has its own seed).
    workers : int, "auto" or None
        Without ``executor``: number of spawned worker processes (1 or None: in this process),
        capped to the CPUs available (with a warning). ``"auto"`` chooses from the work size: the
        first runs are timed here (they count as results), and a pool is started only when its
        predicted saving, ``W - (S + W / w)`` for ``W`` seconds of remaining runs, ``w`` workers and
        ``S`` ≈ 1 s start-up per worker, is at least another ``S``; else every run stays in this
        process. ``w`` is at most the CPUs left idle by other programs while the runs were timed
        (plus this process's own). On 2 idle cores with 3-8 ms per run that means one process below
        roughly 500-1300 runs (summed over designs or sizes).
    chunk : int or None
        Runs per task sent to the executor or pool (does not change results). None: from the timed
        runs, at least 0.2 s of work per task, but no more than an equal share per worker.
    progress : bool
        Show a tqdm progress bar on stderr.

    Returns
    -------
    StudyResult
    """
    study = _study_settings(settings, overrides)
    settings, q_valid, seeds = _common(problem, study, rng, workers)
    items = list(designs.items()) if isinstance(designs, dict) else list(designs)
    if not items:
        raise OptcalError("no designs to study")
    prepared = []
    for name, q in items:
        q = problem.check_configurations(np.asarray(q, dtype=float), what=f"design {name!r}: configuration")
        prepared.append((str(name), q))
    results = _execute(problem, [(settings, q_valid, q, q.shape[0]) for _, q in prepared], seeds, executor,
                       workers, chunk, progress)
    studies = []
    for (name, q), rows in zip(prepared, results):
        idx = observability_indices(problem.model.jacobian_batch(q))
        studies.append(_collect(name, q, q.shape[0], rows, idx))
    return StudyResult(problem=problem.name, designs=studies, settings=_settings_json(settings, study),
                       runs=study.runs, q_validation=q_valid, parameters=tuple(problem.parameters),
                       **_run_status(np.concatenate([d.run_success for d in studies])))


def size_sweep(problem: Problem, sizes=None, settings=None, *, rng=None, executor=None, workers=None, chunk=None,
               progress=False, **overrides):
    """Random designs of each size (Figures 11–12): a fresh random design from the pool in every run.

    ``sizes`` defaults to ``problem.n_min … problem.n_max``; other parameters as :func:`simulate_study`
    (``settings`` default ``StudySettings(runs=100)``).
    Run ``r`` draws the same actual parameters at every size.

    Returns
    -------
    SweepResult
    """
    study = _study_settings(StudySettings(runs=100) if settings is None else settings, overrides)
    settings, q_valid, seeds = _common(problem, study, rng, workers)
    pool_size = problem.pool_size
    sizes = np.arange(problem.n_min, problem.n_max + 1) if sizes is None else np.asarray(sizes, dtype=int).ravel()
    need = min_measurements(problem)
    if sizes.size == 0 or sizes.min() < need or sizes.max() > pool_size:
        raise OptcalError(f"sizes must lie between {need} (the fewest configurations with more rows than the "
                          f"{problem.n_params} parameters) and the pool size {pool_size}")
    results = _execute(problem, [(settings, q_valid, None, int(n)) for n in sizes], seeds, executor, workers,
                       chunk, progress)
    studies = [_collect(f"random n={n}", None, int(n), rows, None) for n, rows in zip(sizes, results)]
    return SweepResult(problem=problem.name, sizes=sizes, studies=studies, settings=_settings_json(settings, study),
                       runs=study.runs, **_run_status(np.concatenate([s.run_success for s in studies])))


def _settings_json(settings, study):
    d = settings.as_dict()
    d.update(noise=study.noise, weighting=study.weighting)
    return d
