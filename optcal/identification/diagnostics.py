"""The result at the solution (:func:`_finish`: covariance, rank, stationarity, leverages) and its diagnostics
(:func:`_diagnostics`: the σ check with a χ² test, outliers, correlations, weak estimates)."""

from __future__ import annotations

import math

import numpy as np

from .lls import CHUNK_MEASUREMENTS, _chunks, _cost, _factor, _rank, _residuals, _weighted_jacobian
from .result import IdentificationResult


_STATIONARY_STEP = 1e-3
"""A result counts as a stationary point when one more Gauss–Newton step would move it by at most this many
standard errors (the step's Mahalanobis length, :func:`_finish`)."""


_MEDIAN_CHI3 = 1.5381722544550522   # median of a 3-dof χ, √(chi2.ppf(0.5, 3)) (tested)
_CHI2_ALPHA = 1e-3


def _chi2_cdf_sf(x, k):
    """``(P(X ≤ x), P(X > x))`` for X ~ χ²_k (k > 0 real), via the regularised incomplete gamma function.

    Series for ``x/2 < k/2 + 1``, Lentz's continued fraction otherwise (Numerical Recipes §6.2); both
    tails are computed directly, so small tail probabilities keep their relative accuracy. (Written out
    here so that identification does not import scipy.stats, which costs about half a second.)
    """
    a, y = 0.5 * k, 0.5 * x
    if y <= 0:
        return 0.0, 1.0
    log_front = a * math.log(y) - y - math.lgamma(a)
    if y < a + 1:
        term = total = 1.0 / a
        ap = a
        for _ in range(10000):
            ap += 1
            term *= y / ap
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        p = total * math.exp(log_front)
        return p, 1.0 - p
    tiny = 1e-300
    b = y + 1 - a
    c, d = 1 / tiny, 1 / b
    h = d
    for i in range(1, 10000):
        an = -i * (i - a)
        b += 2
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1 / d
        delta = d * c
        h *= delta
        if abs(delta - 1) < 1e-16:
            break
    q = math.exp(log_front) * h
    return 1.0 - q, q


