"""SIGTERM and SIGINT leave nothing behind: no worker, no resource tracker, no compiler, no partial file.

Each case runs ``python -m optcal`` as a subprocess in its own session with a unique marker (a
temporary ``OPTCAL_CACHE_DIR``) in its environment; every process it starts inherits the marker, so a
leftover is found by scanning /proc for it, whoever its parent became.
"""

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from optcal._compile import c_compiler

from reference import TABLE5_DEG

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


def _proc_pids():
    return [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()]


def _stat(pid):
    """(state, ppid, utime + stime in clock ticks) of a process, or None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()
    return fields[0], int(fields[1]), int(fields[11]) + int(fields[12])


def _cmdline(pid):
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _marked(marker):
    """Live (non-zombie) processes whose environment contains ``marker``."""
    found = []
    for pid in _proc_pids():
        if pid == os.getpid():
            continue
        try:
            env = Path(f"/proc/{pid}/environ").read_bytes()
        except OSError:
            continue
        st = _stat(pid)
        if marker.encode() in env and st is not None and st[0] != "Z":
            found.append((pid, _cmdline(pid)))
    return found


def _signal_set(pid, field):
    """The signals in a mask of /proc/PID/status (SigCgt: caught, SigIgn: ignored, SigBlk: blocked)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                bits = int(line.split()[1], 16)
                return {k + 1 for k in range(64) if bits >> k & 1}
    except OSError:
        pass
    return set()


def _children(pid):
    return [c for c in _proc_pids() if (_stat(c) or (None, None))[1] == pid]


def _wait_for(condition, what, timeout=120.0, proc=None):
    """Poll ``condition()`` until it is true (its value returned); fail after ``timeout`` s (a generous
    deadline: the machine may be loaded) or when ``proc`` ends first."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if proc is not None:
            assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, f"{what} within {timeout:.0f} s"
        time.sleep(0.05)


def _busy_workers(parent, n, cpu_seconds):
    """The spawned workers of ``parent`` once ``n`` of them have used ``cpu_seconds`` of CPU each, else []."""
    workers = [c for c in _children(parent) if "spawn_main" in _cmdline(c)]
    busy = [w for w in workers if (_stat(w) or ("", 0, 0))[2] >= cpu_seconds * os.sysconf("SC_CLK_TCK")]
    return busy if len(busy) >= n else []


def _wait_gone(marker, timeout=30.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        left = _marked(marker)
        if not left:
            return []
        time.sleep(0.1)
    return _marked(marker)


def _start(args, env, cwd):
    return subprocess.Popen([sys.executable, "-m", "optcal", *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True, text=True, cwd=cwd)


def _cleanup(proc, marker):
    """After a failure: kill whatever is left (the test has already failed)."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    for pid, _ in _marked(marker):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.parametrize("sig, code, word", [(signal.SIGTERM, 143, "terminated"), (signal.SIGINT, 130, "interrupted"),
                                             (signal.SIGKILL, -9, None)])
def test_signal_to_simulate_stops_every_worker(tmp_path, sig, code, word):
    marker = str(tmp_path / "cache")
    env = dict(os.environ, OPTCAL_CACHE_DIR=marker)
    proc = _start(["simulate", "paper_4dof", "--random", "10", "--runs", "4000", "--workers", "2"], env, tmp_path)
    try:  # until both workers are running runs (imports done)
        _wait_for(lambda: _busy_workers(proc.pid, 2, 1.0), "two busy workers", proc=proc)
        assert any("resource_tracker" in cmd for _, cmd in _marked(marker))  # it exists, and must go too
        t0 = time.monotonic()
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=15)  # returns only when nobody holds our pipes any more
        elapsed = time.monotonic() - t0
        assert proc.returncode == code, err
        if word:  # (after SIGKILL only the resource tracker speaks: it reports the pool's semaphores)
            assert err.splitlines() == [f"optcal simulate: {word}"]
        assert elapsed < 10
        assert _wait_gone(marker) == []
    finally:
        _cleanup(proc, marker)


