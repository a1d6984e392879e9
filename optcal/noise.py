"""Measurement noise presets and levels (re-exported by :mod:`optcal.measurements`).

σ of the instrument: ``sigma_pos`` [m] (+ ``sigma_pos_ppm`` [ppm] of the measured point's distance from
the tracker frame's origin), ``sigma_rot`` [rad], ``sigma_enc`` [rad] (see :mod:`optcal.measurements`).
Used by simulation, identification's weights and the design's σ weighting.
"""

from __future__ import annotations

import math

import numpy as np

from . import _checks
from .errors import OptcalError

__all__ = ["NOISE_PRESETS", "MIN_NOISE", "MAX_PPM", "noise_levels", "noise_ppm", "position_sigma"]


NOISE_PRESETS = {
    "paper": {"sigma_pos": 1e-6, "sigma_pos_ppm": 0.0, "sigma_rot": 1e-3, "sigma_enc": 1e-8},
    "paper-variance": {"sigma_pos": math.sqrt(1e-3) * 1e-3, "sigma_pos_ppm": 0.0, "sigma_rot": math.sqrt(1e-3),
                       "sigma_enc": 1e-4},
    "tracker": {"sigma_pos": 2e-5, "sigma_pos_ppm": 5.0, "sigma_rot": 0.01 * math.pi / 180, "sigma_enc": 5e-6},
    "none": {"sigma_pos": 0.0, "sigma_pos_ppm": 0.0, "sigma_rot": 0.0, "sigma_enc": 0.0},
}
"""Noise standard deviations: ``sigma_pos`` [m] (+ ``sigma_pos_ppm`` [ppm] of the measured point's distance
from the tracker frame's origin), ``sigma_rot`` [rad], ``sigma_enc`` [rad] (module docstring)."""


MAX_PPM = (1e4, "a distance-dependent noise above 10 000 ppm (1 cm per metre) is no laser tracker's")
"""Largest ``sigma_pos_ppm`` [ppm] and why."""


MIN_NOISE = 1e-12
"""Smallest positive noise standard deviation (:func:`noise_levels`) [m or rad]; 0 means no noise."""


def noise_levels(noise="paper", sigma_pos=None, sigma_rot=None, sigma_enc=None):
    """Standard deviations ``(sigma_pos [m], sigma_rot [rad], sigma_enc [rad])`` from a preset and overrides."""
    noise = _checks.choice(noise, tuple(NOISE_PRESETS), "noise preset")   # case-insensitive, like every name
    levels = dict(NOISE_PRESETS[noise])
    for key, value in (("sigma_pos", sigma_pos), ("sigma_rot", sigma_rot), ("sigma_enc", sigma_enc)):
        if value is not None:
            value = _checks.finite(value, key)   # a real number: "1e-5" is refused
            if not value >= 0:
                raise OptcalError(f"{key} must be finite and non-negative, got {value}")
            if 0 < value < MIN_NOISE:
                raise OptcalError(f"{key} = {value:g} is below {MIN_NOISE:g} (no instrument is that precise, and the "
                                  "weights 1/sigma would overflow); use 0 for no noise")
            levels[key] = value
    return levels["sigma_pos"], levels["sigma_rot"], levels["sigma_enc"]


def noise_ppm(noise="paper", sigma_pos_ppm=None):
    """The distance-dependent part of the position noise [ppm]: the preset's ``sigma_pos_ppm`` unless given.

    Parameters
    ----------
    noise : str
        A preset of :data:`NOISE_PRESETS`.
    sigma_pos_ppm : float, optional
        Override [ppm, 1e-6 m per m of distance]; non-negative, at most :data:`MAX_PPM`.

    Returns
    -------
    float
    """
    noise = _checks.choice(noise, tuple(NOISE_PRESETS), "noise preset")
    if sigma_pos_ppm is None:
        return float(NOISE_PRESETS[noise]["sigma_pos_ppm"])
    value = _checks.non_negative(sigma_pos_ppm, "sigma_pos_ppm")
    if value > MAX_PPM[0]:
        raise OptcalError(f"sigma_pos_ppm = {value:g} is too large ({MAX_PPM[1]})")
    return value


def position_sigma(sigma_pos, sigma_pos_ppm, points):
    """Per-point position standard deviation ``sigma_pos + sigma_pos_ppm · 10⁻⁶ · ‖point‖`` [m].

    Parameters
    ----------
    sigma_pos : float
        Distance-independent part [m].
    sigma_pos_ppm : float
        Distance-dependent part [ppm = 1e-6 m per m].
    points : array-like, shape (n, 3)
        The measured points in the measurement frame [m] (their norm: the distance from the tracker
        frame's origin).

    Returns
    -------
    ndarray, shape (n,)
    """
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    if not sigma_pos_ppm:   # no distance term: σ is constant even where a norm would overflow
        return np.full(points.shape[0], float(sigma_pos))
    with np.errstate(over="ignore"):
        return float(sigma_pos) + float(sigma_pos_ppm) * 1e-6 * np.linalg.norm(points, axis=1)
