"""One Monte-Carlo run of the study (:mod:`optcal.simulation`) and a chunk of runs, the task sent to an executor.

:func:`_run_chunk` is what a worker process runs: process pools pickle it by its qualified name, so it stays a
module-level function of this module, which imports neither the study nor the engine.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .errors import OptcalError, SolverError
from .identification import identify
from .measurements import parameter_errors, simulate_measurements


_METRICS = ("delta_mean", "delta_var", "p_mean", "p_var")


def _portable(problem):
    """A copy of the problem without its cached CasADi model (so it pickles)."""
    return dataclasses.replace(problem)


_WORKER_PROBLEMS = {}


def _local_problem(problem):
    """One problem object (so one compiled model) and candidate pool per distinct problem and process."""
    cached = _WORKER_PROBLEMS.get(problem)
    if cached is None:
        if len(_WORKER_PROBLEMS) >= 4:
            _WORKER_PROBLEMS.clear()
        cached = _WORKER_PROBLEMS[problem] = (problem, [None])
    return cached


def _one_run(problem, pool_box, settings, q_valid, design, size, seed, keep):
    g = np.random.default_rng(seed)
    delta = parameter_errors(problem, angle=settings.angle_error, length=settings.length_error,
                             distribution=settings.error_distribution, rng=g)
    model = problem.model
    p_true = model.nominal + delta
    if design is None:
        if pool_box[0] is None:
            pool_box[0] = problem.candidates()
        pool = pool_box[0]
        design = pool[np.sort(g.choice(len(pool), size, replace=False))]
    meas = simulate_measurements(problem, design, p_true, sigma_pos=settings.sigma_pos,
                                 sigma_rot=settings.sigma_rot, sigma_enc=settings.sigma_enc,
                                 sigma_pos_ppm=settings.sigma_pos_ppm, rng=g)
    out = {"success": False, "nit": 0, **{k: math.nan for k in _METRICS}}
    try:
        res = identify(problem, design, meas, method=settings.method, sigma_pos=settings.weight_pos,
                       sigma_rot=settings.weight_rot, sigma_pos_ppm=settings.weight_pos_ppm, check_limits=False)
    except (OptcalError, SolverError):
        return out
    out["nit"] = res.nit
    if not res.success:
        return out
    idx = problem.param_index
    P = np.abs(res.x - p_true[idx]) / np.abs(delta[idx]) * 100.0
    pos_id = model.fk_batch(q_valid, res.p)[:, :3, 3]
    pos_true = model.fk_batch(q_valid, p_true)[:, :3, 3]
    dD = np.linalg.norm(pos_id - pos_true, axis=1) * 1e3
    out.update(success=True, delta_mean=float(dD.mean()), delta_var=float(dD.var()), p_mean=float(P.mean()),
               p_var=float(P.var()))
    if keep:
        out["typical_delta"] = dD
        out["typical_p"] = P
    return out


def _run_chunk(problem, settings, q_valid, design, size, seeds, first):
    problem, pool_box = _local_problem(problem)
    return [_one_run(problem, pool_box, settings, q_valid, design, size, s, keep=(first and k == 0))
            for k, s in enumerate(seeds)]