@pytest.mark.skipif(c_compiler() is None, reason="no C compiler")
def test_sigterm_during_compile_kills_the_compiler_and_removes_partial_files(tmp_path):
    cache, tmp = tmp_path / "cache", tmp_path / "tmp"
    tmp.mkdir()
    started = tmp_path / "cc-started"
    cc = tmp_path / "slowcc"
    # a compiler that writes part of its output, then hangs in a child, deaf to SIGTERM; it names the
    # child in `started` (written whole: a rename) once the child is started
    cc.write_text("#!/bin/sh\n"
                  "trap '' TERM\n"
                  "out=''\n"
                  "while [ $# -gt 0 ]; do if [ \"$1\" = -o ]; then out=$2; fi; shift; done\n"
                  "printf 'partial library' > \"$out\"\n"
                  "sleep 120 &\n"
                  f"echo $! > '{started}.part' && mv '{started}.part' '{started}'\n"
                  "wait\n")
    cc.chmod(0o755)
    configs = tmp_path / "table5.csv"
    configs.write_text("q1_deg,q2_deg,q3_deg,q4_deg\n" + "\n".join(",".join(str(v) for v in row) for row in TABLE5_DEG) + "\n")
    env = dict(os.environ, OPTCAL_CACHE_DIR=str(cache), CC=str(cc), TMPDIR=str(tmp))
    env.pop("OPTCAL_NO_COMPILE", None)
    proc = _start(["indices", "paper_4dof", "--configs", str(configs)], env, tmp_path)
    try:
        _wait_for(started.exists, "the compiler started", proc=proc)
        child = int(started.read_text())
        assert any(p.name.endswith(".tmp") for p in cache.iterdir())  # the partial library exists now
        # the child is forked; wait for it to be `sleep` (exec'd), not the shell's copy of itself
        _wait_for(lambda: "sleep 120" in _cmdline(child), "the compiler's child runs sleep", proc=proc)
        assert any(pid == child for pid, _ in _marked(str(cache)))
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 143, err
        assert err.splitlines() == ["optcal indices: terminated"]
        assert sorted(p.name for p in cache.iterdir()) == []  # no partial library, no manifest
        assert sorted(p.name for p in tmp.iterdir()) == []    # no generated C source left
        assert _wait_gone(str(cache)) == []                   # the compiler and its child are dead
    finally:
        _cleanup(proc, str(cache))


def test_interrupted_study_terminates_busy_workers():
    """shutdown(cancel_futures=True) would wait for each worker's chunk (minutes here): they are stopped.

    The interrupt is sent once both workers are computing (not after a fixed time: under load they may
    still be starting); a watchdog kills them if the stop path hangs, so the test fails instead.
    """
    import threading

    import optcal as oc
    from optcal.simulation import random_configurations, simulate_study

    problem = oc.load_problem("paper_4dof")
    design = {"a": random_configurations(problem, 10, rng=0)}
    me = os.getpid()
    before = set(_children(me))
    fired, hung, done = [], [], threading.Event()

    def interrupt(signum, frame):
        fired.append(time.monotonic())
        raise KeyboardInterrupt

    def watch():
        deadline = time.monotonic() + 180
        while not done.is_set() and time.monotonic() < deadline:
            if not fired and _busy_workers(me, 2, 2.0):
                os.kill(me, signal.SIGALRM)  # Python runs the handler in the main thread
            done.wait(0.05)
        if not done.is_set():  # no interrupt, or a stop that hangs: unblock the test, which then fails
            hung.append(time.monotonic())
            for c in set(_children(me)) - before:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(c, signal.SIGKILL)

    previous = signal.signal(signal.SIGALRM, interrupt)
    watchdog = threading.Thread(target=watch, daemon=True)
    watchdog.start()
    # a chunk of 20 000 runs takes tens of seconds even on a fast machine: the study cannot end first
    try:
        with pytest.raises(KeyboardInterrupt):
            simulate_study(problem, design, runs=40000, rng=0, workers=2, chunk=20000)
        stopped = time.monotonic()
    finally:
        done.set()
        watchdog.join()
        signal.signal(signal.SIGALRM, previous)
    assert fired and not hung
    left = [c for c in set(_children(me)) - before
            if "spawn_main" in _cmdline(c) and (_stat(c) or ("Z",))[0] != "Z"]
    assert left == []
    assert stopped - fired[0] < 10  # the stop, not the minute or more that finishing the chunks would take


