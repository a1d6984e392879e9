"""Symbolic serial-chain kinematics in CasADi (SX) and exact identification Jacobians.

The model takes the *full* kinematic parameter vector ``p`` (every parameter of the robot, in
``robot.parameter_names`` order, SI) as an input, so a calibrated vector can be evaluated without
rebuilding anything; the identification Jacobian is taken with respect to the identified subset.

Measurement rows per configuration:

- ``pose`` (6 rows): position [m], then the small-rotation vector [rad]: for a parameter change
  ``dp`` the rotation changes as ``R(p + dp) ≈ (I + [J_rot dp]×) R(p)``, i.e. the rotation vector of
  ``R_a R_bᵀ`` in the base frame (README, "Conventions"; :mod:`optcal.rotations`).
- ``position`` (3 rows): position [m].

Batched evaluation over many configurations goes through a compiled copy of each Function
(:mod:`optcal._compile`), mapped over chunks and called through ``Function.buffer()`` so results land
directly in numpy arrays.
"""

from __future__ import annotations

import threading

import casadi as ca
import numpy as np

from ._compile import compile_function
from .errors import OptcalError
from .rotations import angular_jacobian
from .conventions import MEASUREMENTS

__all__ = ["KinematicModel"]

_CHUNK = 8192


def _rotx(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(1, 0, 0, 0), ca.horzcat(0, c, -s, 0), ca.horzcat(0, s, c, 0), ca.horzcat(0, 0, 0, 1))


def _roty(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, 0, s, 0), ca.horzcat(0, 1, 0, 0), ca.horzcat(-s, 0, c, 0), ca.horzcat(0, 0, 0, 1))


def _rotz(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, -s, 0, 0), ca.horzcat(s, c, 0, 0), ca.horzcat(0, 0, 1, 0), ca.horzcat(0, 0, 0, 1))


def _trans(x, y, z):
    return ca.vertcat(ca.horzcat(1, 0, 0, x), ca.horzcat(0, 1, 0, y), ca.horzcat(0, 0, 1, z), ca.horzcat(0, 0, 0, 1))


def _const(T):
    """A constant numpy transform as an SX matrix (exact zeros stay structural, so products stay small)."""
    T = np.asarray(T, dtype=float)
    M = ca.SX(4, 4)
    for i in range(4):
        for j in range(4):
            if T[i, j] != 0.0:
                M[i, j] = T[i, j]
    return M


def _axis_rotation(k, q):
    """Rotation by the angle ``q`` about the unit axis ``k`` (Rodrigues), as a 4x4 SX transform.

    ``R = k·kᵀ + (I - k·kᵀ)·cos q + [k]×·sin q``, term by term, so that an axis along a coordinate
    direction gives exactly ``rotx``/``roty``/``rotz``.
    """
    c, s = ca.cos(q), ca.sin(q)
    K = ((0.0, -k[2], k[1]), (k[2], 0.0, -k[0]), (-k[1], k[0], 0.0))
    M = ca.SX.eye(4)
    for i in range(3):
        for j in range(3):
            a = k[i] * k[j]
            b = (1.0 if i == j else 0.0) - a
            e = K[i][j]
            entry = ca.SX(0)
            if a != 0.0:
                entry = entry + a
            if b != 0.0:
                entry = entry + (c if b == 1.0 else b * c)
            if e != 0.0:
                entry = entry + (s if e == 1.0 else -s if e == -1.0 else e * s)
            M[i, j] = entry
    return M


def _perturbation(p):
    """``trans(x, y, z)·rotx(rx)·roty(ry)·rotz(rz)`` of six SX scalars."""
    return _trans(p[0], p[1], p[2]) @ _rotx(p[3]) @ _roty(p[4]) @ _rotz(p[5])


def _link(joint, params, q):
    """Homogeneous transform of one link; ``params`` maps parameter kind to an SX scalar."""
    if joint.convention == "urdf":
        T = _perturbation([params[k] for k in ("x", "y", "z", "rx", "ry", "rz")])
        if joint.xyz != (0.0, 0.0, 0.0) or joint.rpy != (0.0, 0.0, 0.0):
            T = _const(joint.origin) @ T
        k = joint.axis
        motion = _axis_rotation(k, q) if joint.kind == "revolute" else _trans(k[0] * q, k[1] * q, k[2] * q)
        return T @ motion
    theta, d = params["theta"], params["d"]
    if joint.kind == "revolute":
        theta = theta + q
    else:
        d = d + q
    if joint.convention == "mdh":
        return _rotx(params["alpha"]) @ _trans(params["a"], 0, 0) @ _rotz(theta) @ _trans(0, 0, d) @ _roty(params["beta"])
    return _rotz(theta) @ _trans(0, 0, d) @ _trans(params["a"], 0, 0) @ _rotx(params["alpha"]) @ _roty(params["beta"])


def _frame(frame, p):
    """A base or tool frame: its constant origin, then the perturbation of the six SX scalars ``p``."""
    T = _perturbation(p)
    return _const(frame.origin) @ T if frame.has_origin else T


