"""The process-pool engine of the Monte-Carlo study (:mod:`optcal.simulation`).

Worker processes (spawned, single-threaded BLAS, warnings printed as the main process does, SIGINT
ignored, exit with the parent: :func:`_init_worker`), the choice of workers and runs per task
(``workers="auto"``: :func:`_calibrate`, :func:`_choose_workers`, :func:`_chunk_size`), the chunked map of
the runs over an executor or a pool (:func:`_execute`), the bounded stop of a pool after an error or an
interruption (:func:`_stop_pool`) and the report of a worker killed from outside (:func:`_worker_death`).
"""

from __future__ import annotations

import concurrent.futures
import concurrent.futures.process
import contextlib
import math
import multiprocessing
import os
import signal
import threading
import time
import warnings

import numpy as np

from . import _checks, _signals
from ._study_run import _local_problem, _one_run, _portable, _run_chunk
from .errors import WorkerError


_BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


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