_SPAWN_INTERRUPT = """
import signal, sys, time
from multiprocessing import util
import optcal as oc
from optcal.simulation import random_configurations, simulate_study

real, spawned, fired = util.spawnv_passfds, [], []

def spawn_then_interrupt(path, args, passfds):  # Ctrl-C right after the second worker is forked
    pid = real(path, args, passfds)
    if any("spawn_main" in str(a) for a in args):  # not the resource tracker
        spawned.append(pid)
    if len(spawned) == 2 and not fired:
        fired.append(time.monotonic())
        signal.raise_signal(signal.SIGINT)
    return pid

util.spawnv_passfds = spawn_then_interrupt
problem = oc.load_problem("paper_4dof")
design = {"a": random_configurations(problem, 10, rng=0)}
try:  # tasks of 20 000 seeds (megabytes): the task queue's feeder blocks until a worker reads
    simulate_study(problem, design, runs=40000, rng=0, workers=2, chunk=20000)
except KeyboardInterrupt:
    print(f"interrupted {len(spawned)} {time.monotonic() - fired[0]:.2f}")
"""


def test_interrupt_while_a_worker_is_spawned_does_not_hang(tmp_path):
    """An interrupt arriving just after a worker is forked, before the pool has registered it.

    It used to leave that worker blocked in its start-up (reading the data its parent never sent), holding
    the task pipe, so ``shutdown`` waited forever on the queue's feeder thread; now the interrupt waits for
    the spawn to complete, and the stop path bounds every wait. Run in a subprocess, under a deadline.
    """
    marker = f"optcal-test-{tmp_path.name}"
    env = dict(os.environ, OPTCAL_TEST_MARKER=marker)
    proc = subprocess.Popen([sys.executable, "-c", _SPAWN_INTERRUPT], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True, text=True, cwd=tmp_path)
    try:
        try:
            out, err = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            pytest.fail("the interrupted study hung in its stop path")
        assert proc.returncode == 0, err
        word, spawned, seconds = out.split()
        assert (word, spawned) == ("interrupted", "2")
        assert float(seconds) < 30  # the interrupt took effect (generous: a loaded machine)
        assert _wait_gone(marker) == []  # no worker left, not even the one being spawned
    finally:
        _cleanup(proc, marker)


def test_worker_killed_from_outside_is_one_line_not_an_internal_error(tmp_path):
    marker = str(tmp_path / "cache")
    env = dict(os.environ, OPTCAL_CACHE_DIR=marker)
    plot = tmp_path / "study.png"
    proc = _start(["simulate", "paper_4dof", "--random", "10", "--runs", "20000", "--workers", "2",
                   "--plot", str(plot)], env, tmp_path)
    try:
        victim = _wait_for(lambda: _busy_workers(proc.pid, 2, 1.0), "two busy workers", proc=proc)[0]
        os.kill(victim, signal.SIGKILL)  # as the out-of-memory killer would
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 1, err
        lines = err.splitlines()
        assert len(lines) == 1, err
        assert lines[0].startswith(f"optcal simulate: error: a worker process (pid {victim}) was killed "
                                   "(signal 9, SIGKILL) from outside optcal"), err
        assert "internal error" not in err and "please report" not in err
        assert not plot.exists()
        assert _wait_gone(marker) == []
    finally:
        _cleanup(proc, marker)


def test_ctrl_c_to_the_process_group_while_workers_start_is_one_line(tmp_path):
    """A terminal's Ctrl-C reaches the workers too; while they start up (before their initializer ignores
    SIGINT) each used to die with a KeyboardInterrupt traceback on stderr."""
    marker = str(tmp_path / "cache")
    env = dict(os.environ, OPTCAL_CACHE_DIR=marker)
    proc = _start(["simulate", "paper_4dof", "--random", "10", "--runs", "20000", "--workers", "2"], env, tmp_path)
    try:
        def starting():  # both workers' Python runs (its SIGINT handler is installed), not yet ignoring it
            found = [c for c in _children(proc.pid) if "spawn_main" in _cmdline(c)]
            catching = [c for c in found if signal.SIGINT in _signal_set(c, "SigCgt")]
            return catching if len(catching) == 2 else []

        _wait_for(starting, "two workers starting up", proc=proc)
        os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 130, err
        assert err.splitlines() == ["optcal simulate: interrupted"]
        assert _wait_gone(marker) == []
    finally:
        _cleanup(proc, marker)
