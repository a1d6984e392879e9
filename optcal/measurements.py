"""Measurement files, true-parameter files and simulated measurements.

Measurement CSV (``optcal identify --measurements``, written by ``optcal measure``)
----------------------------------------------------------------------------------
A header row, then one measured configuration per row::

    q1_deg,q2_deg,...,qd_deg,x,y,z[,qw,qx,qy,qz]

- ``q1_deg … qd_deg``: the joint angles read from the encoders [degrees] (a prismatic joint's column is
  ``qj_m``, in metres: :func:`optcal.io.joint_columns`);
- ``x, y, z``: the measured end-effector position in the base frame [m];
- ``qw, qx, qy, qz``: for ``pose`` problems, the measured orientation as a unit quaternion, scalar
  first (``R = quaternion_to_matrix([qw, qx, qy, qz])``, Hamilton convention, the rotation from the
  end-effector frame to the base frame; ``q`` and ``−q`` are the same rotation). A norm differing
  from 1 by more than 1e-6 is refused; within that tolerance the quaternion is normalised.

Columns are matched by name (any order); a missing column, an unknown column, an empty, non-numeric or
non-finite cell is an error naming the line and column. The file is UTF-8 text (a byte-order mark is
accepted; :func:`optcal.io.read_text`). Position problems ignore quaternion columns if
present. Joint angles outside the problem's joint limits are an error (``allow_outside_limits=True``,
CLI ``--allow-outside-limits``, turns that into a warning).

True-parameter JSON (``optcal measure --truth``)
------------------------------------------------
``{"parameters": {name: value, ...}}`` in SI, names from ``robot.parameter_names``; parameters not
listed keep their nominal values. A ``params.json`` written by ``optcal identify`` is a valid truth
file. Undeclared parameters may be given too, but identification cannot absorb their errors (a model
error on purpose).

Simulated measurements
----------------------
For a configuration ``q`` (what the encoder reports) the robot actually stands at ``q + ε_enc``,
``ε_enc ~ N(0, σ_enc²)`` per joint; the instrument then reports ``p + ε_pos``, ``ε_pos ~ N(0, σ_p² I₃)``,
and ``R_meas = exp([ε_rot]×) R``, ``ε_rot ~ N(0, σ_rot² I₃)`` (a small rotation in the base frame, the
same convention as the identification residual).

Distance-dependent position noise: a laser tracker's position standard deviation grows with the
distance to the reflector, ``σ_p = sigma_pos + sigma_pos_ppm · 10⁻⁶ · ‖p‖`` (:func:`position_sigma`),
per coordinate, with ``p`` the measured point in the measurement frame: the point's distance from the
origin of the problem's tracker frame (the frame the base frame is given in), i.e. the
tracker-to-reflector distance when the tracker frame's origin is the tracker. A problem without a base
frame measures in the robot base frame, so there the distance is from the robot base origin. The
simulation uses the true point's distance, identification (:func:`optcal.identify`) the measured one;
they differ by less than a millimetre, a relative 10⁻³ change of the ppm term's 10⁻⁶.

Noise presets (the paper's "N(0, 10⁻³), unit mm for the length values and rad for the angle values"
and encoder noise "N(0, 10⁻⁸) rad" do not say whether 10⁻³ is a variance or a standard deviation):

- ``paper`` (the default reading): the second argument is the standard deviation:
  ``sigma_pos = 1e-3 mm = 1e-6 m``, ``sigma_rot = 1e-3 rad``, ``sigma_enc = 1e-8 rad``. This matches
  the paper's Constraint C (a laser tracker accurate to 1e-6 m) and the size of its δ_D results.
- ``paper-variance``: the second argument is the variance: ``sigma_pos = √1e-3 mm ≈ 3.16e-5 m``,
  ``sigma_rot = √1e-3 rad ≈ 0.0316 rad``, ``sigma_enc = √1e-8 = 1e-4 rad``.
- ``tracker``: a laser tracker measuring one reflector, ``sigma_pos = 0.02 mm + 5 ppm`` of the
  tracker-to-reflector distance (the order of a current tracker's specified accuracy, taken as a
  standard deviation per coordinate: 30 µm at 2 m),
  ``sigma_rot = 0.01° ≈ 1.75e-4 rad`` (the orientation of a six-degree-of-freedom tracker probe, used by
  pose problems only) and ``sigma_enc = 5e-6 rad`` (about one count of a 20-bit joint encoder,
  ``2π/2²⁰ ≈ 6e-6 rad``; 4.5 µm at 0.9 m from the axis).
- ``none``: no noise.

Every preset has ``sigma_pos_ppm`` (0 except ``tracker``); :func:`noise_ppm` reads it.

Parameter errors (the paper's 4-DOF study: 0.1° on angles, 0.01 m on lengths), see
:func:`parameter_errors`: ``sign`` (default) gives each declared parameter exactly that magnitude with
a random sign (so P_Ω's denominator never vanishes); ``normal`` draws N(0, magnitude²).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from pathlib import Path

import numpy as np

from . import _checks
from .errors import OptcalError
from .io import (_joints_from_columns, _joints_to_columns, _unit_hints, atomic_write, joint_columns, read_csv_table,
                 read_parameter_file, write_json)
from .problem import Problem, deg
from .rotations import expmap, matrix_to_quaternion, quaternion_to_matrix

__all__ = ["Measurements", "NOISE_PRESETS", "MIN_NOISE", "MAX_NOISE", "MAX_ERRORS", "MAX_PPM", "noise_levels",
           "noise_ppm", "position_sigma", "parameter_errors",
           "true_parameters", "read_truth", "write_truth", "truth_dict", "read_measurements", "write_measurements",
           "simulate_measurements"]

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

PAPER_ERRORS = {"angle": 0.1 * deg, "length": 0.01}
"""The paper's parameter error sizes for the 4-DOF study (Section 5.3)."""

