"""C code generation for embedded evaluation of a problem's kinematic model.

:func:`generate_c` writes a self-contained C99 package built with CasADi's code generator from the
problem's :class:`~optcal.kinematics.KinematicModel`. Every function takes the *full* kinematic
parameter vector ``p`` as an input, so a calibrated vector is loaded at run time without regenerating
code. The package holds, for a prefix ``P``:

``P.c``, ``P.h``
    The generated functions, each ``int F(const casadi_real** arg, casadi_real** res, casadi_int* iw,
    casadi_real* w, int mem)`` (CasADi's calling convention, documented in ``P.h``):

    - ``P_fk(q, p) -> T`` (4×4 pose),
    - ``P_predict(q, p) -> y`` (predicted measurement: position, and for pose the rotation matrix),
    - ``P_jacobian(q, p) -> J`` (identification Jacobian, n_rows × m),
    - ``P_residual(q, y, p) -> e`` (measured minus predicted, in the Jacobian's rows),
    - ``P_gn_terms(q, y, p) -> (JtJ, Jte, e)`` (one configuration's contribution to the normal
      equations), and ``P_gn_solve(JtJ, Jte, p, lambda) -> (p_next, dx, info)`` (one damped
      Gauss–Newton step by a Cholesky factorisation).

    The Gauss–Newton pair is chosen over a stacked Jacobian for a fixed number k of configurations:
    the normal equations are a sum over configurations, so a controller accumulates any number of
    measurements (known only at run time) in O(m²) memory, and the solve needs no linear-algebra
    library on the board.
``parameters.h``
    Dimensions, parameter names and units, the nominal full parameter vector, the identified
    parameters' indices and, from ``--params``, the identified full vector.
``demo.c``, ``Makefile``, ``README.md``
    ``make -C DIR`` builds ``DIR/demo`` (``demo --jacobian q1_deg … qd_deg``, ``demo --fk …``).
``optcal_codegen.json``
    A manifest read by :func:`compile_codegen`, which compiles the package into a shared library
    (cached like :mod:`optcal._compile`) and loads its functions with ``ca.external``.
"""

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

from ._compile import c_compiler, compile_source
from .errors import OptcalError
from .io import _umask, read_parameter_file, to_json
from .problem import Problem

__all__ = ["generate_c", "compile_codegen", "read_parameters_json", "check_prefix", "GeneratedLibrary",
           "FUNCTIONS"]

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

_PIVOT_TOL = 1e-12  # relative Cholesky pivot below which gn_solve reports failure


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
    return prefix


def read_parameters_json(path, problem: Problem):
    """The full parameter vector from a params.json: :func:`optcal.io.read_parameter_file`."""
    return read_parameter_file(path, problem, what="parameter")


# --------------------------------------------------------------------------------------------------
# Symbolic functions


def _rotation_vector_sx(A):
    """Rotation vector of a 3×3 SX rotation matrix (valid for angles below ≈ 170°)."""
    w = 0.5 * ca.vertcat(A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1])
    s = ca.norm_2(w)
    c = 0.5 * (A[0, 0] + A[1, 1] + A[2, 2] - 1.0)
    angle = ca.atan2(s, c)
    scale = ca.if_else(s > 1e-12, angle / ca.fmax(s, 1e-12), 1.0 + s**2 / 6.0)
    return w * scale


def _cholesky_solve_sx(A, b):
    """Solve ``A x = b`` for symmetric positive definite SX ``A`` (lower triangle read); also count bad pivots."""
    m = A.size1()
    L = [[None] * m for _ in range(m)]
    bad = 0
    for j in range(m):
        s = A[j, j] - sum((L[j][k] ** 2 for k in range(j)), ca.SX(0))
        bad = bad + ca.if_else(s > _PIVOT_TOL * ca.fabs(A[j, j]), 0, 1)
        L[j][j] = ca.sqrt(ca.fmax(s, 0))
        for i in range(j + 1, m):
            L[i][j] = (A[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), ca.SX(0))) / L[j][j]
    z = [None] * m
    for i in range(m):
        z[i] = (b[i] - sum((L[i][k] * z[k] for k in range(i)), ca.SX(0))) / L[i][i]
    x = [None] * m
    for i in reversed(range(m)):
        x[i] = (z[i] - sum((L[k][i] * x[k] for k in range(i + 1, m)), ca.SX(0))) / L[i][i]
    return ca.vertcat(*x), bad


