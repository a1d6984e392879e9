"""On-demand compilation of CasADi Functions to shared libraries, cached on disk and verified before use.

A Function is turned into C with CasADi's code generator, compiled with the system C compiler and loaded
back with ``ca.external``. The cache key is a hash of the generated source, the compiler command and the
CasADi version, so a changed model or compiler never reuses a stale library. When no compiler is
present, compilation fails, the cache directory is unsafe, or ``OPTCAL_NO_COMPILE=1`` is set, the
original (interpreted) Function is returned: results stay correct, only slower.

Loading a shared library runs its code, so nothing is loaded that this process cannot vouch for:

- The cache directory (``$OPTCAL_CACHE_DIR``, else ``$XDG_CACHE_HOME/optcal`` or ``~/.cache/optcal``)
  is created with mode 0700. Before every use it must be a real directory (not a symlink), owned by
  the current user and not group- or world-writable; otherwise it is neither loaded from nor built
  into, and one warning line names the directory and the fix.
- Each library ``<name>_<key>.so`` has a manifest ``<name>_<key>.json`` written after a successful
  build: sha256 of the source and of the library, its size, the CasADi version, the compiler and
  flags, and the Function's name and input/output names and shapes. Before ``ca.external`` is called
  the manifest must parse and match the current source, compiler, flags and signature, and the
  library file (a regular file owned by the user) must have the recorded size and sha256. Both files
  are opened without following a symbolic link and without waiting (a FIFO would block the open),
  must be regular files, and at most 1 MiB of manifest is read (a link to /dev/zero is refused, not
  read). A missing library or manifest is built; anything else (garbled, linked or oversized
  manifest, truncated, random, empty or foreign library) is rebuilt with a warning, never loaded.
- A library is deleted only when it is shown to be bad: not when the private copy below cannot be
  written (a full disk: one warning, interpreted CasADi, the library kept for the next run), nor when
  its manifest could not be opened or read and the rebuild then fails.
- What is loaded is a private copy, verified again just before ``ca.external`` and unlinked right
  after: the dynamic loader would reuse a stale mapping of a path it loaded before, and a library
  overwritten in place while mapped would crash the process.
- After loading, the library's signature (inputs, outputs, names, sparsity sizes) is compared with the
  original Function and both are evaluated once at a fixed pseudo-random input (relative agreement
  1e-9). On a mismatch the library is discarded and rebuilt once, then the interpreted Function is
  used. No CasADi exception escapes: a broken cache never crashes the process.
- Builds write to a unique temporary name in the cache directory and ``os.replace`` it into place
  (the manifest likewise), so concurrent builders of the same Function never see each other's partial
  files and all end with a verified library; the builds are deterministic, so whichever copy lands is
  the same. The C source and the compiler's own temporary files live in a temporary directory. If
  the build is interrupted (KeyboardInterrupt, or the SIGTERM exception of :func:`optcal.cli.main`),
  the compiler's process group is killed and the partial library and temporary directory are removed.

The manifest is an integrity check against accidents (truncated files, races, a library of another
model copied under the expected name) and against other users; someone who can write to the user's own
0700 cache directory can forge a manifest too, and is not defended against.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import signal
import stat
import subprocess
import tempfile
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = ["compile_function", "compile_source", "cache_dir", "c_compiler", "CacheError"]

_CFLAGS = ("-O3", "-fPIC", "-shared", "-std=c99")
_LIBS = ("-lm",)
_FORMAT = 1              # manifest format
_TIMEOUT = 600           # s, one compiler run
_STALE = 3600            # s, leftover temporary files older than this are removed before a build
_RTOL = 1e-9             # compiled vs interpreted, relative to the output's largest entry
_MANIFEST_BYTES = 1 << 20  # the largest manifest read (a real one is a few kB)
_MISSING = "missing"     # verification outcome that is an ordinary cache miss (no warning)
_OPEN_FLAGS = (os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
               | getattr(os, "O_CLOEXEC", 0))  # no symlink followed, no wait on a FIFO
_loaded = {}             # key -> verified compiled Function (this process)
_warned = set()          # one warning per refused directory


class CacheError(OSError):
    """The compile cache cannot be used (unsafe directory, or a library that fails verification)."""


def cache_dir():
    """The directory holding compiled libraries (``$OPTCAL_CACHE_DIR`` or ``~/.cache/optcal``)."""
    root = os.environ.get("OPTCAL_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "optcal")
    return Path(root)


def c_compiler():
    """Path of the C compiler used (``$CC``, then cc, gcc, clang), or None."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


