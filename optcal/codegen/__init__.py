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

from .package import FUNCTIONS, MANIFEST, GeneratedLibrary, check_prefix, compile_codegen, generate_c, read_parameters_json

__all__ = ["generate_c", "compile_codegen", "read_parameters_json", "check_prefix", "GeneratedLibrary",
           "FUNCTIONS", "MANIFEST"]