def _functions(problem: Problem, prefix: str):
    """The named CasADi Functions of the package, keyed by short name."""
    model = problem.model
    d, n_all, m = model.n_joints, model.n_all, model.n_params
    n_y = model.predict.size1_out(0)
    q = ca.SX.sym("q", d)
    p = ca.SX.sym("p", n_all)
    y = ca.SX.sym("y", n_y)
    T = model.fk(q, p)
    y_pred = model.predict(q, p)
    J = model.jacobian(q, p)
    e = y[:3] - y_pred[:3]
    if model.measurement == "pose":
        R_meas = ca.reshape(y[3:12], 3, 3)
        R_pred = ca.reshape(y_pred[3:12], 3, 3)
        e = ca.vertcat(e, _rotation_vector_sx(R_meas @ R_pred.T))
    JtJ = ca.SX.sym("JtJ", m, m)
    Jte = ca.SX.sym("Jte", m)
    lam = ca.SX.sym("lambda")
    dx, bad = _cholesky_solve_sx(JtJ + lam * ca.SX.eye(m), Jte)
    ok = bad == 0
    dx = ca.if_else(ok, dx, ca.DM.nan(m, 1))
    p_next = ca.SX(p)
    for k, i in enumerate(model.param_index):
        p_next[int(i)] = ca.if_else(ok, p[int(i)] + dx[k], p[int(i)])
    name = lambda short: f"{prefix}_{short}"  # noqa: E731
    return {
        "fk": ca.Function(name("fk"), [q, p], [T], ["q", "p"], ["T"]),
        "predict": ca.Function(name("predict"), [q, p], [y_pred], ["q", "p"], ["y"]),
        "jacobian": ca.Function(name("jacobian"), [q, p], [J], ["q", "p"], ["J"]),
        "residual": ca.Function(name("residual"), [q, y, p], [e], ["q", "y", "p"], ["e"]),
        "gn_terms": ca.Function(name("gn_terms"), [q, y, p], [ca.densify(J.T @ J), ca.densify(J.T @ e), e],
                                ["q", "y", "p"], ["JtJ", "Jte", "e"]),
        "gn_solve": ca.Function(name("gn_solve"), [JtJ, Jte, p, lam], [p_next, dx, bad],
                                ["JtJ", "Jte", "p", "lambda"], ["p_next", "dx", "info"]),
    }


# --------------------------------------------------------------------------------------------------
# Text of the package


def _c_number(x):
    x = float(x)
    text = repr(x)
    return text if ("e" in text or "." in text or "inf" in text or "nan" in text) else text + ".0"


def _c_array(values, per_line=4, indent="  "):
    values = [_c_number(v) for v in values]
    lines = [indent + ", ".join(values[i:i + per_line]) for i in range(0, len(values), per_line)]
    return ",\n".join(lines)


def _dims(problem):
    model = problem.model
    return dict(d=model.n_joints, n_all=model.n_all, m=model.n_params, n_rows=model.n_rows,
                n_y=int(model.predict.size1_out(0)))


def _joint_units(problem):
    return ["m" if j.kind == "prismatic" else "rad" for j in problem.robot.joints]


def _safe(text):
    """Text safe inside a C block comment and a one-line C string."""
    return re.sub(r"[^\x20-\x7e]", "?", str(text)).replace("*/", "* /").replace("/*", "/ *")


