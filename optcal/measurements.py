"""Measurement files, true-parameter files and simulated measurements.

Measurement CSV (``optcal identify --measurements``, written by ``optcal measure``)
----------------------------------------------------------------------------------
A header row, then one measured configuration per row::

    q1_deg,q2_deg,...,qd_deg,x,y,z[,qw,qx,qy,qz]

- ``q1_deg … qd_deg``: the joint angles read from the encoders [degrees] (prismatic joints: metres);
- ``x, y, z``: the measured end-effector position in the base frame [m];
- ``qw, qx, qy, qz``: for ``pose`` problems, the measured orientation as a unit quaternion, scalar
  first (``R = quaternion_to_matrix([qw, qx, qy, qz])``, Hamilton convention, the rotation from the
  end-effector frame to the base frame; ``q`` and ``−q`` are the same rotation). A norm differing
  from 1 by more than 1e-6 is refused; within that tolerance the quaternion is normalised.

Columns are matched by name (any order); a missing column, an unknown column, an empty, non-numeric or
non-finite cell is an error naming the row and column. Position problems ignore quaternion columns if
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
``ε_enc ~ N(0, σ_enc²)`` per joint; the instrument then reports ``p + ε_pos``, ``ε_pos ~ N(0, σ_pos² I₃)``,
and ``R_meas = exp([ε_rot]×) R``, ``ε_rot ~ N(0, σ_rot² I₃)`` (a small rotation in the base frame, the
same convention as the identification residual).

Noise presets (the paper's "N(0, 10⁻³), unit mm for the length values and rad for the angle values"
and encoder noise "N(0, 10⁻⁸) rad" do not say whether 10⁻³ is a variance or a standard deviation):

- ``paper`` (the default reading): the second argument is the standard deviation:
  ``sigma_pos = 1e-3 mm = 1e-6 m``, ``sigma_rot = 1e-3 rad``, ``sigma_enc = 1e-8 rad``. This matches
  the paper's Constraint C (a laser tracker accurate to 1e-6 m) and the size of its δ_D results.
- ``paper-variance``: the second argument is the variance: ``sigma_pos = √1e-3 mm ≈ 3.16e-5 m``,
  ``sigma_rot = √1e-3 rad ≈ 0.0316 rad``, ``sigma_enc = √1e-8 = 1e-4 rad``.
- ``none``: no noise.

Parameter errors (the paper's 4-DOF study: 0.1° on angles, 0.01 m on lengths), see
:func:`parameter_errors`: ``sign`` (default) gives each declared parameter exactly that magnitude with
a random sign (so P_Ω's denominator never vanishes); ``normal`` draws N(0, magnitude²).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import warnings
from pathlib import Path

import numpy as np

from .errors import OptcalError
from .io import _is_number, atomic_write, read_parameter_file, write_json
from .problem import Problem, deg
from .rotations import expmap, matrix_to_quaternion, quaternion_to_matrix

__all__ = ["Measurements", "NOISE_PRESETS", "noise_levels", "parameter_errors", "true_parameters",
           "read_truth", "write_truth", "read_measurements", "write_measurements", "simulate_measurements",
]

NOISE_PRESETS = {
    "paper": {"sigma_pos": 1e-6, "sigma_rot": 1e-3, "sigma_enc": 1e-8},
    "paper-variance": {"sigma_pos": math.sqrt(1e-3) * 1e-3, "sigma_rot": math.sqrt(1e-3), "sigma_enc": 1e-4},
    "none": {"sigma_pos": 0.0, "sigma_rot": 0.0, "sigma_enc": 0.0},
}
"""Noise standard deviations: ``sigma_pos`` [m], ``sigma_rot`` [rad], ``sigma_enc`` [rad]."""

PAPER_ERRORS = {"angle": 0.1 * deg, "length": 0.01}
"""The paper's parameter error sizes for the 4-DOF study (Section 5.3)."""

QUAT_TOL = 1e-6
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
    if noise not in NOISE_PRESETS:
        raise OptcalError(f"unknown noise preset {noise!r}; expected one of {tuple(NOISE_PRESETS)}")
    levels = dict(NOISE_PRESETS[noise])
    for key, value in (("sigma_pos", sigma_pos), ("sigma_rot", sigma_rot), ("sigma_enc", sigma_enc)):
        if value is not None:
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise OptcalError(f"{key} must be a number, got {value!r}") from None
            if not (math.isfinite(value) and value >= 0):
                raise OptcalError(f"{key} must be finite and non-negative, got {value}")
            levels[key] = value
    return levels["sigma_pos"], levels["sigma_rot"], levels["sigma_enc"]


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
    for what, v in (("angle error", angle), ("length error", length)):
        if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v >= 0):
            raise OptcalError(f"{what} must be a non-negative number, got {v!r}")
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
    """Write a truth file: ``parameters`` (declared), ``errors`` (true − nominal), ``full_parameters``."""
    p_true = np.asarray(p_true, dtype=float)
    model = problem.model
    names = model.all_names
    data = {"problem": problem.name,
            "parameters": {n: float(p_true[i]) for n, i in zip(problem.parameters, problem.param_index)},
            "errors": {n: float(p_true[i] - model.nominal[i]) for n, i in zip(problem.parameters, problem.param_index)},
            "full_parameters": {n: float(v) for n, v in zip(names, p_true)}}
    data.update(extra)
    write_json(path, data)