# ----------------------------------------------------------------------------------------------
# the cache directory


def _unsafe_reason(st, uid=None):
    """Why a directory with ``os.lstat`` result ``st`` must not hold libraries we load, or None."""
    uid = os.getuid() if uid is None else uid
    if stat.S_ISLNK(st.st_mode):
        return "it is a symbolic link"
    if not stat.S_ISDIR(st.st_mode):
        return "it is not a directory"
    if st.st_uid != uid:
        return f"it is owned by uid {st.st_uid}, not by you (uid {uid})"
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o002:
        return f"it is world-writable (mode {mode:04o})"
    if mode & 0o020:
        return f"it is group-writable (mode {mode:04o})"
    return None


def _safe_cache_dir():
    """Create (mode 0700) and check the cache directory; return it, or raise :class:`CacheError`."""
    directory = cache_dir()
    try:
        if not os.path.lexists(directory):
            directory.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.mkdir(directory, 0o700)
            except FileExistsError:  # a concurrent process created it
                pass
        st = os.lstat(directory)
    except OSError as exc:
        raise CacheError(f"compile cache {directory} cannot be created ({exc.strerror or exc}); "
                         f"set OPTCAL_CACHE_DIR to a writable directory of yours") from None
    reason = _unsafe_reason(st)
    if reason is not None:
        fix = (f"chmod 700 {directory}" if "writable" in reason else "remove it") + \
            ", or set OPTCAL_CACHE_DIR to a private directory of yours"
        raise CacheError(f"compile cache {directory} is not safe to load code from ({reason}); fix: {fix}")
    return directory


def _usable_cache_dir():
    """The checked cache directory, or None after warning once (then interpreted CasADi is used)."""
    try:
        return _safe_cache_dir()
    except CacheError as exc:
        key = str(cache_dir())
        if key not in _warned:
            _warned.add(key)
            warnings.warn(f"{exc}; using interpreted CasADi (correct, slower)", RuntimeWarning, stacklevel=3)
        return None


def cache_warnings():
    """Check the cache directory now, as :func:`compile_function` would (one warning if it is unsafe), and
    return the directories warned about so far, for :func:`share_cache_warnings` in worker processes (so the
    warning is printed once, by the main process, not again by every worker)."""
    if os.environ.get("OPTCAL_NO_COMPILE", "") in ("", "0") and c_compiler() is not None:
        _usable_cache_dir()
    return frozenset(_warned)


def share_cache_warnings(directories):
    """In a worker process: the cache directories the main process has already warned about."""
    _warned.update(directories)


# ----------------------------------------------------------------------------------------------
# manifests and verification


def _sha256(data):
    return hashlib.sha256(data).hexdigest()


def _manifest_path(library):
    return library.with_suffix(".json")


def _signature(f):
    """Name, and ``[name, rows, cols, nnz]`` of every input and output of a Function."""
    return {"function": f.name(),
            "inputs": [[f.name_in(i), f.size1_in(i), f.size2_in(i), f.nnz_in(i)] for i in range(f.n_in())],
            "outputs": [[f.name_out(i), f.size1_out(i), f.size2_out(i), f.nnz_out(i)] for i in range(f.n_out())]}


def _expected(source, cc, name, signature):
    """The manifest entries a library must carry to be used (all but the library's own hash and size)."""
    expect = {"format": _FORMAT, "source_sha256": _sha256(source), "casadi_version": ca.__version__,
              "compiler": cc, "flags": list(_CFLAGS + _LIBS), "function": name}
    if signature is not None:
        expect.update(signature)
    return expect


def _cache_key(source: bytes, cc: str) -> str:
    return hashlib.sha256(source + " ".join((cc,) + _CFLAGS).encode() + ca.__version__.encode()).hexdigest()[:20]