def _header_doc(problem, prefix, dims, p_is_identified):
    P, U = prefix, prefix.upper()
    d, n_all, m, n_rows, n_y = (dims[k] for k in ("d", "n_all", "m", "n_rows", "n_y"))
    q_units = _joint_units(problem)
    q_desc = "rad" if set(q_units) == {"rad"} else "rad for revolute, m for prismatic joints"
    pose = problem.measurement == "pose"
    y_desc = ("position [m] (3), then the rotation matrix R\n"
              " *       column-major (9): y[3 + r + 3*c] = R(r, c)." if pose else "position [m] (3).")
    rows_desc = ("position [m] (rows 0-2), then the small-rotation vector [rad]\n"
                 " *       (rows 3-5): for a parameter change dp, R(p + dp) ~ (I + [J_rot dp]x) R(p), base frame."
                 if pose else "position [m] (rows 0-2).")
    e_desc = ("position of y minus the predicted\n"
              " *       position [m], then the rotation vector [rad] of R_y R_pred^T (for rotation errors below\n"
              " *       about 170 degrees)." if pose else "position of y minus the\n"
              " *       predicted position [m].")
    return f"""/*
 * {P}.h: kinematic model of robot '{_safe(problem.robot.name)}' (problem '{_safe(problem.name)}',
 * {problem.measurement} measurement), generated by optcal with CasADi {ca.__version__}.
 * Compile {P}.c with any C99 compiler and link with -lm.
 *
 * DIMENSIONS (also as macros in parameters.h)
 *   d      = {d:<3} joints            ({U}_N_Q)
 *   n_all  = {n_all:<3} kinematic parameters, the full vector p ({U}_N_ALL), SI (m, rad), in the order
 *                of {P}_parameter_names[] in parameters.h
 *   m      = {m:<3} identified parameters ({U}_N_PARAMS), at p[{P}_identified_index[k]], k = 0..m-1
 *   n_rows = {n_rows:<3} measurement rows per configuration ({U}_N_ROWS)
 *   n_y    = {n_y:<3} entries of a measurement y ({U}_N_Y)
 *
 * CALLING CONVENTION (CasADi generated code; every function below has this signature)
 *   int F(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);
 *   - arg[i] points to input i, res[i] to output i, in the order listed below. Every array is DENSE
 *     and COLUMN-MAJOR: entry (r, c) of an nr x nc matrix is at [r + c*nr]. A NULL arg[i] is read as
 *     zeros; a NULL res[i] skips that output.
 *   - arg and res must have room for F_SZ_ARG and F_SZ_RES pointers; iw and w are work arrays of at
 *     least F_SZ_IW integers and F_SZ_W reals (macros below; F_work(&n_arg, &n_res, &n_iw, &n_w)
 *     returns the same at run time, F_work_bytes the sizes in bytes). Where a size is 0, pass NULL.
 *   - mem: a memory slot; these functions keep no state, so pass 0 (or the value of F_checkout(),
 *     returned again with F_release(mem)). F_incref()/F_decref() are reference counting hooks for
 *     frameworks that expect them; here they do nothing and need not be called.
 *   - Returns 0 (success). Evaluation allocates nothing, does no I/O and runs a fixed sequence of
 *     floating-point operations; intermediate values are local variables (stack). The functions are
 *     reentrant: threads may call them concurrently with their own arg/res/iw/w.
 *   - F_n_in(), F_n_out(), F_name_in(i), F_name_out(i), F_sparsity_in(i), F_sparsity_out(i) describe
 *     the inputs and outputs at run time (CasADi's sparsity format; all dense here).
 *   - casadi_real is double and casadi_int is long long unless defined before including this file
 *     (a float build loses the 1e-12 agreement with optcal).
 *
 * FUNCTIONS (inputs -> outputs; joint positions q in {q_desc})
 *   {P}_fk(q[{d}], p[{n_all}]) -> T[4x4]
 *       End-effector pose in the base frame: homogeneous transform, column-major, so the position is
 *       T[12], T[13], T[14] and T[15] = 1.
 *   {P}_predict(q[{d}], p[{n_all}]) -> y[{n_y}]
 *       Predicted measurement: {y_desc}
 *   {P}_jacobian(q[{d}], p[{n_all}]) -> J[{n_rows}x{m}]
 *       Identification Jacobian d(measurement)/d(identified parameters), column-major (column k is
 *       parameter {P}_identified_index[k]). Rows: {rows_desc}
 *   {P}_residual(q[{d}], y[{n_y}], p[{n_all}]) -> e[{n_rows}]
 *       Measured minus predicted, in the rows of J: {e_desc}
 *   {P}_gn_terms(q[{d}], y[{n_y}], p[{n_all}]) -> JtJ[{m}x{m}], Jte[{m}], e[{n_rows}]
 *       One measured configuration's contribution J^T J and J^T e to the Gauss-Newton normal
 *       equations (and its residual e). Sum JtJ and Jte over the measured configurations.
 *   {P}_gn_solve(JtJ[{m}x{m}], Jte[{m}], p[{n_all}], lambda[1]) -> p_next[{n_all}], dx[{m}], info[1]
 *       One damped Gauss-Newton (Levenberg) step: solves (JtJ + lambda*I) dx = Jte by Cholesky (the
 *       lower triangle of JtJ is read) and returns p_next = p with the identified entries increased by
 *       dx. info = number of Cholesky pivots not above {_PIVOT_TOL:g} times their diagonal entry;
 *       info > 0 means the measurements do not determine the parameters
 *       (too few or badly chosen configurations, or lambda too small): then dx is NaN and p_next = p.
 *       lambda = 0 is the plain Gauss-Newton step. Iterate gn_terms/gn_solve until |dx| is small.
 *
 * The parameter vector p is an input everywhere: load a calibrated vector at run time, no
 * regeneration needed. parameters.h holds {P}_nominal[]{", " + P + "_identified[]" if p_is_identified else ""} and
 * {P}_p_default ({"the identified vector" if p_is_identified else "the nominal vector"}).
 */
"""