class _Batch:
    """Evaluate a single-configuration SX Function over many configurations through a compiled map.

    The compiled function returns each output transposed, so that the mapped column-major result
    ``(c x r·N)`` is exactly a C-ordered numpy array of shape ``(N, r, c)``: no copies or transposes.
    """

    def __init__(self, f: ca.Function):
        q = ca.SX.sym("q", f.size1_in(0))
        p = ca.SX.sym("p", f.size1_in(1))
        outs = f(q, p)
        outs = outs if isinstance(outs, (list, tuple)) else [outs]
        self._f = ca.Function(f"{f.name()}_t", [q, p], [o.T for o in outs],
                              f.name_in(), f.name_out())
        self.shapes = [(f.size1_out(i), f.size2_out(i)) for i in range(f.n_out())]
        self._compiled = None
        self._maps = {}
        self._lock = threading.Lock()

    @property
    def compiled(self):
        if self._compiled is None:
            self._compiled = compile_function(self._f)
        return self._compiled

    def _mapped(self, size):
        entry = self._maps.get(size)
        if entry is None:
            f = self.compiled
            mapped = f.map(size, [False, True], [False] * f.n_out())
            buf, trigger = mapped.buffer()
            q_pad = np.zeros((size, f.size1_in(0)))
            outs_pad = [np.zeros((size,) + shape) for shape in self.shapes]
            entry = [mapped, buf, trigger, q_pad, outs_pad, None]
            self._maps[size] = entry
        return entry

    def __call__(self, q, p):
        q = np.ascontiguousarray(q, dtype=float)
        p = np.ascontiguousarray(p, dtype=float)
        n = q.shape[0]
        results = [np.empty((n,) + shape) for shape in self.shapes]
        with self._lock:
            start = 0
            while start < n:
                count = min(_CHUNK, n - start)
                size = _CHUNK if count == _CHUNK else max(16, 1 << (count - 1).bit_length())
                entry = self._mapped(size)
                _, buf, trigger, q_pad, outs_pad, _ = entry
                if count == size:  # write straight into the result arrays
                    q_in, outs = q[start:start + count], [r[start:start + count] for r in results]
                else:
                    q_pad[:count] = q[start:start + count]
                    q_pad[count:] = q[start]
                    q_in, outs = q_pad, outs_pad
                # The buffer keeps raw pointers: keep every array referenced until the call is done.
                entry[5] = (q_in, p, outs)
                buf.set_arg(0, memoryview(q_in))
                buf.set_arg(1, memoryview(p))
                for i, out in enumerate(outs):
                    buf.set_res(i, memoryview(out))
                trigger()
                if count != size:
                    for res, out in zip(results, outs):
                        res[start:start + count] = out[:count]
                entry[5] = None
                start += count
        return results


