"""The compile cache loads only what it built: manifests, hashes, directory checks, racing builders.

References: the interpreted CasADi Function (the same expression evaluated without any library), and
sha256 of the files computed here with hashlib.
"""

import dataclasses
import hashlib
import json
import os
import stat
import subprocess
import sys
import warnings

import casadi as ca
import numpy as np
import pytest

import optcal as oc
from optcal import _compile
from optcal.cli import main
from optcal.kinematics import KinematicModel

from reference import TABLE5_DEG

pytestmark = pytest.mark.skipif(_compile.c_compiler() is None, reason="no C compiler")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    directory = tmp_path / "cache"
    monkeypatch.setenv("OPTCAL_CACHE_DIR", str(directory))
    monkeypatch.delenv("OPTCAL_NO_COMPILE", raising=False)
    monkeypatch.setattr(_compile, "_loaded", {})
    monkeypatch.setattr(_compile, "_warned", set())
    return directory


@pytest.fixture
def builds(monkeypatch):
    """Count the compiler runs (each call of _compile._build)."""
    calls = []
    original = _compile._build

    def counting(*args, **kwargs):
        calls.append(args[2])
        return original(*args, **kwargs)

    monkeypatch.setattr(_compile, "_build", counting)
    return calls


def _function(scale, name="cachetest"):
    """Two 'models' with the same name and signature but different values (scale)."""
    x = ca.SX.sym("x", 3)
    p = ca.SX.sym("p", 2, 2)
    y = ca.sin(x) * scale + p[0, 0] * x
    z = ca.dot(x, x) * p[1, 1] + scale * p[0, 1]
    return ca.Function(name, [x, p], [y, z], ["x", "p"], ["y", "z"])


def _values(f, seed=5):
    rng = np.random.default_rng(seed)
    out = f(rng.normal(size=3), rng.normal(size=(2, 2)))
    return np.concatenate([np.asarray(o, dtype=float).ravel() for o in out])


def _library(directory, name="cachetest"):
    libs = sorted(directory.glob(f"{name}_*.so"))
    assert len(libs) == 1, libs
    return libs[0]


def _manifest(library):
    return json.loads(library.with_suffix(".json").read_text())


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _fresh_process_cache(monkeypatch):
    monkeypatch.setattr(_compile, "_loaded", {})


def _leftovers(directory):
    return sorted(p.name for p in directory.iterdir() if p.name.endswith(".tmp"))


# ------------------------------------------------------------------------------------------ normal use


def test_build_writes_verified_manifest_and_is_reused(cache, builds, monkeypatch):
    f = _function(1.0)
    g = _compile.compile_function(f)
    assert g.class_name() == "External"
    np.testing.assert_allclose(_values(g), _values(f), rtol=1e-14)
    assert stat.S_IMODE(os.stat(cache).st_mode) == 0o700
    lib = _library(cache)
    m = _manifest(lib)
    assert m["library_sha256"] == _sha(lib) and m["library_size"] == lib.stat().st_size
    assert m["function"] == "cachetest" and m["casadi_version"] == ca.__version__
    assert m["inputs"] == [["x", 3, 1, 3], ["p", 2, 2, 4]] and m["outputs"] == [["y", 3, 1, 3], ["z", 1, 1, 1]]
    assert m["compiler"] == _compile.c_compiler() and "-O3" in m["flags"]
    assert len(builds) == 1 and _leftovers(cache) == []
    _fresh_process_cache(monkeypatch)  # as a new process would: verify from disk, do not rebuild
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _compile.compile_function(f).class_name() == "External"
    assert len(builds) == 1


def test_new_cache_directory_is_private_whatever_the_umask(tmp_path, monkeypatch):
    directory = tmp_path / "a" / "b" / "cache"
    monkeypatch.setenv("OPTCAL_CACHE_DIR", str(directory))
    old = os.umask(0)
    try:
        assert _compile._safe_cache_dir() == directory
    finally:
        os.umask(old)
    assert stat.S_IMODE(directory.stat().st_mode) == 0o700


# ------------------------------------------------------------------------------- planted and corrupt