def _add_void_casts(source):
    """Silence ``-Wunused-parameter`` in CasADi's generated bodies by casting unused arguments to void."""
    def repl(match):
        head, params = match.group(0), match.group("params")
        names = [re.split(r"[\s*]+", p.strip())[-1] for p in params.split(",") if p.strip() not in ("", "void")]
        body = source_of_function(match.end())
        casts = " ".join(f"(void){n};" for n in names if not re.search(rf"\b{re.escape(n)}\b", body))
        return head + ("\n  " + casts if casts else "")

    def source_of_function(start):
        depth, i = 1, start
        while depth and i < len(source):
            depth += {"{": 1, "}": -1}.get(source[i], 0)
            i += 1
        return source[start:i]

    pattern = re.compile(r"^(?:static |CASADI_SYMBOL_EXPORT )[^\n;]*?\w+\((?P<params>[^()]*)\) \{$", re.M)
    return pattern.sub(repl, source)


def _parameters_h(problem, prefix, p_identified):
    P, U = prefix, prefix.upper()
    dims = _dims(problem)
    robot = problem.robot
    names = robot.parameter_names
    units = [u for _, _, u in robot.parameters]
    idx = [int(i) for i in problem.param_index]
    name_lines = ",\n".join(f'  "{n}"' for n in names)
    unit_lines = ",\n".join(f'  "{u}"' for u in units)
    limits = robot.limits.ravel()
    have = p_identified is not None
    out = [f"""/*
 * parameters.h: kinematic parameters of robot '{_safe(robot.name)}' (problem '{_safe(problem.name)}'), SI units,
 * generated by optcal. The full parameter vector p has {P.upper()}_N_ALL entries in the order of
 * {P}_parameter_names; the identified parameters (the columns of {P}_jacobian) are
 * p[{P}_identified_index[k]], k = 0 .. {U}_N_PARAMS - 1 (0-based).
 */
#ifndef {U}_PARAMETERS_H
#define {U}_PARAMETERS_H

#define {U}_N_Q {dims['d']}
#define {U}_N_ALL {dims['n_all']}
#define {U}_N_PARAMS {dims['m']}
#define {U}_N_ROWS {dims['n_rows']}
#define {U}_N_Y {dims['n_y']}
#define {U}_HAVE_IDENTIFIED {1 if have else 0}

/* Parameter names and units ("m" or "rad"), in the order of p. */
static const char* const {P}_parameter_names[{U}_N_ALL] = {{
{name_lines}
}};
static const char* const {P}_parameter_units[{U}_N_ALL] = {{
{unit_lines}
}};

/* Positions in p of the identified parameters (the columns of the Jacobian), 0-based. */
static const int {P}_identified_index[{U}_N_PARAMS] = {{
  {", ".join(map(str, idx))}
}};

/* Joint limits [q_min, q_max] per joint, row-major ({", ".join(_joint_units(problem))}). */
static const double {P}_joint_limits[{U}_N_Q * 2] = {{
{_c_array(limits, per_line=2)}
}};

/* Nominal full parameter vector (the robot's design values). */
static const double {P}_nominal[{U}_N_ALL] = {{
{_c_array(robot.nominal)}
}};
"""]
    if have:
        out.append(f"""
/* Identified full parameter vector (from optcal identification; non-identified entries nominal). */
static const double {P}_identified[{U}_N_ALL] = {{
{_c_array(p_identified)}
}};
""")
    out.append(f"""
/* The vector the demo uses: {"the identified one" if have else "the nominal one"}. */
#define {P}_p_default {P + ("_identified" if have else "_nominal")}

#endif /* {U}_PARAMETERS_H */
""")
    return "".join(out)


