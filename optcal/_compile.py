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

__all__ = ["compile_function", "cache_dir", "c_compiler"]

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
        source = source_path.read_bytes()
        key = hashlib.sha256(source + " ".join((cc,) + _CFLAGS).encode() + ca.__version__.encode()).hexdigest()[:20]
        if key in _loaded:
            return _loaded[key]
        target_dir = cache_dir()
        library = target_dir / f"{name}_{key}.so"
        if not library.exists():
            try:
                target_dir.mkdir(parents=True, exist_ok=True)
                partial = target_dir / f".{library.name}.{os.getpid()}.tmp"
                subprocess.run([cc, *_CFLAGS, str(source_path), "-o", str(partial), "-lm"],
                               check=True, capture_output=True, timeout=600)
                os.replace(partial, library)  # atomic: concurrent builders never see a partial file
            except (OSError, subprocess.SubprocessError) as exc:
                warnings.warn(f"optcal: compiling {name} failed ({exc}); using interpreted CasADi", RuntimeWarning)
                return f
    compiled = ca.external(name, str(library))
    _loaded[key] = compiled
    return compiled