MIN_NOISE = 1e-12
"""Smallest positive noise standard deviation (:func:`noise_levels`) [m or rad]; 0 means no noise."""

MAX_NOISE = {
    "sigma_pos": (1.0, "simulated position noise above 1 m swamps any robot's dimensions"),
    "sigma_rot": (math.pi, "a rotation noise above pi rad is no longer small: rotations wrap around"),
    "sigma_enc": (math.pi, "an encoder noise above pi rad is no longer small: joint angles wrap around"),
}
"""Largest simulated noise standard deviations (:func:`simulate_measurements`) [m, rad, rad] and why."""

MAX_ERRORS = {
    "angle": (math.pi / 2, "a calibration error is a small deviation from the nominal: at most 90 degrees"),
    "length": (1.0, "a calibration error is a small deviation from the nominal: at most 1 m"),
}
"""Largest simulated parameter error sizes (:func:`parameter_errors`) [rad, m] and why."""

QUAT_TOL = 1e-6
_POSE_LIMIT = 1e100  # |pose entry| [m] above which a simulated pose is refused (as the nominal Jacobian check)
_QUAT = ("qw", "qx", "qy", "qz")
_POS = ("x", "y", "z")


@dataclasses.dataclass(frozen=True)
class Measurements:
    """Measured configurations and poses.

    Attributes
    ----------
    q : ndarray, shape (n, d)
        Joint configurations as read from the encoders [rad].
    position : ndarray, shape (n, 3)
        Measured end-effector positions [m].
    rotation : ndarray, shape (n, 3, 3) or None
        Measured orientations (``pose`` problems).
    """

    q: np.ndarray
    position: np.ndarray
    rotation: np.ndarray | None = None

    def __len__(self):
        return int(self.q.shape[0])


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


def parameter_errors(problem: Problem, *, angle=PAPER_ERRORS["angle"], length=PAPER_ERRORS["length"],
                     distribution="sign", rng=None):
    """Errors of the declared parameters, as a full-length vector (zeros elsewhere), SI.

    Parameters
    ----------
    problem : Problem
    angle : float
        Error size of angular parameters [rad] (default 0.1°).
    length : float
        Error size of length parameters [m] (default 0.01 m).
    distribution : {"sign", "normal"}
        ``sign``: exactly ± the size, random sign; ``normal``: N(0, size²).
    rng : int, Generator or None

    Returns
    -------
    ndarray, shape (n_all,)
    """
    if distribution not in ("sign", "normal"):
        raise OptcalError(f"unknown error distribution {distribution!r}; expected 'sign' or 'normal'")
    for key, v in (("angle", angle), ("length", length)):
        if isinstance(v, (bool, np.bool_)) or not (isinstance(v, (int, float, np.integer, np.floating))
                                                   and math.isfinite(v) and v >= 0):
            raise OptcalError(f"{key} error must be a non-negative number, got {v!r}")
        limit, why = MAX_ERRORS[key]
        if v > limit:
            raise OptcalError(f"{key} error {v:g} {'rad' if key == 'angle' else 'm'} is too large ({why})")
    rng = np.random.default_rng(rng)
    units = {name: unit for name, _, unit in problem.robot.parameters}
    size = np.array([angle if units[name] == "rad" else length for name in problem.parameters])
    if distribution == "sign":
        draw = size * rng.choice([-1.0, 1.0], size=size.shape)
    else:
        draw = size * rng.standard_normal(size.shape)
    delta = np.zeros(problem.model.n_all)
    delta[problem.param_index] = draw
    return delta