def _demo_c(problem, prefix):
    P, U = prefix, prefix.upper()
    return f"""/*
 * demo.c: evaluate the generated model at one configuration given in degrees.
 *   ./demo --fk q1_deg ... qd_deg         the 4x4 pose, four lines of four numbers
 *   ./demo --predict q1_deg ... qd_deg    the predicted measurement y, one line
 *   ./demo --jacobian q1_deg ... qd_deg   the identification Jacobian, one line per measurement row
 * with the parameter vector {P}_p_default (parameters.h). Numbers are printed with %.17g.
 */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "{P}.h"
#include "parameters.h"

#define DEG (3.14159265358979323846 / 180.0)

typedef int (*eval_t)(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);

static int usage(const char* prog, const char* problem) {{
  fprintf(stderr, "%s: %s\\nusage: %s --fk|--predict|--jacobian q1_deg ... q%d_deg\\n",
          prog, problem, prog, {U}_N_Q);
  return 2;
}}

/* Evaluate f(q, p) into out (n_out reals), with work arrays sized at run time by f_work. */
static int evaluate(eval_t f, int (*f_work)(casadi_int*, casadi_int*, casadi_int*, casadi_int*),
                    const casadi_real* q, casadi_real* out) {{
  casadi_int n_arg, n_res, n_iw, n_w;
  const casadi_real* arg[8];
  casadi_real* res[8];
  casadi_int* iw;
  casadi_real* w;
  int status;
  if (f_work(&n_arg, &n_res, &n_iw, &n_w) || n_arg > 8 || n_res > 8) return 1;
  iw = (casadi_int*) malloc((size_t) (n_iw + 1) * sizeof(casadi_int));
  w = (casadi_real*) malloc((size_t) (n_w + 1) * sizeof(casadi_real));
  if (!iw || !w) {{ free(iw); free(w); return 1; }}
  memset(arg, 0, sizeof arg);
  memset(res, 0, sizeof res);
  arg[0] = q;
  arg[1] = {P}_p_default;
  res[0] = out;
  status = f(arg, res, iw, w, 0);
  free(iw);
  free(w);
  return status;
}}

int main(int argc, char** argv) {{
  casadi_real q[{U}_N_Q];
  casadi_real out[16 + {U}_N_ROWS * {U}_N_PARAMS + {U}_N_Y];
  int i, j;
  if (argc != 2 + {U}_N_Q)
    return usage(argv[0], argc < 2 ? "missing arguments" : "expected a mode and one angle per joint");
  for (i = 0; i < {U}_N_Q; ++i) {{
    char* end;
    double v;
    errno = 0;
    v = strtod(argv[2 + i], &end);
    if (end == argv[2 + i] || *end != '\\0' || errno == ERANGE || !isfinite(v)) {{
      fprintf(stderr, "%s: joint %d: '%s' is not a finite number (degrees)\\n", argv[0], i + 1, argv[2 + i]);
      return 2;
    }}
    q[i] = v * DEG;
  }}
  if (strcmp(argv[1], "--fk") == 0) {{
    if (evaluate({P}_fk, {P}_fk_work, q, out)) return usage(argv[0], "evaluation failed");
    for (i = 0; i < 4; ++i)
      printf("%.17g %.17g %.17g %.17g\\n", out[i], out[i + 4], out[i + 8], out[i + 12]);
  }} else if (strcmp(argv[1], "--predict") == 0) {{
    if (evaluate({P}_predict, {P}_predict_work, q, out)) return usage(argv[0], "evaluation failed");
    for (i = 0; i < {U}_N_Y; ++i) printf(i ? " %.17g" : "%.17g", out[i]);
    printf("\\n");
  }} else if (strcmp(argv[1], "--jacobian") == 0) {{
    if (evaluate({P}_jacobian, {P}_jacobian_work, q, out)) return usage(argv[0], "evaluation failed");
    for (i = 0; i < {U}_N_ROWS; ++i) {{
      for (j = 0; j < {U}_N_PARAMS; ++j) printf(j ? " %.17g" : "%.17g", out[i + j * {U}_N_ROWS]);
      printf("\\n");
    }}
  }} else {{
    return usage(argv[0], "unknown mode (expected --fk, --predict or --jacobian)");
  }}
  return 0;
}}
"""