def simulate_measurements(problem: Problem, q, p_true=None, *, sigma_pos=0.0, sigma_rot=0.0, sigma_enc=0.0,
                          rng=None):
    """Simulated measurements of the configurations ``q`` of a robot with parameters ``p_true``.

    Parameters
    ----------
    problem : Problem
    q : array-like, shape (n, d)
        Commanded / encoder configurations [rad]; recorded as the measured ``q``.
    p_true : array-like, shape (n_all,), optional
        The actual full parameter vector (default nominal).
    sigma_pos, sigma_rot, sigma_enc : float
        Noise standard deviations [m], [rad], [rad] (module docstring).
    rng : int, Generator or None

    Returns
    -------
    Measurements
    """
    rng = np.random.default_rng(rng)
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
    pos = T[:, :3, 3] + sigma_pos * e_pos
    rot = None
    if problem.measurement == "pose":
        rot = expmap(sigma_rot * e_rot) @ T[:, :3, :3]
    return Measurements(q=q, position=pos, rotation=rot)


def _fmt(v):
    v = float(v)
    return repr(0.0 if v == 0 else v)


def measurement_columns(problem: Problem):
    """Column names of a measurement CSV for this problem."""
    cols = [f"{j}_deg" for j in problem.joint_names] + list(_POS)
    return cols + (list(_QUAT) if problem.measurement == "pose" else [])


def measurements_csv(problem: Problem, meas: Measurements):
    """The CSV text of :func:`write_measurements`."""
    lines = [",".join(measurement_columns(problem))]
    quat = matrix_to_quaternion(meas.rotation) if problem.measurement == "pose" else None
    if problem.measurement == "pose" and meas.rotation is None:
        raise OptcalError("pose measurements need orientations")
    prismatic = np.array([j.kind == "prismatic" for j in problem.robot.joints])
    q_out = np.where(prismatic, meas.q, np.degrees(meas.q))  # degrees; prismatic joints in metres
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
        Naming the first problem found (file, row, column).
    """
    path = Path(path)
    if not path.is_file():
        raise OptcalError(f"measurement file not found: {path}")
    try:
        with path.open(newline="") as fh:
            rows = [r for r in csv.reader(fh) if r and any(c.strip() for c in r)]
    except UnicodeDecodeError:
        raise OptcalError(f"{path}: not a text CSV file") from None
    except csv.Error as exc:
        raise OptcalError(f"{path}: malformed CSV ({exc})") from None
    if not rows:
        raise OptcalError(f"{path}: empty file (expected a header row {','.join(measurement_columns(problem))})")
    header = [c.strip() for c in rows[0]]
    joint_cols = [f"{j}_deg" for j in problem.joint_names]
    pose = problem.measurement == "pose"
    needed = joint_cols + list(_POS) + (list(_QUAT) if pose else [])
    allowed = set(needed) | set(_QUAT)
    if all(_is_number(c) for c in header):
        raise OptcalError(f"{path}: the first row must be a header ({','.join(needed)})")
    dup = sorted({c for c in header if header.count(c) > 1})
    if dup:
        raise OptcalError(f"{path}: duplicate column(s) {', '.join(dup)}")
    unknown = [c for c in header if c not in allowed]
    if unknown:
        raise OptcalError(f"{path}: unknown column(s) {', '.join(unknown)} (expected {','.join(needed)})")
    missing = [c for c in needed if c not in header]
    if missing:
        what = " (a pose problem needs the orientation quaternion qw,qx,qy,qz)" if set(missing) <= set(_QUAT) else ""
        raise OptcalError(f"{path}: missing column(s) {', '.join(missing)}{what}")
    data = rows[1:]
    if not data:
        raise OptcalError(f"{path}: no measurements after the header")
    col = {c: header.index(c) for c in needed}
    values = np.empty((len(data), len(needed)))
    for i, row in enumerate(data, 2):
        if len(row) != len(header):
            raise OptcalError(f"{path}: line {i} has {len(row)} cells, the header has {len(header)}")
        for k, name in enumerate(needed):
            cell = row[col[name]].strip()
            try:
                v = float(cell)
            except ValueError:
                raise OptcalError(f"{path}: line {i}, column {name}: {cell!r} is not a number") from None
            if not math.isfinite(v):
                raise OptcalError(f"{path}: line {i}, column {name}: {cell!r} is not a finite number")
            values[i - 2, k] = v
    d = problem.n_joints
    q = np.radians(values[:, :d])
    for j, joint in enumerate(problem.robot.joints):
        if joint.kind == "prismatic":
            q[:, j] = values[:, j]
    lims = problem.robot.limits
    bad = (q < lims[:, 0] - 1e-9) | (q > lims[:, 1] + 1e-9)
    if bad.any():
        r, c = (int(v) for v in np.argwhere(bad)[0])
        msg = (f"{path}: line {r + 2}: joint {problem.joint_names[c]} = {values[r, c]:.10g} is outside its limits "
               f"[{math.degrees(lims[c, 0]):.6g}, {math.degrees(lims[c, 1]):.6g}] deg")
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
            raise OptcalError(f"{path}: line {off[0] + 2}: quaternion (qw,qx,qy,qz) has norm {norms[off[0]]:.9g}, "
                              f"not a unit quaternion (tolerance {QUAT_TOL:g})")
        rot = quaternion_to_matrix(quat)
    return Measurements(q=q, position=pos, rotation=rot)