@pytest.mark.parametrize("manifest", ["genuine", "foreign", "forged"])
def test_planted_library_of_another_function_is_refused(cache, builds, monkeypatch, manifest):
    f, other = _function(1.0), _function(2.0)
    assert not np.allclose(_values(f), _values(other))
    _compile.compile_function(f)
    lib = _library(cache)
    genuine_sha = _sha(lib)
    # another model with the same name and signature, built into a second cache
    monkeypatch.setenv("OPTCAL_CACHE_DIR", str(cache.parent / "other"))
    _compile.compile_function(other)
    other_lib = _library(cache.parent / "other")
    monkeypatch.setenv("OPTCAL_CACHE_DIR", str(cache))
    lib.write_bytes(other_lib.read_bytes())
    if manifest == "foreign":
        lib.with_suffix(".json").write_bytes(other_lib.with_suffix(".json").read_bytes())
    elif manifest == "forged":  # everything matches except what the library computes
        m = _manifest(lib)
        m.update(library_sha256=_sha(lib), library_size=lib.stat().st_size)
        lib.with_suffix(".json").write_text(json.dumps(m))
    _fresh_process_cache(monkeypatch)
    builds.clear()
    expect = "does not behave like" if manifest == "forged" else "failed verification"
    with pytest.warns(RuntimeWarning, match=expect):
        g = _compile.compile_function(f)
    assert g.class_name() == "External"
    np.testing.assert_allclose(_values(g), _values(f), rtol=1e-14)
    assert len(builds) == 1 and _sha(lib) == genuine_sha and _manifest(lib)["library_sha256"] == genuine_sha
    assert _leftovers(cache) == []


def _foreign_problem(problem):
    """The same robot with joint 3 prismatic: same parameters and Function names, another Jacobian."""
    joints = list(problem.robot.joints)
    joints[2] = dataclasses.replace(joints[2], kind="prismatic", limits=(-0.5, 0.5))
    return problem.replace(robot=dataclasses.replace(problem.robot, joints=tuple(joints)))


def test_planted_jacobian_of_another_robot_gives_correct_indices(cache, tmp_path, monkeypatch, capsys):
    """The issue's case: another model's library under the expected name changed O1, with exit 0."""
    p4 = oc.load_problem("paper_4dof")
    q = np.radians(TABLE5_DEG)
    monkeypatch.setenv("OPTCAL_NO_COMPILE", "1")
    interpreted = oc.observability_indices(KinematicModel(p4.robot, p4.parameters, p4.measurement).jacobian_batch(q))
    foreign = _foreign_problem(p4)
    wrong = oc.observability_indices(
        KinematicModel(foreign.robot, foreign.parameters, foreign.measurement).jacobian_batch(q))
    assert abs(wrong["O1"] - interpreted["O1"]) > 1e-3  # the planted library would change the answer
    monkeypatch.delenv("OPTCAL_NO_COMPILE")
    KinematicModel(p4.robot, p4.parameters, p4.measurement).jacobian_batch(q)
    expected_lib = _library(cache, "jacobian_t")
    other = cache.parent / "other"
    monkeypatch.setenv("OPTCAL_CACHE_DIR", str(other))
    KinematicModel(foreign.robot, foreign.parameters, foreign.measurement).jacobian_batch(q)
    monkeypatch.setenv("OPTCAL_CACHE_DIR", str(cache))
    planted = _library(other, "jacobian_t")
    expected_lib.write_bytes(planted.read_bytes())
    expected_lib.with_suffix(".json").write_bytes(planted.with_suffix(".json").read_bytes())
    _fresh_process_cache(monkeypatch)
    configs = tmp_path / "table5.csv"
    configs.write_text("q1_deg,q2_deg,q3_deg,q4_deg\n" + "\n".join(",".join(str(v) for v in row) for row in TABLE5_DEG) + "\n")
    assert main(["indices", "paper_4dof", "--configs", str(configs), "--json"]) == 0
    captured = capsys.readouterr()
    got = json.loads(captured.out)
    assert got["O1"] == pytest.approx(interpreted["O1"], rel=1e-9)
    assert got["O3"] == pytest.approx(interpreted["O3"], rel=1e-9)
    assert "failed verification" in captured.err and captured.err.count("\n") == 1
    assert _manifest(expected_lib)["library_sha256"] == _sha(expected_lib)


