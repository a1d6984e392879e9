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


def _children(pid):
    return [c for c in _proc_pids() if (_stat(c) or (None, None))[1] == pid]


def _wait_gone(marker, timeout=5.0):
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
    try:
        deadline = time.monotonic() + 60
        workers = []
        while time.monotonic() < deadline:  # until both workers are running runs (imports done)
            workers = [c for c in _children(proc.pid) if "spawn_main" in _cmdline(c)]
            busy = [w for w in workers if (_stat(w) or ("", 0, 0))[2] >= 1.0 * os.sysconf("SC_CLK_TCK")]
            if len(busy) == 2:
                break
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        else:
            pytest.fail(f"the workers did not start: {workers}")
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
    # a compiler that writes part of its output, then hangs in a child, deaf to SIGTERM
    cc.write_text("#!/bin/sh\n"
                  "trap '' TERM\n"
                  "out=''\n"
                  "while [ $# -gt 0 ]; do if [ \"$1\" = -o ]; then out=$2; fi; shift; done\n"
                  "printf 'partial library' > \"$out\"\n"
                  f"touch '{started}'\n"
                  "sleep 120 &\n"
                  "wait\n")
    cc.chmod(0o755)
    configs = tmp_path / "table5.csv"
    configs.write_text("q1_deg,q2_deg,q3_deg,q4_deg\n" + "\n".join(",".join(str(v) for v in row) for row in TABLE5_DEG) + "\n")
    env = dict(os.environ, OPTCAL_CACHE_DIR=str(cache), CC=str(cc), TMPDIR=str(tmp))
    env.pop("OPTCAL_NO_COMPILE", None)
    proc = _start(["indices", "paper_4dof", "--configs", str(configs)], env, tmp_path)
    try:
        deadline = time.monotonic() + 60
        while not started.exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the compiler did not start"
            time.sleep(0.05)
        assert any(p.name.endswith(".tmp") for p in cache.iterdir())  # the partial library exists now
        assert any("sleep 120" in cmd for _, cmd in _marked(str(cache)))
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
        assert proc.returncode == 143, err
        assert err.splitlines() == ["optcal indices: terminated"]
        assert sorted(p.name for p in cache.iterdir()) == []  # no partial library, no manifest
        assert sorted(p.name for p in tmp.iterdir()) == []    # no generated C source left
        assert _wait_gone(str(cache)) == []                   # the compiler and its child are dead
    finally:
        _cleanup(proc, str(cache))


def test_interrupted_study_terminates_busy_workers():
    """shutdown(cancel_futures=True) would wait for each worker's chunk (seconds here): they are stopped."""
    import optcal as oc
    from optcal.simulation import random_configurations, simulate_study

    problem = oc.load_problem("paper_4dof")
    design = {"a": random_configurations(problem, 10, rng=0)}
    before = set(_children(os.getpid()))

    fired = []

    def interrupt(signum, frame):
        fired.append(time.monotonic())
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGALRM, interrupt)
    signal.setitimer(signal.ITIMER_REAL, 3.0)  # the workers are busy by then: 1000 runs a chunk take ~5 s
    try:
        with pytest.raises(KeyboardInterrupt):
            simulate_study(problem, design, runs=2000, rng=0, workers=2, chunk=1000)
        stopped = time.monotonic()
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    left = [c for c in set(_children(os.getpid())) - before
            if "spawn_main" in _cmdline(c) and (_stat(c) or ("Z",))[0] != "Z"]
    assert left == []
    assert stopped - fired[0] < 1.5  # not the seconds that finishing the chunks would take
