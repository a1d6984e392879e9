"""Writing a generated C package to disk (atomically) and loading a compiled one back."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from .._compile import c_compiler, compile_source
from ..errors import OptcalError
from .._files import _umask, to_json
from ..columns import read_parameter_file
from ..problem import Problem
from .symbolic import functions as _functions
from .templates import add_void_casts, demo_c, dimensions as _dims, header_doc, makefile, parameters_h, readme

FUNCTIONS = ("fk", "predict", "jacobian", "residual", "gn_terms", "gn_solve")
"""Short names of the generated functions (the C names are ``<prefix>_<name>``)."""

MANIFEST = "optcal_codegen.json"

_C_KEYWORDS = frozenset("""
auto break case char const continue default do double else enum extern float for goto if inline int
long register restrict return short signed sizeof static struct switch typedef union unsigned void
volatile while _Bool _Complex _Imaginary _Alignas _Alignof _Atomic _Generic _Noreturn _Static_assert
_Thread_local alignas alignof bool false nullptr static_assert thread_local true typeof typeof_unqual
constexpr
""".split())

def check_prefix(prefix):
    """Validate a C symbol prefix; return it or raise :class:`OptcalError` naming the problem."""
    if not isinstance(prefix, str) or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", prefix):
        raise OptcalError(f"prefix {prefix!r} is not a C identifier (letters, digits and _, not starting with a digit)")
    if prefix in _C_KEYWORDS:
        raise OptcalError(f"prefix {prefix!r} is a C keyword")
    if prefix.startswith("_"):
        raise OptcalError(f"prefix {prefix!r} starts with '_' (reserved for the C implementation)")
    if prefix.lower().startswith("casadi"):
        raise OptcalError(f"prefix {prefix!r} starts with 'casadi' (reserved for CasADi's runtime symbols)")
    if len(prefix) > 63:
        raise OptcalError(f"prefix of {len(prefix)} characters is too long (at most 63, C99's significant length "
                          "of an identifier)")
    return prefix


def read_parameters_json(path, problem: Problem):
    """The full parameter vector from a params.json: :func:`optcal.io.read_parameter_file`."""
    return read_parameter_file(path, problem, what="parameter")


# --------------------------------------------------------------------------------------------------
# Writing


def _prepare_output(out, force):
    """Validate the output directory before anything is written; return (out, parent)."""
    try:
        return _check_output_directory(Path(out), force)
    except OSError as exc:  # a name too long, a symbolic-link loop, ...
        text = str(out) if len(str(out)) <= 200 else str(out)[:197] + "..."
        raise OptcalError(f"cannot create {text}: {(exc.strerror or str(exc)).lower()}") from None


def _check_output_directory(out, force):
    if out.exists() and not out.is_dir():
        raise OptcalError(f"output path {out} exists and is not a directory")
    if out.is_dir():
        try:
            entries = list(out.iterdir())
        except OSError as exc:
            raise OptcalError(f"cannot read output directory {out}: {exc.strerror}") from None
        if entries and not force:
            raise OptcalError(f"output directory {out} exists and is not empty (use --force to overwrite)")
        if not os.access(out, os.W_OK | os.X_OK):
            raise OptcalError(f"output directory {out} is not writable")
    parent = out.absolute().parent
    if not parent.is_dir():
        what = "is not a directory" if parent.exists() else "does not exist"
        raise OptcalError(f"cannot create {out}: parent directory {parent} {what}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OptcalError(f"cannot create {out}: parent directory {parent} is not writable")
    return out, parent


def generate_c(problem: Problem, out, prefix: str = "optcal", params=None, force: bool = False):
    """Write the C package for ``problem`` into directory ``out``.

    Parameters
    ----------
    problem : Problem
    out : path-like
        Output directory. It must not exist, or be empty; with ``force`` an existing directory's
        files of the same names are replaced (other files are left alone). Its parent must exist.
    prefix : str
        C symbol prefix (a C identifier, not a keyword): functions are ``<prefix>_fk`` etc.
    params : array-like, shape (n_all,), or path-like, optional
        The identified full parameter vector (SI), or a JSON file ``{"parameters": {name: value}}``
        (see :func:`read_parameters_json`).
    force : bool

    Returns
    -------
    dict
        ``directory``, ``prefix``, ``files`` (names written), ``functions`` (C names) and the
        dimensions ``d``, ``n_all``, ``m``, ``n_rows``, ``n_y``.
    """
    check_prefix(prefix)
    if params is not None and not isinstance(params, (np.ndarray, list, tuple)):
        p_identified = read_parameters_json(params, problem)
    elif params is not None:
        p_identified = np.asarray(params, dtype=float)
        if p_identified.shape != (problem.model.n_all,) or not np.all(np.isfinite(p_identified)):
            raise OptcalError(f"identified parameters must be {problem.model.n_all} finite values, "
                              f"got shape {p_identified.shape}")
    else:
        p_identified = None
    out, parent = _prepare_output(out, force)

    dims = _dims(problem)
    functions = _functions(problem, prefix)
    files = {}
    tmp = None
    try:
        tmp = Path(tempfile.mkdtemp(dir=parent, prefix=f".{out.name}.", suffix=".tmp"))
    except OSError as exc:
        raise OptcalError(f"cannot create {out}: cannot write in {parent} ({exc.strerror})") from None
    try:
        cg = ca.CodeGenerator(f"{prefix}.c", {"with_header": True})
        for short in FUNCTIONS:
            cg.add(functions[short])
        cg.generate(str(tmp) + os.sep)
        source = (tmp / f"{prefix}.c").read_text()
        header = (tmp / f"{prefix}.h").read_text()
        files[f"{prefix}.c"] = add_void_casts(source)
        guard = f"{prefix.upper()}_H"
        files[f"{prefix}.h"] = (header_doc(problem, prefix, dims, p_identified is not None)
                                + f"#ifndef {guard}\n#define {guard}\n\n" + header + f"\n#endif /* {guard} */\n")
        files["parameters.h"] = parameters_h(problem, prefix, p_identified)
        files["demo.c"] = demo_c(problem, prefix)
        files["Makefile"] = makefile(prefix)
        files["README.md"] = readme(problem, prefix, dims, p_identified)
        manifest = dict(format="optcal-codegen-1", prefix=prefix, problem=problem.name, robot=problem.robot.name,
                        measurement=problem.measurement, **dims,
                        parameter_names=list(problem.robot.parameter_names),
                        parameters=list(problem.parameters), param_index=[int(i) for i in problem.param_index],
                        nominal=problem.robot.nominal, identified=p_identified,
                        functions={s: f"{prefix}_{s}" for s in FUNCTIONS}, source=f"{prefix}.c",
                        casadi_version=ca.__version__)
        files[MANIFEST] = to_json(manifest)
        for name, text in files.items():
            (tmp / name).write_text(text)
        _move_into_place(tmp, out, list(files))
        tmp = None
    except OSError as exc:
        raise OptcalError(f"cannot write {out}: {exc.strerror or exc}") from None
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return dict(directory=str(out), prefix=prefix, files=sorted(files),
                functions=[f"{prefix}_{s}" for s in FUNCTIONS], **dims)


def _move_into_place(tmp, out, names):
    for stray in set(p.name for p in tmp.iterdir()) - set(names):  # CasADi's own outputs we rewrote
        (tmp / stray).unlink()
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; give the package the usual permissions
    if not out.exists():
        os.rename(tmp, out)
        return
    if not any(out.iterdir()):
        out.rmdir()
        os.rename(tmp, out)
        return
    for name in names:  # --force into a non-empty directory: replace our files, one atomic rename each
        os.replace(tmp / name, out / name)
    tmp.rmdir()


# --------------------------------------------------------------------------------------------------
# Loading


@dataclass
class GeneratedLibrary:
    """A compiled generated package: its functions as ``ca.Function`` (``ca.external``) and metadata.

    Attributes
    ----------
    fk, predict, jacobian, residual, gn_terms, gn_solve : casadi.Function
        The generated functions (called with numpy arrays, return ``casadi.DM``); see :mod:`optcal.codegen`.
    manifest : dict
        The package's ``optcal_codegen.json``.
    library : pathlib.Path
        The shared library (in the compile cache).
    nominal, p_default : numpy.ndarray, shape (n_all,)
        The nominal vector, and the identified one if the package has it (else nominal).
    """

    functions: dict
    manifest: dict
    library: Path

    def __getattr__(self, name):
        functions = self.__dict__.get("functions", {})
        if name in functions:
            return functions[name]
        raise AttributeError(name)

    @property
    def nominal(self):
        return np.array(self.manifest["nominal"], dtype=float)

    @property
    def p_default(self):
        ident = self.manifest.get("identified")
        return self.nominal if ident is None else np.array(ident, dtype=float)


def compile_codegen(directory) -> GeneratedLibrary:
    """Compile a package written by :func:`generate_c` into a shared library and load its functions.

    The library is built with the system C compiler (as in :mod:`optcal._compile`, same flags) into
    the compile cache, keyed by the source's content and checked against its manifest (sha256 of
    source and library) before loading, so the package directory itself is not modified. Raises :class:`OptcalError` when the directory is not a package, no compiler is found or
    compilation fails.
    """
    directory = Path(directory)
    manifest_path = directory / MANIFEST
    if not manifest_path.is_file():
        raise OptcalError(f"{directory} is not an optcal codegen package (no {MANIFEST})")
    try:
        manifest = json.loads(manifest_path.read_text())
        prefix, functions, source = manifest["prefix"], manifest["functions"], manifest["source"]
    except (json.JSONDecodeError, KeyError, TypeError):
        raise OptcalError(f"{manifest_path}: malformed manifest") from None
    source_path = directory / source
    if not source_path.is_file():
        raise OptcalError(f"{directory}: generated source {source} is missing")
    if c_compiler() is None:
        raise OptcalError("no C compiler found ($CC, cc, gcc, clang): cannot compile the generated code")
    try:
        library = compile_source(source_path, f"codegen_{prefix}")
    except subprocess.CalledProcessError as exc:
        first = (exc.stderr or b"").decode(errors="replace").strip().splitlines()[:1]
        raise OptcalError(f"compiling {source_path} failed: {first[0] if first else exc}") from None
    except (OSError, subprocess.SubprocessError) as exc:
        raise OptcalError(f"compiling {source_path} failed: {exc}") from None
    try:
        loaded = {short: ca.external(name, str(library)) for short, name in functions.items()}
    except RuntimeError:  # casadi's message is many lines; the library was verified by hash before
        raise OptcalError(f"{library} does not provide the functions listed in {manifest_path}") from None
    return GeneratedLibrary(functions=loaded, manifest=manifest, library=library)