def _diagnostics(res, chi2_factor, outlier_threshold, rho_threshold, share):
    """σ check, outliers, correlations and weak estimates of a finished identification.

    - **σ check.** With correct σ the reduced χ² ``s²`` (weighted RSS / dof, every row weighted by its
      own measurement's σ) is about 1. It is taken
      per block of rows (position rows, rotation rows): ``s²_block`` = the block's weighted RSS / its
      share of the dof, ``Σ (1 − h_ii)`` over its rows with ``h_ii`` the leverages of the weighted fit
      (the shares add up to ``N·rows − m``), and ``sigma_factor[block] = √s²_block`` says by what factor
      the residuals exceed the assumed σ. A warning is given when a factor lies outside ``[1/k, k]`` (``k = chi2_factor``)
      *and* the χ² test rejects the assumed σ at the 0.1 % level (with few degrees of freedom s²
      scatters widely), naming the factor and the σ the residuals suggest (``σ · factor``). Flagged
      outliers are left out of this check. When one block's σ is far off, the relative weighting of
      the blocks is off too and the other block's residuals include misfit: the suggested σ are a
      first estimate, to be checked by a second run.
    - **Outliers.** Per measurement, the norm of its position residual / its own σ_pos (with a
      distance-dependent σ, ``res.sigma_position``) and of its rotation residual / σ_rot; for a correct σ each is a 3-dof χ (slightly less: the fit absorbs part of the
      noise). The σ are first scaled up by the block's robust spread (median of those norms / the
      median of a 3-dof χ) when that exceeds 1, so that a σ which is simply too small is reported once
      by the σ check, not as n outliers. Measurements whose standardised position or rotation size
      exceeds ``outlier_threshold`` are listed (1-based numbers), with a warning suggesting a robust loss.
    - **Correlations** from ``cov``: ``correlation`` (m×m), pairs with ``|ρ| > rho_threshold``.
    - **Weak estimates**: parameters whose standard error exceeds the identified error
      ``|identified − nominal|`` (the estimate's magnitude as an error parameter: the data do not tell
      it from zero).
    """
    names, m = list(res.names), len(res.names)
    out = {"warnings": [], "outliers": [], "sigma_factor": {}, "correlation": np.full((m, m), np.nan),
           "correlated_pairs": [], "weak_estimates": [], "rho_threshold": float(rho_threshold),
           "outlier_threshold": float(outlier_threshold), "chi2_factor": float(chi2_factor)}
    r = res.residuals
    if not np.all(np.isfinite(r)) or not np.all(np.isfinite(res.cov)):
        return out
    n, rows = r.shape
    sigma_p = (np.full(n, float(res.sigma_pos)) if res.sigma_position is None
               else np.asarray(res.sigma_position, dtype=float))   # each measurement's position σ [m]
    ppm = float(res.sigma_pos_ppm or 0.0)
    sigmas = {"position": (sigma_p, "m", "sigma_pos"), "rotation": (np.full(n, float(res.sigma_rot)), "rad", "sigma_rot")}
    blocks = {"position": slice(0, 3)} if rows == 3 else {"position": slice(0, 3), "rotation": slice(3, 6)}
    # outliers
    z = {}
    for block, sl in blocks.items():
        raw = np.linalg.norm(r[:, sl], axis=1) / sigmas[block][0]
        srt = np.sort(raw)   # the median (np.median imports numpy.ma on first use: 40 ms)
        median = 0.5 * float(srt[(n - 1) // 2] + srt[n // 2])
        z[block] = raw / max(1.0, median / _MEDIAN_CHI3)
    flagged = np.flatnonzero(np.any([zb > outlier_threshold for zb in z.values()], axis=0))
    for i in flagged:
        out["outliers"].append({"measurement": int(i) + 1, "position": float(z["position"][i]),
                                "rotation": float(z["rotation"][i]) if "rotation" in z else None})
    if flagged.size:
        worst = sorted(out["outliers"], key=lambda o: -max(o["position"], o["rotation"] or 0.0))
        listed = ", ".join(f"{o['measurement']} (" + ", ".join(f"{b} {o[b]:.3g}" for b in blocks) + ")"
                           for o in worst[:10])
        more = f" and {len(worst) - 10} more" if len(worst) > 10 else ""
        head = (f"{flagged.size} of {n} measurements look like outliers (standardised residual above "
                f"{outlier_threshold:g}): measurement {listed}{more}")
        if res.loss == "linear":
            out["warnings"].append(head + "; with the linear loss they pull the whole fit: check them, or use a "
                                          "robust loss (loss 'huber' or 'soft_l1', CLI --loss huber)")
        else:
            out["warnings"].append(head + f"; the {res.loss} loss down-weights them: check them")
    # σ check, per block, on the measurements not flagged (robust losses: the IRLS-weighted RSS, as in s²)
    sig_rows = np.empty((n, rows))
    sig_rows[:, :3] = sigma_p[:, None]
    sig_rows[:, 3:] = res.sigma_rot
    rw = (r / sig_rows).ravel()
    _, drho = _cost(rw, res.loss, res.f_scale)
    wrss = (drho * rw**2).reshape(n, rows)
    # each block's share of the dof: Σ (1 − h_ii) over its rows (``share``: 1 − h_ii, h the leverages of the
    # IRLS-weighted fit, from :func:`_finish`)
    inlier = np.ones(n, dtype=bool)
    if 0 < flagged.size < n:
        inlier[flagged] = False
    off = []
    for block, sl in blocks.items():
        df = max(float(share[inlier, sl].sum()), 1e-3)
        stat = float(wrss[inlier, sl].sum())
        factor = math.sqrt(stat / df)
        out["sigma_factor"][block] = factor
        _, unit, key = sigmas[block]
        sigma = res.sigma_pos if block == "position" else res.sigma_rot
        if block == "position" and ppm > 0:
            assumed = f"{key} = {sigma:.3g} m + {ppm:.3g} ppm"
            suggested = f"{key} ~ {sigma * factor:.2g} m + {ppm * factor:.2g} ppm"
        else:
            assumed, suggested = f"{key} = {sigma:.3g} {unit}", f"{key} ~ {sigma * factor:.2g} {unit}"
        below, above = _chi2_cdf_sf(stat, df)
        if factor > chi2_factor and above < _CHI2_ALPHA:
            off.append(f"{block} residuals are {factor:.3g}x the assumed {assumed} "
                       f"(they suggest {suggested}, a first estimate: re-run with it)")
        elif factor == 0:   # exact data (simulated without noise): nothing to suggest, and no division by 0
            off.append(f"{block} residuals are zero: the data fit exactly (noise-free data?), far below the "
                       f"assumed {assumed}")
        elif factor < 1 / chi2_factor and below < _CHI2_ALPHA:
            off.append(f"{block} residuals are {factor:.3g}x the assumed {assumed}, "
                       f"{1 / factor:.3g}x smaller (they suggest {suggested}, a first estimate: re-run with it)")
    if off:
        out["warnings"].append(f"the assumed noise levels look off by more than a factor {chi2_factor:g} "
                               f"(reduced chi^2 s^2 = {res.s2:.3g}, dof {res.dof}"
                               + ("; outliers left out of this check" if not inlier.all() else "") + "): "
                               + "; ".join(off)
                               + "; give the instrument's noise levels (sigma_pos / sigma_pos_ppm / sigma_rot, CLI "
                               "--sigma-pos / --sigma-ppm / "
                               "--sigma-rot)")
    # correlations and weak estimates
    std = res.x_std
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = res.cov / np.outer(std, std)
    corr = np.clip(corr, -1.0, 1.0)
    np.fill_diagonal(corr, 1.0)
    out["correlation"] = corr
    pairs = [(abs(corr[i, j]), i, j) for i in range(m) for j in range(i + 1, m) if abs(corr[i, j]) > rho_threshold]
    out["correlated_pairs"] = [{"parameters": [names[i], names[j]], "rho": float(corr[i, j])}
                               for _, i, j in sorted(pairs, key=lambda t: (-t[0], t[1], t[2]))]
    out["weak_estimates"] = [{"parameter": names[k], "error": float(res.x_error[k]), "std": float(std[k])}
                             for k in range(m) if std[k] > abs(res.x_error[k])]
    return out


def _finish(problem, q, pos, rot, p, W, loss, f_scale, method, nit, status, message, sigma_pos, sigma_rot):
    """The result at ``p``: covariance, rank, the stationarity check; and each row's share of the dof.

    Stationarity is judged against the noise: ``decrease = ½ gᵀ (XᵀX)⁺ g`` (g the gradient of the weighted
    cost, X the IRLS-weighted identification matrix) is the cost decrease one more Gauss–Newton step would
    bring, and ``2·decrease`` the squared length of that step in standard errors when the σ are right
    (``s² = 1``). The point counts as stationary when that step is at most :data:`_STATIONARY_STEP`
    standard errors, ``decrease ≤ ½ · _STATIONARY_STEP² · max(s², 1)`` (the standard errors are those of
    the assumed σ when the residuals are smaller, e.g. exact data at the rounding floor, and the larger
    ones of ``s²`` otherwise). IPOPT minimises the sin(angle) form of the rotation residual, whose
    optimum differs from the rotation-vector optimum by a relative O(angle²): ``½ (θ_max²)² ‖r‖²`` is
    allowed on top for pose problems.

    Returns
    -------
    result : IdentificationResult
    share : ndarray (N, rows)
        ``1 − h_ii``, h the leverages of the IRLS-weighted fit (each row's share of the dof).
    """
    model = problem.model
    n, rows, m = q.shape[0], model.n_rows, model.n_params
    names = tuple(model.parameters)
    finite = np.all(np.isfinite(p))
    r = _residuals(model, q, pos, rot, p) if finite else np.full((n, rows), np.nan)
    rw = (r * W).ravel()
    cost, drho = _cost(rw, loss, f_scale) if finite else (math.nan, np.ones(n * rows))
    dof = n * rows - m
    jac, share = None, np.full((n, rows), np.nan)
    if finite and n <= CHUNK_MEASUREMENTS:   # small enough to keep X_w itself (result.jac)
        jac = _weighted_jacobian(model, q, p, W, slice(None))
    try:
        if not finite:
            raise np.linalg.LinAlgError("non-finite parameters")
        sw = np.sqrt(drho)
        R, z = _factor(model, q, p, W, sw, rw * sw)
        _, s, Vt = np.linalg.svd(R)
    except np.linalg.LinAlgError:
        rank, cov_sigma, s2, stationary = 0, np.full((m, m), np.nan), math.nan, False
    else:
        rank = _rank(s, (n * rows, m))
        with np.errstate(divide="ignore"):
            cov_sigma = (Vt.T / np.where(s > 0, s, np.nan) ** 2) @ Vt
        s2 = float(np.sum(drho * rw**2) / dof)
        decrease = 0.5 * float(z @ z)
        allowance = (0.5 * float(np.max(np.abs(r[:, 3:]))) ** 4 * float(np.sum(drho * rw**2))
                     if rows == 6 else 0.0)
        stationary = decrease <= 0.5 * _STATIONARY_STEP**2 * max(s2, 1.0) + allowance
        # leverages h = ‖row of X V S⁻¹‖² over the non-zero singular values
        tol = max(n * rows, m) * np.finfo(float).eps * s[0] * 1e3 if s.size and s[0] > 0 else math.inf
        keep = s > tol
        proj = Vt[keep].T / s[keep]
        for sl in _chunks(n):
            rsl = slice(sl.start * rows, sl.stop * rows)
            X = (jac[rsl] if jac is not None else _weighted_jacobian(model, q, p, W, sl)) * sw[rsl, None]
            share[sl] = (1.0 - np.sum((X @ proj) ** 2, axis=1)).reshape(-1, rows)
    cov = s2 * cov_sigma
    if status >= 0 and not stationary:
        status, message = -2, f"{message}, but the result is not a stationary point of the cost"
    if status >= 0 and rank < m:
        status, message = -2, f"{message}, but the identification matrix is rank deficient ({rank} < {m})"
    success = status >= 0
    x = p[model.param_index]
    x_nom = model.nominal[model.param_index]
    std = np.sqrt(np.diag(cov)) if finite else np.full(m, np.nan)
    res_pos_mm = np.linalg.norm(r[:, :3], axis=1) * 1e3
    res_rot_deg = np.degrees(np.linalg.norm(r[:, 3:], axis=1)) if rows == 6 else None
    return IdentificationResult(
        success=bool(success), status=int(status), message=message, method=method, loss=loss, nit=int(nit),
        problem=problem.name, names=names, all_names=tuple(model.all_names), x=x, p=p,
        parameters=dict(zip(names, x.tolist())), errors=dict(zip(names, (x - x_nom).tolist())),
        std=dict(zip(names, std.tolist())), x_nominal=x_nom, x_error=x - x_nom, x_std=std, cov=cov,
        cov_sigma=cov_sigma, s2=s2, dof=int(dof), cost=cost, residuals=r, residual_position_mm=res_pos_mm,
        residual_rotation_deg=res_rot_deg, rms_position_mm=float(np.sqrt(np.mean(res_pos_mm**2))),
        rms_rotation_deg=float(np.sqrt(np.mean(res_rot_deg**2))) if res_rot_deg is not None else math.nan,
        jac=jac, rank=int(rank), sigma_pos=sigma_pos, sigma_rot=sigma_rot, f_scale=float(f_scale)), share
