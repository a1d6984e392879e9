"""Identification by IPOPT (``method="ipopt"``; see :mod:`optcal.identification`): one measurement's cost,
gradient and Hessian block as compiled SX Functions, summed chunk by chunk by ``ca.Callback`` objects, and
the solver cached per thread."""

from __future__ import annotations

import collections
import threading
import types
import weakref

import casadi as ca
import numpy as np

from .. import _ipopt, _signals
from .._compile import compile_function
from ..rotations import vee
from .lls import CHUNK_MEASUREMENTS


_local = threading.local()
_CACHE_SIZE = 8
_TERMS = weakref.WeakKeyDictionary()   # model -> {(loss, hessian): (cost, cost_grad, hess) Functions}
_TERMS_LOCK = threading.Lock()
def _measurement_terms(model, loss, hessian):
    """One measurement's share of the IPOPT objective, its gradient and its Hessian block.

    Three SX Functions of ``(q[d], y[12 or 3], a, x[m], base[n_all], w[rows], f_scale)``: ``cost``
    (``a · ½ f² Σ ρ(z)``, ``z = (r·w/f)²``, ``r`` the smooth residual of the module docstring),
    ``cost_grad`` (cost and its gradient in ``x``) and ``hess`` (the upper or lower triangle, as this
    CasADi wants it, of the exact Hessian or of the Gauss–Newton matrix
    ``a · Σ ρ'(z) (∂(r·w)/∂x)ᵀ (∂(r·w)/∂x)``). ``y`` is the measured position followed, for pose
    problems, by the measured rotation column-major; ``a`` is 1 for a measurement and 0 for padding; ``w``
    the measurement's row weights (1/σ).
    Compiled through :func:`optcal._compile.compile_function` (cached on disk) when a C compiler is
    present; cached per model, loss and Hessian kind.
    """
    key = (loss, hessian)
    with _TERMS_LOCK:
        per_model = _TERMS.setdefault(model, {})
        if key in per_model:
            return per_model[key]
        triu = _ipopt.nlpsol_convention()["triu"]
        d, rows, m, n_all = model.n_joints, model.n_rows, model.n_params, model.n_all
        q = ca.SX.sym("q", d)
        y = ca.SX.sym("y", 12 if rows == 6 else 3)
        a = ca.SX.sym("a")
        x = ca.SX.sym("x", m)
        base = ca.SX.sym("base", n_all)
        w = ca.SX.sym("w", rows)
        fs = ca.SX.sym("f_scale")
        entries = [base[i] for i in range(n_all)]
        for k, i in enumerate(model.param_index):
            entries[int(i)] = x[k]
        T = model.fk(q, ca.vertcat(*entries))
        r = y[:3] - T[:3, 3]
        if rows == 6:
            A = ca.reshape(y[3:], 3, 3) @ T[:3, :3].T
            r = ca.vertcat(r, vee(A))
        rw = r * w
        z = (rw / fs) ** 2
        if loss == "linear":
            rho, drho = z, ca.SX.ones(rows)
        elif loss == "huber":
            rho = ca.if_else(z <= 1, z, 2 * ca.sqrt(z) - 1)
            drho = ca.if_else(z <= 1, 1, 1 / ca.sqrt(z))
        elif loss == "soft_l1":
            rho, drho = 2 * (ca.sqrt(1 + z) - 1), 1 / ca.sqrt(1 + z)
        else:
            rho, drho = ca.log1p(z), 1 / (1 + z)
        cost = 0.5 * fs**2 * ca.sum1(rho)
        if hessian == "exact":
            H = ca.hessian(cost, x)[0]
        else:
            Jr = ca.jacobian(rw, x)
            H = Jr.T @ (Jr * ca.repmat(drho, 1, m))
        H = ca.densify(a * H)
        H = ca.triu(H) if triu else ca.tril(H)
        ins, names = [q, y, a, x, base, w, fs], ["q", "y", "a", "x", "base", "w", "f_scale"]
        tag = f"{loss}_{'gn' if hessian == 'gauss-newton' else 'exact'}"
        funcs = (ca.Function(f"optcal_ident_cost_{loss}", ins, [a * cost], names, ["cost"]),
                 ca.Function(f"optcal_ident_grad_{loss}", ins, [a * cost, a * ca.gradient(cost, x)], names,
                             ["cost", "grad"]),
                 ca.Function(f"optcal_ident_hess_{tag}", ins, [H], names, ["hess"]))
        funcs = tuple(compile_function(f) for f in funcs)
        per_model[key] = funcs
        return funcs


_BLOCK = 64