def _open_regular(path):
    """``(file, None)`` for a regular file opened without following a symlink, else ``(None, reason)``.

    Opening does not wait (``O_NONBLOCK``: a FIFO would block until a writer comes); a FIFO, device,
    directory or symbolic link is refused. ``FileNotFoundError`` propagates.
    """
    try:
        fd = os.open(path, _OPEN_FLAGS)
    except FileNotFoundError:
        raise
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return None, "is a symbolic link"
        return None, f"cannot be opened ({exc.strerror or exc})"
    fh = os.fdopen(fd, "rb")
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        fh.close()
        return None, "is not a regular file"
    return fh, None


def _read_manifest(path):
    """``(text, None)``, or ``(None, reason)``; ``(None, _MISSING)`` when there is none."""
    try:
        fh, reason = _open_regular(path)
    except FileNotFoundError:
        return None, _MISSING  # a library without manifest (older optcal, or a builder between its two renames)
    if fh is None:
        return None, f"manifest {reason}"
    with fh:
        try:
            data = fh.read(_MANIFEST_BYTES + 1)
        except OSError as exc:
            return None, f"manifest unreadable ({exc.strerror or exc})"
    if len(data) > _MANIFEST_BYTES:
        return None, f"manifest is larger than {_MANIFEST_BYTES} bytes"
    try:
        return data.decode("utf-8"), None
    except UnicodeDecodeError:
        return None, "manifest is not UTF-8 text"


def _verify(library, expect, manifest_path=None):
    """None if ``library`` and its manifest are what ``expect`` describes; else the reason (a short text).

    ``manifest_path`` defaults to the library's own (``<name>_<key>.json``). Both are opened without
    following symlinks or waiting on a FIFO, must be regular files, and the manifest is read up to
    ``_MANIFEST_BYTES``.
    """
    try:
        fh, reason = _open_regular(library)
    except FileNotFoundError:
        return _MISSING
    if fh is None:
        return f"the library {reason}"
    with fh:
        st = os.fstat(fh.fileno())
        if st.st_uid != os.getuid():
            return f"owned by uid {st.st_uid}, not by you"
        text, reason = _read_manifest(manifest_path or _manifest_path(library))
        if text is None:
            return reason
        try:
            manifest = json.loads(text)
        except ValueError:
            return "manifest is not valid JSON"
        if not isinstance(manifest, dict):
            return "manifest is not a JSON object"
        for key, value in expect.items():
            if manifest.get(key) != value:
                return f"manifest {key} does not match"
        if st.st_size != manifest.get("library_size"):
            return f"size {st.st_size} bytes, the manifest says {manifest.get('library_size')}"
        if _sha256(fh.read()) != manifest.get("library_sha256"):
            return "sha256 does not match the manifest"
    return None


def _unlink(path):
    try:
        os.unlink(path)
    except OSError:
        pass


def _discard(library):
    """Remove a library and its manifest (best effort)."""
    _unlink(library)
    _unlink(_manifest_path(library))


def _write_atomic(path, data):
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    finally:
        _unlink(tmp)  # gone after a successful replace


# ----------------------------------------------------------------------------------------------
# building


