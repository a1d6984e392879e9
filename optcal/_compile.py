"""On-demand compilation of CasADi Functions to shared libraries, cached on disk.

A Function is turned into C with CasADi's code generator, compiled with the system C compiler and loaded
back with ``ca.external``. The cache key is a hash of the generated source and the compiler command,
so a changed model or compiler never reuses a stale library. When no compiler is present, compilation
fails, or ``OPTCAL_NO_COMPILE=1`` is set, the original (interpreted) Function is returned.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca

__all__ = ["compile_function", "compile_source", "cache_dir", "c_compiler"]

_CFLAGS = ("-O3", "-fPIC", "-shared", "-std=c99")
_loaded = {}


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


def compile_function(f: ca.Function) -> ca.Function:
    """Return a compiled equivalent of ``f`` (same name, inputs and outputs), or ``f`` itself."""
    if os.environ.get("OPTCAL_NO_COMPILE", "") not in ("", "0"):
        return f
    cc = c_compiler()
    if cc is None:
        return f
    name = f.name()
    with tempfile.TemporaryDirectory() as tmp:
        cgen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        cgen.add(f)
        source_path = Path(cgen.generate(tmp + os.sep))
        key = _cache_key(source_path.read_bytes(), cc)
        if key in _loaded:
            return _loaded[key]
        library = cache_dir() / f"{name}_{key}.so"
        if not library.exists():
            try:
                _build(cc, source_path, library)
            except (OSError, subprocess.SubprocessError) as exc:
                warnings.warn(f"optcal: compiling {name} failed ({exc}); using interpreted CasADi", RuntimeWarning)
                return f
    compiled = ca.external(name, str(library))
    _loaded[key] = compiled
    return compiled


def _cache_key(source: bytes, cc: str) -> str:
    return hashlib.sha256(source + " ".join((cc,) + _CFLAGS).encode() + ca.__version__.encode()).hexdigest()[:20]


def _build(cc, source_path, library):
    library.parent.mkdir(parents=True, exist_ok=True)
    partial = library.parent / f".{library.name}.{os.getpid()}.tmp"
    subprocess.run([cc, *_CFLAGS, str(source_path), "-o", str(partial), "-lm"],
                   check=True, capture_output=True, timeout=600)
    os.replace(partial, library)  # atomic: concurrent builders never see a partial file


def compile_source(source_path, name: str, cc=None) -> Path:
    """Compile a C file to a shared library in :func:`cache_dir` (cached by content) and return its path.

    Same compiler, flags and cache as :func:`compile_function`. Raises ``FileNotFoundError`` when no
    compiler is found and ``subprocess.CalledProcessError`` (with ``stderr``) when compilation fails.
    """
    cc = cc or c_compiler()
    if cc is None:
        raise FileNotFoundError("no C compiler found ($CC, cc, gcc, clang)")
    source_path = Path(source_path)
    library = cache_dir() / f"{name}_{_cache_key(source_path.read_bytes(), cc)}.so"
    if not library.exists():
        _build(cc, source_path, library)
    return library