def _padded_size(n):
    """Measurements are mapped in blocks of ``_BLOCK``; sizes within one block share a mapped Function."""
    return n if n <= _BLOCK else -(-n // _BLOCK) * _BLOCK


def _mapped_sum(f, n):
    """``f`` evaluated for n measurements (inputs q, y, a, w mapped; the rest shared), outputs summed.

    Two levels (blocks of ``_BLOCK`` measurements, then the blocks), because a one-level map's
    construction time and sparsity patterns grow faster than n.
    """
    shared, outs = [3, 4, 6], list(range(f.n_out()))   # x, base, f_scale; q, y, a and w per measurement
    if n <= _BLOCK:
        return f.map(f"{f.name()}_map{n}", "serial", n, shared, outs)
    inner = f.map(f"{f.name()}_map{_BLOCK}", "serial", _BLOCK, shared, outs)
    return inner.map(f"{f.name()}_map{n}", "serial", n // _BLOCK, shared, outs)


_IPOPT_CHUNK = _padded_size(CHUNK_MEASUREMENTS)
"""Measurements per evaluation of the mapped per-measurement Functions (a multiple of ``_BLOCK``): the
IPOPT objective, its gradient and its Hessian are summed chunk by chunk (:class:`_ChunkedSum`), so their
work memory does not grow with the number of measurements."""


class _Data:
    """The measurements one IPOPT solve sums over (set by :func:`_solve_ipopt`, read by :class:`_ChunkedSum`).

    The arrays are the caller's (no copy); each chunk's inputs ``(Q, Y, a, W)`` of the mapped Functions
    (measurements as columns, padded to :func:`_padded_size` with the chunk's first measurement, ``a = 0``)
    are made when the chunk is evaluated (once, when there is only one chunk).
    """

    def __init__(self, q, pos, rot, W, base, f_scale):
        self.q, self.pos, self.rot, self.W = q, pos, rot, W
        self.base, self.f_scale = ca.DM(base), ca.DM(float(f_scale))
        n = q.shape[0]
        self.slices = [slice(a, min(n, a + _IPOPT_CHUNK)) for a in range(0, n, _IPOPT_CHUNK)]
        self._only = self._chunk(self.slices[0]) if len(self.slices) == 1 else None   # made once

    def chunk(self, sl):
        """``(n_pad, [Q, Y, a, W])`` (DM) for the measurements ``sl``."""
        return self._only if self._only is not None else self._chunk(sl)

    def _chunk(self, sl):
        k = sl.stop - sl.start
        n_pad = _padded_size(k)
        idx = np.r_[np.arange(sl.start, sl.stop), np.full(n_pad - k, sl.start)]
        Y = self.pos[idx].T
        if self.rot is not None:
            Y = np.vstack([Y, self.rot[idx].transpose(0, 2, 1).reshape(n_pad, 9).T])
        active = np.r_[np.ones(k), np.zeros(n_pad - k)][None, :]
        return n_pad, [ca.DM(a) for a in (self.q[idx].T, Y, active, self.W[idx].T)]


class _ChunkedSum(ca.Callback):
    """``x ↦ Σ_measurements f(q, y, a, x, base, w, f_scale)`` for one of :func:`_measurement_terms`'
    Functions ``f``: the mapped sum (:func:`_mapped_sum`) evaluated on one chunk of :data:`_IPOPT_CHUNK`
    measurements after the other and the chunks' outputs added. The measurements are ``holder.data``
    (a :class:`_Data`, set for the duration of a solve); a problem of at most one chunk is one evaluation
    of the same mapped Function the whole problem would use. Runs Python inside CasADi, so it is only
    evaluated with the signals deferred (an interrupt raised in it would come back as a RuntimeError);
    once one is held back (``holder.iterations.caught``, the solver's iteration callback's list), it
    returns NaN without evaluating the other chunks, so an interrupt ends IPOPT within one chunk, not one
    iteration (seconds at 10⁶ measurements), and is then raised by the deferral.
    """

    def __init__(self, name, f, holder):
        ca.Callback.__init__(self)
        self.f, self.holder, self.mapped = f, holder, collections.OrderedDict()
        self.construct(name, {})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return self.f.n_out()

    def get_name_in(self, i):
        return "x"

    def get_name_out(self, i):
        return self.f.name_out(i)

    def get_sparsity_in(self, i):
        return self.f.sparsity_in(3)

    def get_sparsity_out(self, i):
        return self.f.sparsity_out(i)

    def _map(self, n_pad):
        g = self.mapped.get(n_pad)
        if g is None:
            g = self.mapped[n_pad] = _mapped_sum(self.f, n_pad)
            while len(self.mapped) > 4:
                self.mapped.popitem(last=False)
        return g

    def eval(self, arg):
        data, x = self.holder.data, arg[0]
        total = None
        for sl in data.slices:
            if self.holder.iterations.caught:   # a signal is held back (optcal._ipopt.Solver.solve): stop now
                return [ca.DM(self.f.sparsity_out(i), np.nan) for i in range(self.f.n_out())]
            n_pad, (Q, Y, A, W) = data.chunk(sl)
            out = self._map(n_pad).call([Q, Y, A, x, data.base, W, data.f_scale])
            total = out if total is None else [t + o for t, o in zip(total, out)]
        return total


def _ipopt_solver(model, n_pad, loss, max_iter, hessian, options=None):
    """An IPOPT solver (:class:`optcal._ipopt.Solver`) for the identification, cached per thread (nlpsol
    objects are not thread-safe) and per nlpsol ``options`` (the tolerances, the user's); the same solver
    serves every number of measurements (``n_pad`` is accepted for the callers' sake and not used).

    The objective is one measurement's cost summed over the measurements by a :class:`_ChunkedSum`
    (the per-measurement Function mapped over a chunk, with the sums taken inside the map), so the
    expression graph has a fixed small size and the work memory a fixed bound whatever their number is;
    the gradient and the Hessian of the Lagrangian (exact, or Gauss–Newton) are given to IPOPT as
    such sums too. The measurements are not in the nlpsol's parameter vector: :func:`_solve_ipopt` sets
    them on ``solver.data`` (``.data``, a :class:`_Data`) for the solve. IPOPT's variables are the
    parameters in standard errors: ``x = x_0 + T u`` with ``T`` whitening the cost's Hessian at ``x_0``
    (:func:`_whitening`; Gauss–Newton: ``J_w T`` has orthonormal columns), and the objective is the cost
    itself, ``½ Σ (weighted residual)²`` (robust: ``½ f² Σ ρ``), so its gradient in ``u`` is the
    Gauss–Newton step in standard errors (:func:`_solve_ipopt`). Parameter vector: ``x_0, vec(T)``.
    """
    cache = getattr(_local, "solvers", None)
    if cache is None:
        cache = _local.solvers = collections.OrderedDict()
    key = (id(model), loss, int(max_iter), hessian, tuple(sorted((options or {}).items())))
    entry = cache.get(key)
    if entry is not None and entry[0] is model:
        cache.move_to_end(key)
        return entry[1]
    conv = _ipopt.nlpsol_convention()
    # the solve's measurements (a _Data) go to holder.data; holder.iterations: the solver's iteration callback
    holder = types.SimpleNamespace(data=None, iterations=types.SimpleNamespace(caught=()))
    sums = tuple(_ChunkedSum(f"optcal_ident_sum{i}_{loss}", f, holder)
                 for i, f in enumerate(_measurement_terms(model, loss, hessian)))
    m = model.n_params
    u = ca.MX.sym("u", m)
    par = ca.MX.sym("p", m + m * m)
    x0, T = par[:m], ca.reshape(par[m:], m, m)
    x = x0 + T @ u
    f = sums[0](x)
    c, g = sums[1](x)
    grad_f = ca.Function("nlp_grad_f", [u, par], [c, T.T @ g] if conv["grad_f_with_f"] else [T.T @ g],
                         ["x", "p"], ["f", "grad_f_x"] if conv["grad_f_with_f"] else ["grad_f_x"])
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", 0)
    H = sums[2](x)   # one triangle of the Hessian in x
    H = H + H.T - ca.diag(ca.diag(H))
    Hu = T.T @ H @ T
    Hu = ca.triu(Hu) if conv["triu"] else ca.tril(Hu)
    hess_lag = ca.Function("nlp_hess_l", [u, par, lam_f, lam_g], [lam_f * Hu],
                           ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
    # The derivatives come from the Functions above; CasADi must not differentiate the (compiled) cost.
    opts = {"ipopt.max_iter": int(max_iter), "ipopt.nlp_scaling_method": "none",
            "grad_f": grad_f, "hess_lag": hess_lag, "no_nlp_grad": True, "calc_lam_p": False,
            "calc_lam_x": False, "calc_f": False, "calc_g": False,
            "show_eval_warnings": False}   # a NaN (an interrupt, or bad data) is IPOPT's status, not a raw line
    solver = _ipopt.Solver("optcal_identify", {"x": u, "p": par, "f": f}, opts, options)
    solver.data, solver.sums = holder, sums   # the callbacks live as long as the solver
    holder.iterations = solver.callback      # its .caught: the signals held back during a solve
    cache[key] = (model, solver)
    while len(cache) > _CACHE_SIZE:
        cache.popitem(last=False)
    return solver


def _whitening(H):
    """``S`` (m, m) with ``Sᵀ H S = I`` for a symmetric positive semi-definite ``H``: with ``x = x_0 + S v`` the
    Hessian ``H`` in x becomes the identity in v. From the eigen-decomposition of the diagonally scaled H;
    eigenvalues below 1e-14 of the largest are raised to it (the Newton step stays exact: IPOPT is given
    the Hessian in the new variables, only the meaning of its tolerance degrades)."""
    H = 0.5 * (H + H.T)
    s = np.sqrt(np.maximum(np.abs(np.diag(H)), 1e-300))
    w, V = np.linalg.eigh(H / np.outer(s, s))
    w = np.maximum(w, 1e-14 * max(float(w[-1]), 1e-300))
    return (V / np.sqrt(w)) / s[:, None]


_IPOPT_TOL = 1e-5         # IPOPT's tol: the Gauss–Newton step left at Solve_Succeeded, in standard errors
_IPOPT_ACCEPTABLE = 1e-3  # IPOPT's acceptable_tol: ... at Solved_To_Acceptable_Level (status 1)


def _solve_ipopt(model, q, pos, rot, p_start, W, loss, f_scale, max_iter, hessian, options=None):
    """IPOPT from ``p_start``: ``(p, nit, status, message)``.

    IPOPT's variables are the parameters in standard errors, ``x = x_0 + T u`` with ``Tᵀ H T = I`` for the
    Hessian H of the cost (Gauss–Newton: ``Σ ρ' J_wᵀJ_w``, the inverse covariance for the assumed σ), and
    its objective is the cost, so the gradient ``g`` in u is the Gauss–Newton step to the optimum, in
    standard errors along the principal directions of the covariance. IPOPT stops when ``‖g‖_∞ ≤ tol``:
    ``tol = 1e-5`` (:data:`_IPOPT_TOL`) leaves no direction more than 1e-5 standard errors from the optimum
    (status 0), whatever the noise level, the number of measurements, the parameters' units or the size
    of the cost (exact data included); ``acceptable_tol = 1e-3`` for 3 iterations is status 1. Smaller
    tolerances are not reliably reachable: the cost's rounding noise (``√(N·rows)`` weighted residuals each
    off by about ``1e-14 m / σ``) hides the decrease of steps below about 1e-3 standard errors from IPOPT's
    line search, so the last verifiable step must land within tol, and one Gauss–Newton step contracts the
    error by a factor that grows with σ_rot and the nonlinearity (1e-5 .. 1e-4 for the paper's noise).
    T is found from H at the start; H changes on the way to the optimum (much, for badly conditioned
    problems), so when IPOPT stops short of ``tol`` it is run once more from where it ended, with T found
    there: its first convergence test is then the Gauss–Newton step at that point. ``options``: the user's
    IPOPT options (checked), over these defaults.
    """
    n = q.shape[0]
    m = model.n_params
    n_pad = _padded_size(n)
    options = {"ipopt.tol": _IPOPT_TOL, "ipopt.acceptable_tol": _IPOPT_ACCEPTABLE,
               "ipopt.acceptable_iter": 3, **(options or {})}
    solver = _ipopt_solver(model, n_pad, loss, max_iter, hessian, options)
    hess = solver.function.get_function("nlp_hess_l")

    def par(x0, T):
        return np.concatenate([x0, T.ravel(order="F")])

    def whitened(x0, T):   # T' with T'ᵀ H(x0) T' = I, from the Hessian in the current variables
        caught = solver.callback.caught = []   # as in Solver.solve: the Callbacks stop when a signal came
        try:
            with _signals.deferred(pending=caught):
                Hu = np.array(hess(np.zeros(m), par(x0, T), 1.0, np.zeros(0)))
        finally:
            solver.callback.caught = ()
        Hu = Hu + Hu.T - np.diag(np.diag(Hu))
        return T @ _whitening(Hu)

    solver.data.data = _Data(q, pos, rot, W, p_start, f_scale)
    try:
        return _ipopt_runs(model, solver, whitened, par, p_start, max_iter)
    finally:
        solver.data.data = None   # the solver is cached: do not keep the measurements alive


def _ipopt_runs(model, solver, whitened, par, p_start, max_iter):
    """:func:`_solve_ipopt`'s one or two IPOPT runs: ``(p, nit, status, message)``."""
    m = model.n_params
    x0 = p_start[model.param_index]
    T = whitened(x0, np.eye(m))
    nit, runs = 0, 0
    while True:
        sol, stats = solver.solve(x0=np.zeros(m), p=par(x0, T))
        x1 = x0 + T @ np.asarray(sol["x"]).ravel()
        ret = str(stats.get("return_status", "unknown"))
        nit += int(stats.get("iter_count", 0))
        status = _ipopt.status_code(ret)
        runs += 1
        if status in (0, -1) or runs == 2 or not np.all(np.isfinite(x1)) or nit >= max_iter:
            break
        x0, T = x1, whitened(x1, T)
    p = p_start.copy()
    p[model.param_index] = x1
    if status == 0:
        message = f"converged: IPOPT {ret}"
    elif status == -1:
        message = f"IPOPT {ret} ({max_iter})"
    else:
        message = f"IPOPT {ret}"
    return p, nit, status, message