def _kill_group(proc):
    """Stop a compiler started in its own session, and whatever it started (cc1, as, ld)."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)  # gcc's driver removes its temporary files on SIGTERM
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            # WNOWAIT: do not reap the leader yet, so the group id stays ours for the SIGKILL below
            if os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None:
                break
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, ChildProcessError, PermissionError):
        pass
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:  # pragma: no cover - SIGKILLed processes do exit
        pass


def _run_compiler(cmd, workdir):
    env = dict(os.environ, TMPDIR=str(workdir))  # the compiler's temporary files go with ours
    proc = subprocess.Popen(cmd, cwd=workdir, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=_TIMEOUT)
    except BaseException:  # timeout, KeyboardInterrupt, SIGTERM (optcal.cli): no compiler outlives us
        _kill_group(proc)
        raise
    if proc.returncode != 0:
        raise subprocess.CalledProcessError(proc.returncode, cmd, out, err)


def _remove_stale(directory):
    now = time.time()
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return
    for entry in entries:
        if entry.name.startswith(".") and entry.name.endswith(".tmp"):
            try:
                if now - entry.stat(follow_symlinks=False).st_mtime > _STALE:
                    _unlink(entry.path)
            except OSError:
                pass


def _build(cc, source, library, expect, workdir):
    """Compile ``source`` (a path, relative to ``workdir`` or absolute) into ``library`` with its manifest."""
    _remove_stale(library.parent)
    fd, partial = tempfile.mkstemp(dir=library.parent, prefix=f".{library.stem}.", suffix=".tmp")
    os.close(fd)
    try:
        _run_compiler([cc, *_CFLAGS, str(source), "-o", partial, *_LIBS], workdir)
        os.chmod(partial, 0o700)
        with open(partial, "rb") as fh:
            data = fh.read()
        manifest = dict(expect, library_sha256=_sha256(data), library_size=len(data), built=time.time())
        os.replace(partial, library)  # atomic: no reader ever sees a partial library
        _write_atomic(_manifest_path(library), json.dumps(manifest, indent=1).encode())
    finally:
        _unlink(partial)  # the partial file of an interrupted or failed build


def _unreadable(reason):
    """Whether a verification ``reason`` says only that a file could not be opened or read here (too many
    open files, an I/O error): no proof that the library is bad, so a failed rebuild must not delete it."""
    return "cannot be opened" in reason or reason.startswith("manifest unreadable")


def _ensure_built(library, expect, build):
    """Make ``library`` a verified build: keep a valid one, else (re)build and verify again."""
    reason = first = _verify(library, expect)
    if reason is None:
        return
    if reason != _MISSING:
        warnings.warn(f"compiled library {library} failed verification ({reason}); rebuilding it",
                      RuntimeWarning, stacklevel=3)
    for _ in range(3):  # a concurrent builder can swap files between our two renames; builds agree
        try:
            build()
        except BaseException:
            if first != _MISSING and not _unreadable(first):
                _discard(library)  # never leave a library that failed verification behind
            raise
        reason = _verify(library, expect)
        if reason is None:
            return
    raise CacheError(f"compiled library {library} fails verification right after building it ({reason})")


# ----------------------------------------------------------------------------------------------
# loading


def _nonzeros(values):
    return np.concatenate([np.asarray(ca.DM(v).nonzeros(), dtype=float).ravel() for v in values]) \
        if values else np.zeros(0)


def _mismatch(compiled, f):
    """None if the loaded Function has ``f``'s signature and values at a fixed random input, else why not."""
    if _signature(compiled) != _signature(f):
        return "its inputs/outputs differ from the Function's"
    rng = np.random.default_rng(20240611)
    args = [ca.DM(f.sparsity_in(i), rng.uniform(-1.0, 1.0, f.nnz_in(i))) for i in range(f.n_in())]
    try:
        got = _nonzeros(compiled.call(args))
    except Exception:  # casadi raises RuntimeError
        return "evaluating it failed"
    want = _nonzeros(f.call(args))
    scale = np.max(np.abs(want[np.isfinite(want)]), initial=0.0)
    same = np.isclose(got, want, rtol=0.0, atol=_RTOL * max(scale, 1e-300), equal_nan=True)
    if not np.all(same):
        return f"its values differ from the Function's (max |difference| {np.nanmax(np.abs(got - want)):.3g})"
    return None


def _private_copy(library):
    """A copy of ``library`` under a new unique name, for ``ca.external``.

    Two reasons not to load the canonical path: the dynamic loader reuses an already loaded library of
    the same path even when the file was replaced since (so loading it after a rebuild could map the
    refused code), and a library overwritten in place (``cp x.so ...``) while mapped crashes the
    process that loaded it. The copy is verified, loaded and unlinked at once.
    """
    src, reason = _open_regular(library)
    if src is None:
        raise CacheError(f"{library} {reason}")
    with src:
        fd, copy = tempfile.mkstemp(dir=library.parent, prefix=f".{library.stem}.", suffix=".load.tmp")
        try:
            with os.fdopen(fd, "wb") as out:
                shutil.copyfileobj(src, out)
        except BaseException:
            _unlink(copy)
            raise
    return Path(copy)