def true_parameters(problem: Problem, **kwargs):
    """Nominal + :func:`parameter_errors` (same keywords): a full parameter vector, shape (n_all,)."""
    return problem.model.nominal + parameter_errors(problem, **kwargs)


def read_truth(path, problem: Problem):
    """The full parameter vector (n_all,) from a truth JSON: :func:`optcal.io.read_parameter_file`."""
    return read_parameter_file(path, problem, what="truth")


def write_truth(path, problem: Problem, p_true, **extra):
    """Write a truth file (:func:`truth_dict`) atomically."""
    write_json(path, truth_dict(problem, p_true, **extra))


def truth_dict(problem: Problem, p_true, **extra):
    """A truth file's content: ``parameters`` (declared), ``errors`` (true − nominal), ``full_parameters``."""
    p_true = np.asarray(p_true, dtype=float)
    model = problem.model
    names = model.all_names
    data = {"problem": problem.name,
            "parameters": {n: float(p_true[i]) for n, i in zip(problem.parameters, problem.param_index)},
            "errors": {n: float(p_true[i] - model.nominal[i]) for n, i in zip(problem.parameters, problem.param_index)},
            "full_parameters": {n: float(v) for n, v in zip(names, p_true)}}
    data.update(extra)
    return data


def simulate_measurements(problem: Problem, q, p_true=None, *, sigma_pos=None, sigma_rot=None, sigma_enc=None,
                          sigma_pos_ppm=None, noise=None, rng=None):
    """Simulated measurements of the configurations ``q`` of a robot with parameters ``p_true``.

    Parameters
    ----------
    problem : Problem
    q : array-like, shape (n, d)
        Commanded / encoder configurations [rad]; recorded as the measured ``q``.
    p_true : array-like, shape (n_all,), optional
        The actual full parameter vector (default nominal).
    sigma_pos, sigma_rot, sigma_enc : float, optional
        Noise standard deviations [m], [rad], [rad] (module docstring); default: the ``noise`` preset's,
        0 without one.
    sigma_pos_ppm : float, optional
        Distance-dependent position noise [ppm]: each point's position σ is
        ``sigma_pos + sigma_pos_ppm · 10⁻⁶ · ‖p‖`` with ``p`` the true point in the measurement frame
        (its distance from the tracker frame's origin; :func:`position_sigma`). Default: the preset's, 0
        without one.
    noise : str, optional
        A preset of :data:`NOISE_PRESETS` (``"tracker"``, ``"paper"``, …) giving the σ not given; None: no
        noise except the σ given.
    rng : int, Generator or None

    Returns
    -------
    Measurements
    """
    rng = np.random.default_rng(rng)
    if noise is not None:
        sigma_pos, sigma_rot, sigma_enc = noise_levels(noise, sigma_pos, sigma_rot, sigma_enc)
        sigma_pos_ppm = noise_ppm(noise, sigma_pos_ppm)
    sigma_pos, sigma_rot, sigma_enc, sigma_pos_ppm = (0.0 if v is None else v
                                                      for v in (sigma_pos, sigma_rot, sigma_enc, sigma_pos_ppm))
    for key, value in (("sigma_pos", sigma_pos), ("sigma_rot", sigma_rot), ("sigma_enc", sigma_enc)):
        value = _checks.non_negative(value, key)
        limit, why = MAX_NOISE[key]
        if value > limit:
            raise OptcalError(f"{key} = {value:g} is too large ({why})")
    ppm = _checks.non_negative(sigma_pos_ppm, "sigma_pos_ppm")
    if ppm > MAX_PPM[0]:
        raise OptcalError(f"sigma_pos_ppm = {ppm:g} is too large ({MAX_PPM[1]})")
    q = np.array(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != problem.n_joints:
        raise OptcalError(f"configurations must have {problem.n_joints} joint values each, got shape {q.shape}")
    model = problem.model
    n = q.shape[0]
    # Draw every stream whatever the sigmas are, so a sigma change does not shift the other streams.
    e_enc = rng.standard_normal(q.shape)
    e_pos = rng.standard_normal((n, 3))
    e_rot = rng.standard_normal((n, 3))
    T = model.fk_batch(q + sigma_enc * e_enc, p_true)
    with np.errstate(invalid="ignore"):
        if not np.all(np.abs(T) < _POSE_LIMIT):
            raise OptcalError(f"the simulated poses are not finite or overflow (above {_POSE_LIMIT:g} m): check the "
                              f"robot's dimensions (lengths in metres) and the parameters")
    sigma_p = position_sigma(sigma_pos, ppm, T[:, :3, 3])
    limit, why = MAX_NOISE["sigma_pos"]
    if sigma_p.size and float(sigma_p.max()) > limit:
        raise OptcalError(f"the position noise reaches {float(sigma_p.max()):g} m at the farthest point, too large ({why})")
    pos = T[:, :3, 3] + sigma_p[:, None] * e_pos
    rot = None
    if problem.measurement == "pose":
        rot = expmap(sigma_rot * e_rot) @ T[:, :3, :3]
    return Measurements(q=q, position=pos, rotation=rot)


def _fmt(v):
    v = float(v)
    return repr(0.0 if v == 0 else v)


def measurement_columns(problem: Problem):
    """Column names of a measurement CSV for this problem."""
    cols = joint_columns(problem) + list(_POS)
    return cols + (list(_QUAT) if problem.measurement == "pose" else [])


def measurements_csv(problem: Problem, meas: Measurements):
    """The CSV text of :func:`write_measurements`; non-finite values are refused (nothing to write)."""
    lines = [",".join(measurement_columns(problem))]
    if problem.measurement == "pose" and meas.rotation is None:
        raise OptcalError("pose measurements need orientations")
    quat = matrix_to_quaternion(meas.rotation) if problem.measurement == "pose" else None
    q_out = _joints_to_columns(problem, meas.q)  # degrees; prismatic joints in metres
    for what, values in (("joint values", q_out), ("positions", meas.position), ("orientations", quat)):
        if values is not None and not np.all(np.isfinite(values)):
            raise OptcalError(f"the measurements' {what} are not finite numbers (overflow: check the noise "
                              "levels and the robot's dimensions); nothing written")
    for i in range(len(meas)):
        row = [_fmt(round(v, 12)) for v in q_out[i]] + [_fmt(v) for v in meas.position[i]]
        if quat is not None:
            row += [_fmt(v) for v in quat[i]]
        lines.append(",".join(row))
    return "\n".join(lines) + "\n"


def write_measurements(path, problem: Problem, meas: Measurements):
    """Write a measurement CSV (module docstring) atomically."""
    atomic_write(path, measurements_csv(problem, meas))


def read_measurements(path, problem: Problem, *, allow_outside_limits=False):
    """Read and validate a measurement CSV (module docstring).

    Returns
    -------
    Measurements
        ``q`` in radians; ``rotation`` for pose problems, else None.

    Raises
    ------
    OptcalError
        Naming the first problem found (file, line, column).
    """
    path = Path(path)
    pose = problem.measurement == "pose"
    needed = measurement_columns(problem)
    hints = _unit_hints(problem)  # a joint column in the wrong unit
    if pose:
        hints.update(dict.fromkeys(_QUAT, "a pose problem needs the orientation quaternion qw,qx,qy,qz"))
    values, lines = read_csv_table(path, needed, optional=() if pose else _QUAT, what="measurement", hints=hints)
    d = problem.n_joints
    q = _joints_from_columns(problem, values[:, :d])
    lims = problem.robot.limits
    bad = (q < lims[:, 0] - 1e-9) | (q > lims[:, 1] + 1e-9)
    if bad.any():
        r, c = (int(v) for v in np.argwhere(bad)[0])
        if problem.robot.joints[c].kind == "prismatic":
            limits = f"[{lims[c, 0]:.6g}, {lims[c, 1]:.6g}] m"
        else:
            limits = f"[{math.degrees(lims[c, 0]):.6g}, {math.degrees(lims[c, 1]):.6g}] deg"
        msg = (f"{path}: line {lines[r]}: joint {problem.joint_names[c]} = {values[r, c]:.10g} is outside its limits "
               f"{limits}")
        if not allow_outside_limits:
            raise OptcalError(msg + " (--allow-outside-limits accepts it)")
        warnings.warn(f"{msg}; {int(bad.any(axis=1).sum())} measurement(s) outside the limits", stacklevel=2)
    pos = values[:, d:d + 3]
    rot = None
    if pose:
        quat = values[:, d + 3:d + 7]
        norms = np.linalg.norm(quat, axis=1)
        off = np.flatnonzero(np.abs(norms - 1) > QUAT_TOL)
        if off.size:
            raise OptcalError(f"{path}: line {lines[off[0]]}: quaternion (qw,qx,qy,qz) has norm {norms[off[0]]:.9g}, "
                              f"not a unit quaternion (tolerance {QUAT_TOL:g})")
        rot = quaternion_to_matrix(quat)
    return Measurements(q=q, position=pos, rotation=rot)