def _makefile(prefix):
    return f"""# Builds the demo and a shared library from the generated model (make, make lib, make clean).
CC ?= cc
CFLAGS = -std=c99 -O2 -Wall
LDLIBS = -lm

all: demo

demo: demo.c {prefix}.c {prefix}.h parameters.h
\t$(CC) $(CFLAGS) -o $@ demo.c {prefix}.c $(LDLIBS)

lib: lib{prefix}.so

lib{prefix}.so: {prefix}.c {prefix}.h
\t$(CC) $(CFLAGS) -fPIC -shared -o $@ {prefix}.c $(LDLIBS)

clean:
\trm -f demo lib{prefix}.so *.o

.PHONY: all lib clean
"""


def _readme(problem, prefix, dims, p_identified):
    P, U = prefix, prefix.upper()
    src = "the identified vector from --params" if p_identified is not None else "the nominal vector"
    q_example = " ".join(str(10 * (i + 1)) for i in range(dims["d"]))
    return f"""# {P}: generated C model of robot `{problem.robot.name}`

Generated by `optcal codegen` (optcal problem `{problem.name}`, {problem.measurement} measurement,
CasADi {ca.__version__}). Plain C99, no dependencies beyond `libm`, no allocation, no I/O.

| file | contents |
| --- | --- |
| `{P}.c`, `{P}.h` | the functions `{P}_fk`, `{P}_predict`, `{P}_jacobian`, `{P}_residual`, `{P}_gn_terms`, `{P}_gn_solve`; `{P}.h` documents arguments, shapes, units and layout |
| `parameters.h` | dimensions, parameter names and units, `{P}_nominal`, `{P}_identified_index`{", `" + P + "_identified`" if p_identified is not None else ""}, `{P}_p_default` ({src}) |
| `demo.c`, `Makefile` | `make` builds `./demo`; `make lib` builds `lib{P}.so` |

Dimensions: d = {dims['d']} joints, n_all = {dims['n_all']} parameters, m = {dims['m']} identified,
{dims['n_rows']} measurement rows, measurement y of {dims['n_y']} numbers. SI units (m, rad) everywhere
except the demo's command line (degrees). Arrays are dense and column-major.

```sh
make && ./demo --fk {q_example}
./demo --jacobian {q_example}     # {dims['n_rows']} lines of {dims['m']} numbers
```

## Using it in a controller

Add `{P}.c` to the build (or link `lib{P}.so`), include `{P}.h` and `parameters.h`, keep the parameter
vector in your own storage (load the calibrated one at start-up; no regeneration needed) and call:

```c
#include <math.h>
#include <string.h>
#include "{P}.h"
#include "parameters.h"

casadi_real p_cal[{U}_N_ALL];  /* at start-up: memcpy(p_cal, {P}_p_default, sizeof p_cal), or load from flash */

/* End-effector pose for joint positions q (SI): T is 4x4 column-major, position in T[12], T[13], T[14]. */
void pose_of(const casadi_real q[{U}_N_Q], casadi_real T[16]) {{
  const casadi_real* arg[{P}_fk_SZ_ARG] = {{q, p_cal}};
  casadi_real* res[{P}_fk_SZ_RES] = {{T}};
  casadi_int iw[{P}_fk_SZ_IW + 1];
  casadi_real w[{P}_fk_SZ_W + 1];
  {P}_fk(arg, res, iw, w, 0);
}}
```

The `_SZ_*` macros give the sizes of the pointer and work arrays for each function (the `+ 1` avoids
zero-length arrays). All functions are reentrant; use separate work arrays per thread.

## On-board recalibration (Gauss–Newton)

For `n` measured configurations `q[i]` with measurements `y[i]` (position, and for pose the rotation
matrix column-major, exactly as `{P}_predict` returns them), accumulate the normal equations over the
measurements and take steps until they are small:

```c
/* Updates p in place; returns the number of iterations, or -1 when the measurements do not
   determine the parameters (p is then unchanged) or 50 iterations did not converge. */
int recalibrate(int n, casadi_real (*q)[{U}_N_Q], casadi_real (*y)[{U}_N_Y], casadi_real p[{U}_N_ALL]) {{
  static casadi_real JtJ[{U}_N_PARAMS * {U}_N_PARAMS], Jte[{U}_N_PARAMS];
  static casadi_real A[{U}_N_PARAMS * {U}_N_PARAMS], b[{U}_N_PARAMS], e[{U}_N_ROWS];
  casadi_real p_next[{U}_N_ALL], dx[{U}_N_PARAMS], lambda = 0, info, step;
  casadi_int iw[{P}_gn_terms_SZ_IW + {P}_gn_solve_SZ_IW + 1];
  casadi_real w[{P}_gn_terms_SZ_W + {P}_gn_solve_SZ_W + 1];
  int it, i, k;
  for (it = 1; it <= 50; ++it) {{
    memset(JtJ, 0, sizeof JtJ);
    memset(Jte, 0, sizeof Jte);
    for (i = 0; i < n; ++i) {{
      const casadi_real* arg[{P}_gn_terms_SZ_ARG] = {{q[i], y[i], p}};
      casadi_real* res[{P}_gn_terms_SZ_RES] = {{A, b, e}};
      {P}_gn_terms(arg, res, iw, w, 0);
      for (k = 0; k < {U}_N_PARAMS * {U}_N_PARAMS; ++k) JtJ[k] += A[k];
      for (k = 0; k < {U}_N_PARAMS; ++k) Jte[k] += b[k];
    }}
    {{
      const casadi_real* arg[{P}_gn_solve_SZ_ARG] = {{JtJ, Jte, p, &lambda}};
      casadi_real* res[{P}_gn_solve_SZ_RES] = {{p_next, dx, &info}};
      {P}_gn_solve(arg, res, iw, w, 0);
    }}
    if (info > 0) return -1;  /* too few or badly chosen configurations */
    memcpy(p, p_next, sizeof p_next);
    for (step = 0, k = 0; k < {U}_N_PARAMS; ++k) step = fmax(step, fabs(dx[k]));
    if (step < 1e-12) return it;  /* SI: metres and radians */
  }}
  return -1;
}}
```

Start from the nominal vector; a few iterations suffice for the usual small errors. Measure
configurations chosen for calibration (optcal's design): `info > 0` means they do not determine the
identified parameters.

## Notes

- Intermediate values are local variables: each call needs a few kB of stack for the larger
  functions (the Jacobian and `gn_solve`).
- `gcc -std=c99 -Wall -Wextra -pedantic` compiles this package without warnings.
- When `gn_solve` reports `info > 0`, its intermediate values contain inf/NaN (masked in the
  outputs); on a target that traps floating-point exceptions, pass a positive `lambda` (the damped
  matrix is then positive definite).
- The residual's rotation part assumes rotation errors below about 170° (calibration residuals are
  small); the near-180° branch of the logarithm map is not generated.
"""


# --------------------------------------------------------------------------------------------------
# Writing


def _prepare_output(out, force):
    """Validate the output directory before anything is written; return (out, parent)."""
    out = Path(out)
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
        files[f"{prefix}.c"] = _add_void_casts(source)
        guard = f"{prefix.upper()}_H"
        files[f"{prefix}.h"] = (_header_doc(problem, prefix, dims, p_identified is not None)
                                + f"#ifndef {guard}\n#define {guard}\n\n" + header + f"\n#endif /* {guard} */\n")
        files["parameters.h"] = _parameters_h(problem, prefix, p_identified)
        files["demo.c"] = _demo_c(problem, prefix)
        files["Makefile"] = _makefile(prefix)
        files["README.md"] = _readme(problem, prefix, dims, p_identified)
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