def _load_checked(name, library, expect, f):
    """``(compiled, None, False)`` for a verified library that behaves like ``f``, else ``(None, reason,
    at_fault)``: ``at_fault`` is False when the library is sound and only loading it failed here (no room
    for the private copy: a full disk), so it must be kept, not deleted."""
    try:
        copy = _private_copy(library)
    except OSError as exc:  # CacheError included
        return None, f"cannot be copied for loading ({exc.strerror or exc})", _verify(library, expect) is not None
    try:
        reason = _verify(copy, expect, _manifest_path(library))  # exactly the file that is loaded
        if reason is not None:  # the copy is bad: the library too, or only the copy (a short write)?
            return None, reason, _verify(library, expect) is not None
        try:
            compiled = ca.external(name, str(copy))
        except Exception as exc:  # casadi raises RuntimeError, with a long message
            lines = [line.strip() for line in str(exc).splitlines() if "Cannot load" in line]
            return None, (lines[0] if lines else "ca.external failed"), True
    finally:
        _unlink(copy)  # the loaded mapping stays valid
    reason = _mismatch(compiled, f)
    if reason is not None:
        return None, reason, True
    return compiled, None, False


# ----------------------------------------------------------------------------------------------
# public


def compile_function(f: ca.Function) -> ca.Function:
    """Return a compiled equivalent of ``f`` (same name, inputs and outputs), or ``f`` itself.

    ``f`` itself is returned (after one warning line where something is wrong) when compiling is
    disabled (``OPTCAL_NO_COMPILE=1``), no compiler is found, the cache directory is unsafe, or the
    build or its verification fails; see the module docstring for what is verified.
    """
    if os.environ.get("OPTCAL_NO_COMPILE", "") not in ("", "0"):
        return f
    cc = c_compiler()
    if cc is None:
        return f
    directory = _usable_cache_dir()
    if directory is None:
        return f
    name = f.name()
    try:
        with tempfile.TemporaryDirectory(prefix="optcal-cc-") as tmp:
            cgen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
            cgen.add(f)
            source_path = Path(cgen.generate(tmp + os.sep))
            source = source_path.read_bytes()
            key = _cache_key(source, cc)
            if key in _loaded:
                return _loaded[key]
            library = directory / f"{name}_{key}.so"
            expect = _expected(source, cc, name, _signature(f))

            def build():  # relative source name and fixed flags: byte-identical builds everywhere
                _build(cc, source_path.name, library, expect, tmp)

            for attempt in range(2):
                _ensure_built(library, expect, build)
                compiled, reason, at_fault = _load_checked(name, library, expect, f)
                if compiled is not None:
                    break
                if not at_fault:  # a sound, verified library (the disk is full, say): keep it for next time
                    warnings.warn(f"compiled library {library} cannot be loaded ({reason}); using interpreted "
                                  "CasADi", RuntimeWarning, stacklevel=2)
                    return f
                _discard(library)
                warnings.warn(f"compiled library {library} does not behave like {name} ({reason}); "
                              + ("rebuilding it" if attempt == 0 else "using interpreted CasADi"),
                              RuntimeWarning, stacklevel=2)
            else:
                return f
    except (OSError, subprocess.SubprocessError, RuntimeError) as exc:  # CacheError is an OSError; casadi raises RuntimeError
        detail = exc
        if isinstance(exc, subprocess.CalledProcessError):
            first = (exc.stderr or b"").decode(errors="replace").strip().splitlines()[:1]
            detail = first[0] if first else f"exit status {exc.returncode}"
        warnings.warn(f"compiling {name} failed ({detail}); using interpreted CasADi", RuntimeWarning, stacklevel=2)
        return f
    _loaded[key] = compiled
    return compiled


def compile_source(source_path, name: str, cc=None) -> Path:
    """Compile a C file to a verified shared library in :func:`cache_dir` (cached by content); its path.

    Same compiler, flags, cache and manifest checks as :func:`compile_function` (without the evaluation
    check: there is no Function to compare with). Raises ``FileNotFoundError`` when no compiler is
    found, :class:`CacheError` (an ``OSError``) when the cache directory is unsafe or the library fails
    verification after building, and ``subprocess.CalledProcessError`` (with ``stderr``) when
    compilation fails.
    """
    cc = cc or c_compiler()
    if cc is None:
        raise FileNotFoundError("no C compiler found ($CC, cc, gcc, clang)")
    source_path = Path(source_path).resolve()
    source = source_path.read_bytes()
    directory = _safe_cache_dir()
    library = directory / f"{name}_{_cache_key(source, cc)}.so"
    expect = _expected(source, cc, name, None)
    with tempfile.TemporaryDirectory(prefix="optcal-cc-") as tmp:
        _ensure_built(library, expect, lambda: _build(cc, source_path, library, expect, tmp))
    return library