class KinematicModel:
    """CasADi model of a robot with a measurement model and a set of identified parameters.

    Parameters
    ----------
    robot : Robot
    parameters : sequence of str, optional
        Identified parameters (default: all of the robot's parameters).
    measurement : {"pose", "position"}

    Attributes
    ----------
    fk : casadi.Function
        ``fk(q[d], p[n_all]) -> T[4x4]``, the end-effector pose in the base frame.
    predict : casadi.Function
        ``predict(q, p) -> y``: position [m] (3), and for ``pose`` also the rotation matrix
        column-major (9 more entries).
    jacobian : casadi.Function
        ``jacobian(q, p) -> J[n_rows x n_params]``, the exact identification Jacobian.
    """

    def __init__(self, robot, parameters=None, measurement: str = "pose"):
        if measurement not in MEASUREMENTS:
            raise OptcalError(f"unknown measurement model {measurement!r}; expected one of {tuple(MEASUREMENTS)}")
        self.robot = robot
        self.measurement = measurement
        self.all_names = robot.parameter_names
        names = self.all_names if parameters is None else tuple(parameters)
        for name in names:
            if name not in self.all_names:
                raise OptcalError(f"parameter {name!r} does not exist in robot {robot.name!r}")
        self.parameters = names
        self.param_index = np.array([self.all_names.index(n) for n in names], dtype=int)
        self.nominal = robot.nominal  # a fresh array, shared by every user of this model: read-only
        self.nominal.setflags(write=False)
        self.n_rows = MEASUREMENTS[measurement]
        self.n_params = len(names)
        self.n_all = len(self.all_names)
        self.n_joints = robot.n_joints

        q = ca.SX.sym("q", self.n_joints)
        p = ca.SX.sym("p", self.n_all)
        T = self._chain(q, p)
        pos, R = T[:3, 3], T[:3, :3]
        p_sel = ca.vertcat(*[p[int(i)] for i in self.param_index])
        J_pos = ca.jacobian(pos, p_sel)
        if measurement == "pose":
            J = ca.vertcat(J_pos, angular_jacobian(R, p_sel))
            y = ca.vertcat(pos, ca.vec(R))
        else:
            J = J_pos
            y = pos
        self._sym_q, self._sym_p = q, p
        self.fk = ca.Function("fk", [q, p], [T], ["q", "p"], ["T"])
        self.predict = ca.Function("predict", [q, p], [y], ["q", "p"], ["y"])
        self.jacobian = ca.Function("jacobian", [q, p], [ca.densify(J)], ["q", "p"], ["J"])
        self._batches = {}
        self._origins = None

    def _chain(self, q, p, frames=None):
        """End-effector transform; appends every intermediate frame to ``frames`` if given."""
        names = self.all_names
        T = ca.SX.eye(4)
        if self.robot.base is not None:
            T = _frame(self.robot.base, [p[names.index(f"base_{k}")] for k in ("x", "y", "z", "rx", "ry", "rz")])
        if frames is not None:
            frames.append(T)
        for i, joint in enumerate(self.robot.joints, 1):
            params = {kind: p[names.index(f"{kind}{i}")] for kind in joint.parameter_kinds}
            T = T @ _link(joint, params, q[i - 1])
            if frames is not None:
                frames.append(T)
        if self.robot.tool is not None:
            T = T @ _frame(self.robot.tool, [p[names.index(f"tool_{k}")] for k in ("x", "y", "z", "rx", "ry", "rz")])
            if frames is not None:
                frames.append(T)
        return T

    @property
    def origins(self):
        """``origins(q, p) -> P[3 x k]``: origins of the base frame, every link frame and the tool frame.

        For drawing the robot as a stick figure (k = d + 1, or d + 2 with a tool frame).
        """
        if self._origins is None:
            frames = []
            self._chain(self._sym_q, self._sym_p, frames)
            P = ca.horzcat(*[F[:3, 3] for F in frames])
            self._origins = ca.Function("origins", [self._sym_q, self._sym_p], [P], ["q", "p"], ["P"])
        return self._origins

    def full_parameters(self, values=None):
        """The full parameter vector: nominal, with the identified entries replaced by ``values``."""
        p = self.nominal.copy()
        if values is not None:
            values = np.asarray(values, dtype=float)
            if values.shape != (self.n_params,):
                raise OptcalError(f"expected {self.n_params} identified parameter values, got shape {values.shape}")
            p[self.param_index] = values
        return p

    def _params(self, p):
        if p is None:
            return self.nominal
        p = np.asarray(p, dtype=float)
        if p.shape != (self.n_all,):
            raise OptcalError(f"expected the full parameter vector of {self.n_all} values, got shape {p.shape}")
        return p

    def _batch(self, name):
        batch = self._batches.get(name)
        if batch is None:
            batch = self._batches[name] = _Batch(getattr(self, name))
        return batch

    def _configs(self, q):
        q = np.asarray(q, dtype=float)
        if q.ndim == 1:
            q = q[None, :]
        if q.ndim != 2 or q.shape[1] != self.n_joints:
            raise OptcalError(f"configurations must have {self.n_joints} joint values each, got shape {q.shape}")
        return q

    def fk_batch(self, q, p=None):
        """End-effector transforms, shape (N, 4, 4), for configurations ``q`` of shape (N, d)."""
        return self._batch("fk")(self._configs(q), self._params(p))[0]

    def predict_batch(self, q, p=None):
        """Predicted measurements, shape (N, 3) or (N, 12); see :attr:`predict`."""
        return self._batch("predict")(self._configs(q), self._params(p))[0][:, :, 0]

    def jacobian_batch(self, q, p=None):
        """Identification Jacobians, shape (N, n_rows, n_params), one block per configuration.

        At the nominal parameters (``p`` None) the values are checked (:meth:`check_jacobian`): a robot
        whose numbers overflow is an OptcalError, not a NaN that fails later.
        """
        J = self._batch("jacobian")(self._configs(q), self._params(p))[0]
        return self.check_jacobian(J) if p is None else J

    JACOBIAN_LIMIT = 1e100
    """Largest |entry| of a nominal identification Jacobian: above it, JᵀJ of a large pool may overflow."""

    def check_jacobian(self, J):
        """Raise OptcalError naming the parameters whose Jacobian columns (J: (..., n_params)) are not finite
        or larger than :attr:`JACOBIAN_LIMIT` in magnitude; return ``J``."""
        J = np.asarray(J)
        flat = J.reshape(-1, J.shape[-1]) if J.size else J.reshape(0, self.n_params)
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(flat).all(axis=0) | (np.abs(flat) > self.JACOBIAN_LIMIT).any(axis=0)
        if bad.any():
            names = [self.parameters[i] for i in np.flatnonzero(bad)]
            shown = ", ".join(names[:6]) + (", ..." if len(names) > 6 else "")
            big = [f"{n} = {v:g}" for n, v in zip(self.robot.parameter_names, self.nominal)
                   if not abs(v) < 1e6]
            hint = f" (nominal {', '.join(big[:3])})" if big else ""
            raise OptcalError(f"robot {self.robot.name!r}: the identification Jacobian is not finite or overflows "
                              f"(above {self.JACOBIAN_LIMIT:g}) for {shown}: check the robot's dimensions{hint}; "
                              "lengths are in metres")
        return J

    def stacked_jacobian(self, q, p=None):
        """The stacked identification matrix X, shape (N * n_rows, n_params)."""
        return self.jacobian_batch(q, p).reshape(-1, self.n_params)


