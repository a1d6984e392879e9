"""The conventions every module shares: units, joint conventions and their parameters, measurement models.

Everything inside optcal is SI (metres, radians); ``deg`` converts degrees at the edges. This module imports
nothing of optcal's, so the problem declaration (:mod:`optcal.problem`) and the kinematic model
(:mod:`optcal.kinematics`) both build on it without importing each other.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["deg", "CONVENTIONS", "MEASUREMENTS", "JOINT_PARAMS", "TABLE_PARAMS", "FRAME_PARAMS", "UNITS", "LOSSES",
           "IDENTIFICATION_METHODS", "HESSIANS"]

deg = math.pi / 180.0
"""One degree in radians."""

CONVENTIONS = ("mdh", "dh", "urdf")
"""Per-joint conventions: ``mdh`` (modified DH / Hayati, paper eq. 31), ``dh`` (standard DH with Hayati's
β) and ``urdf`` (a constant origin and an axis, as in a URDF file, with a six-parameter perturbation)."""

MEASUREMENTS = {"pose": 6, "position": 3}
"""Measurement models and their rows per configuration: ``pose`` = position [m] and the small-rotation
vector [rad]; ``position`` = position [m] only (a laser tracker with one reflector)."""

JOINT_PARAMS = {"mdh": ("alpha", "a", "theta", "d", "beta"), "dh": ("theta", "d", "a", "alpha", "beta"),
                "urdf": ("x", "y", "z", "rx", "ry", "rz")}
"""Each convention's per-joint kinematic parameters, in model order (names get the joint number: ``a2``)."""

TABLE_PARAMS = ("alpha", "a", "theta", "d", "beta")
"""The DH/MDH table parameters (as opposed to the perturbations of ``urdf`` joints and frames)."""

FRAME_PARAMS = ("x", "y", "z", "rx", "ry", "rz")
"""Base and tool frame parameters (``base_x`` …): a translation and ``rotx·roty·rotz`` about a constant origin."""

UNITS = {"alpha": "rad", "a": "m", "theta": "rad", "d": "m", "beta": "rad",
         "x": "m", "y": "m", "z": "m", "rx": "rad", "ry": "rad", "rz": "rad"}
"""The unit of every parameter kind."""

LOSSES = ("linear", "huber", "soft_l1", "cauchy")
"""Robust losses of the identification, as in ``scipy.optimize.least_squares``."""

IDENTIFICATION_METHODS = ("lls", "ipopt")
"""Identification solvers: the paper's iterated linearised least squares, IPOPT nonlinear least squares."""

HESSIANS = ("gauss-newton", "exact")
"""Hessians of the IPOPT identification: Gauss–Newton JᵀJ, or exact second derivatives."""


def wrap_differences(D, revolute):
    """Joint-space differences ``D`` (..., d) with each revolute joint's (``revolute``: bool (d,)) taken
    modulo a turn, into [-π, π]: the distance between two poses, not two angle readings [rad, m]."""
    D = np.array(D, dtype=float)
    r = np.asarray(revolute, dtype=bool)
    if r.any():
        D[..., r] -= (2.0 * math.pi) * np.round(D[..., r] / (2.0 * math.pi))
    return D