@pytest.mark.parametrize("damage", ["truncated", "random", "empty"])
def test_corrupt_library_is_rebuilt_without_crashing(cache, builds, monkeypatch, damage):
    f = _function(1.0)
    _compile.compile_function(f)
    lib = _library(cache)
    data = lib.read_bytes()
    lib.write_bytes({"truncated": data[: len(data) // 2], "random": np.random.default_rng(0).bytes(len(data)),
                     "empty": b""}[damage])
    _fresh_process_cache(monkeypatch)
    builds.clear()
    with pytest.warns(RuntimeWarning, match="failed verification"):
        g = _compile.compile_function(f)
    assert g.class_name() == "External" and len(builds) == 1
    np.testing.assert_allclose(_values(g), _values(f), rtol=1e-14)
    assert lib.read_bytes() == data
    # and later runs are fine: no warning, no rebuild
    _fresh_process_cache(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _compile.compile_function(f)
    assert len(builds) == 1


@pytest.mark.parametrize("damage", ["missing", "garbled", "not an object", "other source"])
def test_missing_or_bad_manifest_means_rebuild(cache, builds, monkeypatch, damage):
    f = _function(1.0)
    _compile.compile_function(f)
    lib = _library(cache)
    manifest = lib.with_suffix(".json")
    if damage == "missing":
        manifest.unlink()
    elif damage == "garbled":
        manifest.write_text('{"format": 1, "source_sha')
    elif damage == "not an object":
        manifest.write_text("[1, 2]")
    else:
        m = _manifest(lib)
        m["source_sha256"] = "0" * 64
        manifest.write_text(json.dumps(m))
    _fresh_process_cache(monkeypatch)
    builds.clear()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        g = _compile.compile_function(f)
    # a library without manifest is an ordinary miss (e.g. built by an older optcal): no warning
    assert len(caught) == (0 if damage == "missing" else 1)
    assert g.class_name() == "External" and len(builds) == 1
    np.testing.assert_allclose(_values(g), _values(f), rtol=1e-14)
    assert _manifest(lib)["library_sha256"] == _sha(lib)


def test_library_that_fails_after_loading_falls_back_to_interpreted(cache, builds, monkeypatch):
    """If even a fresh build does not behave like the Function, the Function itself is used."""
    f = _function(1.0)
    monkeypatch.setattr(_compile, "_mismatch", lambda compiled, f: "forced mismatch")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        g = _compile.compile_function(f)
    assert g is f and len(builds) == 2
    assert [str(w.message).endswith("rebuilding it") for w in caught] == [True, False]
    assert "using interpreted CasADi" in str(caught[-1].message)
    assert list(cache.glob("*.so")) == []


def test_compile_source_checks_its_library(cache, tmp_path, builds):
    source = tmp_path / "twice.c"
    source.write_text("double twice(double x) { return 2 * x; }\n")
    lib = _compile.compile_source(source, "twice")
    assert _manifest(lib)["library_sha256"] == _sha(lib) and len(builds) == 1
    assert _compile.compile_source(source, "twice") == lib and len(builds) == 1
    lib.write_bytes(b"\x7fELF planted")
    with pytest.warns(RuntimeWarning, match="failed verification"):
        assert _compile.compile_source(source, "twice") == lib
    assert len(builds) == 2 and _manifest(lib)["library_sha256"] == _sha(lib)


# ---------------------------------------------------------------------------------- the directory


@pytest.mark.parametrize("case", ["group-writable", "world-writable", "symlink"])
def test_unsafe_cache_directory_is_refused(cache, tmp_path, builds, monkeypatch, case):
    f = _function(1.0)
    _compile.compile_function(f)  # a genuine library is there, and another model's under its name
    lib = _library(cache)
    monkeypatch.setenv("OPTCAL_CACHE_DIR", str(tmp_path / "other"))
    _compile.compile_function(_function(2.0))
    lib.write_bytes(_library(tmp_path / "other").read_bytes())
    m = _manifest(lib)
    m.update(library_sha256=_sha(lib), library_size=lib.stat().st_size)
    lib.with_suffix(".json").write_text(json.dumps(m))
    if case == "symlink":
        link = tmp_path / "link"
        link.symlink_to(cache, target_is_directory=True)
        monkeypatch.setenv("OPTCAL_CACHE_DIR", str(link))
        where, reason, fix = link, "symbolic link", "OPTCAL_CACHE_DIR"
    else:
        cache.chmod(0o770 if case == "group-writable" else 0o777)
        monkeypatch.setenv("OPTCAL_CACHE_DIR", str(cache))
        where, reason, fix = cache, case, f"chmod 700 {cache}"
    _fresh_process_cache(monkeypatch)
    builds.clear()
    before = sorted(os.listdir(cache))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        g = _compile.compile_function(f)
        h = _compile.compile_function(_function(3.0, name="another"))
    assert g is f and h.class_name() != "External" and builds == []
    assert len(caught) == 1  # one line, not one per Function
    message = str(caught[0].message)
    assert str(where) in message and reason in message and fix in message and "\n" not in message
    assert sorted(os.listdir(cache)) == before  # nothing built into it
    # results stay correct: the kinematic model falls back to interpreted CasADi
    p3 = oc.load_problem("paper_3dof")
    qs = p3.candidates()[::97]
    model = KinematicModel(p3.robot, p3.parameters, p3.measurement)
    assert model._batch("jacobian").compiled.class_name() != "External"
    monkeypatch.setenv("OPTCAL_NO_COMPILE", "1")
    reference = KinematicModel(p3.robot, p3.parameters, p3.measurement).jacobian_batch(qs)
    np.testing.assert_allclose(model.jacobian_batch(qs), reference, rtol=0, atol=0)


def _stat(mode, uid):
    return os.stat_result((mode, 0, 0, 1, uid, 0, 4096, 0, 0, 0))


def test_directory_check_function():
    d = stat.S_IFDIR
    assert _compile._unsafe_reason(_stat(d | 0o700, 1000), uid=1000) is None
    assert _compile._unsafe_reason(_stat(d | 0o755, 1000), uid=1000) is None
    assert "owned by uid 1001, not by you (uid 1000)" in _compile._unsafe_reason(_stat(d | 0o700, 1001), uid=1000)
    assert "group-writable" in _compile._unsafe_reason(_stat(d | 0o770, 1000), uid=1000)
    assert "world-writable" in _compile._unsafe_reason(_stat(d | 0o1777, 1000), uid=1000)
    assert "symbolic link" in _compile._unsafe_reason(_stat(stat.S_IFLNK | 0o777, 1000), uid=1000)
    assert "not a directory" in _compile._unsafe_reason(_stat(stat.S_IFREG | 0o600, 1000), uid=1000)


def test_directory_owned_by_someone_else_is_refused(cache, monkeypatch):
    f = _function(1.0)
    _compile.compile_function(f)
    _fresh_process_cache(monkeypatch)
    uid = os.getuid()
    monkeypatch.setattr(os, "getuid", lambda: uid + 4321)
    with pytest.warns(RuntimeWarning, match=f"owned by uid {uid}, not by you"):
        assert _compile.compile_function(f) is f
    # the library file is checked too (the directory check alone could be raced)
    reason = _compile._verify(_library(cache), _manifest(_library(cache)))
    assert reason is not None and "owned by uid" in reason


# ------------------------------------------------------------------------------------ racing builds


_RACER = r"""
import json, sys
import casadi as ca
import numpy as np
from optcal import _compile

builds = []
original = _compile._build
def counting(*args, **kwargs):
    builds.append(1)
    return original(*args, **kwargs)
_compile._build = counting

x = ca.SX.sym("x", 12)
p = ca.SX.sym("p", 12)
y = x
for i in range(60):
    y = ca.sin(y * (1 + 0.01 * i) + p) + ca.cos(ca.dot(y, p) * 0.1) * x
f = ca.Function("racer", [x, p], [y], ["x", "p"], ["y"])
print("ready", flush=True)
sys.stdin.read(1)  # all four start compiling at once
g = _compile.compile_function(f)
rng = np.random.default_rng(0)
args = [rng.normal(size=12), rng.normal(size=12)]
err = float(np.max(np.abs(np.asarray(g(*args)) - np.asarray(f(*args)))))
print(json.dumps({"external": g.class_name() == "External", "builds": len(builds), "err": err}))
"""


def test_racing_builders_all_end_with_a_verified_library(cache):
    procs = [subprocess.Popen([sys.executable, "-c", _RACER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=dict(os.environ, OPTCAL_CACHE_DIR=str(cache)))
             for _ in range(4)]
    try:
        for p in procs:
            assert p.stdout.readline().strip() == "ready"
        for p in procs:
            p.stdin.write("g")
            p.stdin.flush()
        results = []
        for p in procs:
            out, err = p.communicate(timeout=120)
            assert p.returncode == 0 and err == "", err
            results.append(json.loads(out))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert all(r["external"] and r["err"] < 1e-12 for r in results), results
    assert sum(r["builds"] for r in results) >= 2  # they really raced (a lone builder would be 1)
    lib = _library(cache, "racer")
    assert _manifest(lib)["library_sha256"] == _sha(lib)
    assert sorted(os.listdir(cache)) == sorted([lib.name, lib.with_suffix(".json").name])


# ------------------------------------------------------------------ manifests that are not files


def test_fifo_manifest_is_refused_at_once_not_waited_on(cache, builds, monkeypatch, tmp_path):
    import threading

    f = _function(1.0)
    _compile.compile_function(f)
    lib = _library(cache)
    genuine = _sha(lib)
    manifest = lib.with_suffix(".json")
    manifest.unlink()
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    os.link(fifo, manifest)  # the same FIFO under a second name, for the watchdog below
    checked, waited = threading.Event(), []
    verify = _compile._verify

    def first_check_returns(*args, **kwargs):
        try:
            return verify(*args, **kwargs)
        finally:
            checked.set()

    def release():  # if the first check is still blocked after 30 s (in open(), for a writer): be the writer
        if not checked.wait(30):
            waited.append(True)
            os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))

    monkeypatch.setattr(_compile, "_verify", first_check_returns)
    watchdog = threading.Thread(target=release, daemon=True)
    watchdog.start()
    _fresh_process_cache(monkeypatch)
    builds.clear()
    try:
        with pytest.warns(RuntimeWarning, match=r"failed verification \(manifest is not a regular file\)"):
            g = _compile.compile_function(f)
    finally:
        checked.set()
        watchdog.join()
    assert not waited  # the check did not wait for a writer
    assert g.class_name() == "External" and len(builds) == 1
    assert stat.S_ISREG(os.lstat(manifest).st_mode) and _manifest(lib)["library_sha256"] == _sha(lib) == genuine


_DEV_ZERO = r"""
import resource, sys, warnings
resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))  # reading /dev/zero whole ends here, not in swap
import casadi as ca
from optcal import _compile
x = ca.SX.sym("x", 3)
f = ca.Function("zerotest", [x], [ca.sin(x) * 2.0], ["x"], ["y"])
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    g = _compile.compile_function(f)
print(g.class_name(), *[str(w.message) for w in caught], sep="\n")
"""


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="no /dev/zero")
def test_manifest_symlinked_to_dev_zero_is_refused_without_reading_it(cache):
    env = dict(os.environ, OPTCAL_CACHE_DIR=str(cache))
    env.pop("OPTCAL_NO_COMPILE", None)

    def run():
        proc = subprocess.run([sys.executable, "-c", _DEV_ZERO], env=env, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
        return proc.stdout.splitlines()

    assert run() == ["External"]
    lib = _library(cache, "zerotest")
    manifest = lib.with_suffix(".json")
    genuine = _sha(lib)
    manifest.unlink()
    manifest.symlink_to("/dev/zero")
    lines = run()
    assert lines[0] == "External" and len(lines) == 2
    assert "failed verification (manifest is a symbolic link); rebuilding it" in lines[1]
    assert not manifest.is_symlink() and _manifest(lib)["library_sha256"] == _sha(lib) == genuine


def test_oversized_manifest_is_refused_without_reading_it_whole(cache, builds, monkeypatch):
    f = _function(1.0)
    _compile.compile_function(f)
    lib = _library(cache)
    manifest = lib.with_suffix(".json")
    with open(manifest, "r+b") as fh:  # a valid manifest, then 8 MiB of spaces (sparse)
        fh.seek(8 << 20)
        fh.write(b" ")
    reason = _compile._verify(lib, {})
    assert reason == f"manifest is larger than {_compile._MANIFEST_BYTES} bytes"
    _fresh_process_cache(monkeypatch)
    builds.clear()
    with pytest.warns(RuntimeWarning, match="manifest is larger than"):
        assert _compile.compile_function(f).class_name() == "External"
    assert len(builds) == 1 and _manifest(lib)["library_sha256"] == _sha(lib)


# ------------------------------------------------------------------------------------ a full disk


@pytest.mark.parametrize("where", ["new file", "write"])
def test_full_disk_never_deletes_a_verified_library(cache, builds, monkeypatch, where):
    """No room for the private copy that is loaded: the sound library stays (and is used once there is room)."""
    import errno

    f = _function(1.0)
    _compile.compile_function(f)
    lib = _library(cache)
    files = {p.name: p.read_bytes() for p in cache.iterdir()}
    full = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    if where == "new file":
        def mkstemp(*args, **kwargs):
            raise full

        monkeypatch.setattr(_compile.tempfile, "mkstemp", mkstemp)
    else:
        def copyfileobj(src, dst, *args):
            dst.write(src.read(100))
            raise full

        monkeypatch.setattr(_compile.shutil, "copyfileobj", copyfileobj)
    _fresh_process_cache(monkeypatch)
    builds.clear()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        g = _compile.compile_function(f)
    assert g is f  # interpreted: correct, slower
    assert [str(w.message) for w in caught] == [
        f"compiled library {lib} cannot be loaded (cannot be copied for loading (No space left on device)); "
        "using interpreted CasADi"]
    assert {p.name: p.read_bytes() for p in cache.iterdir()} == files  # the library, its manifest; no partial copy
    assert builds == []
    monkeypatch.undo()  # room again (the undo also drops the fixture's settings: restore them)
    monkeypatch.setenv("OPTCAL_CACHE_DIR", str(cache))
    monkeypatch.delenv("OPTCAL_NO_COMPILE", raising=False)
    monkeypatch.setattr(_compile, "_loaded", {})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        g = _compile.compile_function(f)
    assert g.class_name() == "External"
    np.testing.assert_allclose(_values(g), _values(f), rtol=1e-14)


# ------------------------------------------------------------------------------- worker processes


def test_worker_warnings_are_one_line_like_the_main_process(capsys):
    from optcal.simulation import _worker_warnings

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        _worker_warnings("simulate", frozenset())
        warnings.warn("compiled library x.so failed verification\n(forged)", RuntimeWarning)
    assert capsys.readouterr().err == "optcal simulate: warning: compiled library x.so failed verification\\n(forged)\n"


def test_unsafe_cache_warning_is_one_line_once_with_a_worker_pool(tmp_path):
    """The main process warns; the workers (spawned: their own warning machinery) neither repeat it nor
    print Python's two-line format."""
    unsafe = tmp_path / "cache"
    unsafe.mkdir()
    unsafe.chmod(0o777)
    env = dict(os.environ, OPTCAL_CACHE_DIR=str(unsafe))
    env.pop("OPTCAL_NO_COMPILE", None)
    proc = subprocess.run([sys.executable, "-m", "optcal", "simulate", "paper_4dof", "--random", "10", "--runs", "300",
                           "--workers", "2", "--json"], env=env, capture_output=True, text=True, timeout=300,
                          cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.splitlines() == [
        f"optcal simulate: warning: compile cache {unsafe} is not safe to load code from (it is world-writable "
        f"(mode 0777)); fix: chmod 700 {unsafe}, or set OPTCAL_CACHE_DIR to a private directory of yours; using "
        "interpreted CasADi (correct, slower)"]
    assert json.loads(proc.stdout)["study"]["runs"] == 300
    assert os.listdir(unsafe) == []


def test_failed_rebuild_after_an_unreadable_manifest_keeps_the_library(cache, monkeypatch):
    """Too many open files when reading the manifest, then a full disk for the rebuild: the library,
    not shown to be bad, is kept."""
    import errno
    import pathlib

    f = _function(1.0)
    _compile.compile_function(f)
    lib = _library(cache)
    files = {p.name: p.read_bytes() for p in cache.iterdir()}
    manifest = str(lib.with_suffix(".json"))
    busy = OSError(errno.EMFILE, os.strerror(errno.EMFILE))
    real_open, real_read_text = os.open, pathlib.Path.read_text

    def open_(path, *args, **kwargs):
        if str(path) == manifest:
            raise busy
        return real_open(path, *args, **kwargs)

    def read_text(self, *args, **kwargs):
        if str(self) == manifest:
            raise busy
        return real_read_text(self, *args, **kwargs)

    def build(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(_compile.os, "open", open_)
    monkeypatch.setattr(pathlib.Path, "read_text", read_text)
    monkeypatch.setattr(_compile, "_build", build)
    _fresh_process_cache(monkeypatch)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert _compile.compile_function(f) is f
    assert "No space left on device" in str(caught[-1].message)
    assert {p.name: p.read_bytes() for p in cache.iterdir()} == files
