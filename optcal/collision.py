"""Self-collision checks on a URDF's collision geometry, with pinocchio and coal (optional).

pinocchio (PyPI ``pin``, which brings coal) is used only when it can be imported: ``pip install
'optcal[collision]'``. Without it, or without collision geometry, nothing is checked and
:func:`collision_status` says why (design output: "self-collision not checked").

The geometry comes from the problem's collision URDF (``Cell(collision_urdf=...)``, for a DH/MDH problem
with a URDF twin) or the robot's own URDF (``Robot.source_path``) when it has ``<collision>`` elements.
Meshes named ``package://PKG/...`` are looked up in the URDF's directory and its parent, the directories of
``$ROS_PACKAGE_PATH`` (and their parents) and example-robot-data's ``share`` directory when that package is
installed. Every pair of geometries is checked except those on the same or on adjacent links (parent and
child joint: their meshes touch at the joint) and the pairs that an SRDF next to the URDF (same name,
``.srdf``) disables. Our joints are matched to the URDF's by name (``Robot.joint_labels``), or else in
order when the URDF has exactly as many one-degree-of-freedom joints; a continuous joint gets
``(cos q, sin q)``. Joint angles are passed unchanged, so a DH twin must share the URDF's zero position.

A file pinocchio refuses, or reads with errors (urdfdom drops an element it cannot parse and goes on), a
malformed SRDF and geometry with a NaN or infinite vertex, scale or placement are bad input
(:class:`~optcal.errors.OptcalError`, one line): optcal never uses a URDF while its self-collision check
is quietly off. What the C++ libraries write on file descriptor 2 meanwhile is captured into that line
(and dropped when loading succeeds). Only a mesh that is not found leaves the check off, with the reason.
"""

from __future__ import annotations

import functools
import importlib.metadata
import os
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

from .errors import OptcalError

__all__ = ["collision_status", "collision_free", "colliding_pairs", "NOT_CHECKED"]

NOT_CHECKED = "self-collision not checked"


def _pinocchio():
    try:
        import pinocchio
    except ImportError:
        return None
    return pinocchio


def _source(problem):
    """(URDF path or None, reason when None)."""
    cell = getattr(problem, "cell", None)
    if cell is not None and not cell.check_collisions:
        return None, "switched off in the cell, check_collisions=False"
    if cell is not None and cell.collision_urdf is not None:
        return cell.collision_urdf, None
    robot = problem.robot
    if robot.source_path is not None and robot.collision_links:
        return robot.source_path, None
    if robot.source_path is not None:
        return None, f"{Path(robot.source_path).name} has no collision geometry on the chain"
    return None, "the robot has no collision geometry; a table robot can name a URDF twin with Cell(collision_urdf=...)"


@functools.lru_cache(maxsize=1)
def _erd_share():
    """example-robot-data's ``share`` directory (holding ``example-robot-data/``), or None."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        return None
    for f in dist.files or ():
        name = str(f).replace("\\", "/")
        if name.endswith("share/example-robot-data/package.xml"):
            return str(Path(dist.locate_file(f)).parents[1])
    return None


def _package_dirs(urdf):
    dirs = [urdf.parent, urdf.parent.parent]
    for entry in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep):
        if entry:
            dirs += [Path(entry), Path(entry).parent]
    share = _erd_share()
    if share is not None:
        dirs.append(Path(share))
    out = []
    for d in dirs:
        if d.is_dir() and str(d) not in out:
            out.append(str(d))
    return out


_NATIVE_LOCK = threading.Lock()
_NATIVE_MAX = 400  # characters of the C++ libraries' messages kept in the one-line error


def _native(fn, *args, **kwargs):
    """Call ``fn`` with what C++ code (urdfdom, pinocchio, coal, assimp) writes on file descriptor 2 captured.

    Returns ``(result, exception, text)``: the result (None when it raised), the exception it raised (or
    None) and the captured text. The descriptor is redirected to a temporary file and restored afterwards,
    so those multi-line messages never reach the terminal raw; :func:`_reason` puts them into one line.
    """
    with _NATIVE_LOCK:  # descriptor 2 is the process's: one redirection at a time
        return _native_locked(fn, *args, **kwargs)


def _native_locked(fn, *args, **kwargs):
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):  # no descriptor 2 (an embedding without one)
        saved = None
    result = error = None
    with tempfile.TemporaryFile() as tmp:
        if saved is not None:
            os.dup2(tmp.fileno(), 2)
        try:
            result = fn(*args, **kwargs)
        except Exception as exc:  # returned, for the caller to turn into one line
            error = exc
        finally:
            if saved is not None:
                os.dup2(saved, 2)
                os.close(saved)
        tmp.seek(0)
        text = tmp.read(64 * 1024).decode("utf-8", "replace")
    return result, error, text


def _errors(said):
    """True when the captured C++ output reports an error (urdfdom goes on after some, dropping an element)."""
    return any(line.lstrip().startswith("Error:") for line in said.splitlines())


def _reason(exc, said):
    """One line: the exception's message and what the C++ libraries wrote on stderr, without source locations."""
    lines = []
    for text in (said, "" if exc is None else str(exc) or type(exc).__name__):
        for line in text.splitlines():
            line = " ".join(line.split())
            if not line or line.startswith(("at line ", "From file:", "in function:", "at line:")):
                continue
            line = line[len("Error: "):] if line.startswith("Error: ") else line
            if line not in lines:
                lines.append(line)
    text = "; ".join(lines)
    return text if len(text) <= _NATIVE_MAX else text[:_NATIVE_MAX - 3] + "..."


def _check_geometry(geom, urdf):
    """Refuse geometry with a non-finite vertex, scale or placement: coal would report it collision-free."""
    for obj in geom.geometryObjects:
        where = f"{urdf}: collision geometry {obj.name!r}" + (f" ({obj.meshPath})" if obj.meshPath else "")
        values = [np.asarray(obj.meshScale, dtype=float), np.asarray(obj.placement.homogeneous, dtype=float)]
        vertices = getattr(obj.geometry, "vertices", None)
        if callable(vertices):
            values.append(np.asarray(vertices(), dtype=float))
        for v in values:
            if not np.all(np.isfinite(v)):
                raise OptcalError(f"{where} has a vertex, scale or placement that is not a finite number (NaN "
                                  f"or inf): it would never be found in collision")


class _Checker:
    """pinocchio model, geometry model and data for one URDF, with the joint map of one robot."""

    def __init__(self, pin, urdf, labels, n_joints):
        self.pin = pin
        urdf = Path(urdf)
        if not urdf.is_file():
            raise OptcalError(f"collision URDF not found: {urdf}")
        self.model, exc, said = _native(pin.buildModelFromUrdf, str(urdf))
        if exc is not None or _errors(said):  # urdfdom refused the file, or dropped part of it: do not use it
            raise OptcalError(f"{urdf}: pinocchio cannot read this URDF ({_reason(exc, said)}); optcal does not use "
                              f"a file its collision checker refuses")
        self.geom, exc, said = _native(pin.buildGeomFromUrdf, self.model, str(urdf), pin.GeometryType.COLLISION,
                                       package_dirs=_package_dirs(urdf))
        if exc is not None or _errors(said):  # a mesh not found: not checked (as without pinocchio); else bad input
            if exc is not None and "could not be found" in str(exc):
                raise _Unavailable(f"cannot load the collision geometry of {urdf.name}: {_reason(exc, said)}")
            raise OptcalError(f"{urdf}: cannot load its collision geometry: {_reason(exc, said)}")
        _check_geometry(self.geom, urdf)
        if len(self.geom.geometryObjects) < 2:
            raise _Unavailable(f"{urdf.name} has fewer than two collision geometries")
        self.geom.addAllCollisionPairs()
        parents = self.model.parents
        for cp in list(self.geom.collisionPairs):
            a = self.geom.geometryObjects[cp.first].parentJoint
            b = self.geom.geometryObjects[cp.second].parentJoint
            if a == b or parents[a] == b or parents[b] == a:
                self.geom.removeCollisionPair(pin.CollisionPair(cp.first, cp.second))
        srdf = urdf.with_suffix(".srdf")
        self.srdf = None
        if srdf.is_file():
            _, exc, said = _native(pin.removeCollisionPairs, self.model, self.geom, str(srdf))
            if exc is not None or _errors(said):  # malformed XML
                raise OptcalError(f"{srdf}: cannot read this SRDF (next to {urdf.name}): {_reason(exc, said)}")
            self.srdf = str(srdf)
        self.pairs = [(self.geom.geometryObjects[cp.first].name, self.geom.geometryObjects[cp.second].name)
                      for cp in self.geom.collisionPairs]
        if not self.pairs:
            raise _Unavailable(f"{urdf.name}: no pair of non-adjacent links to check")
        names = list(self.model.names)[1:]
        joints = list(self.model.joints)[1:]
        if labels is not None and all(label in names for label in labels):
            ids = [names.index(label) + 1 for label in labels]
        elif len(names) == n_joints and all(j.nv == 1 for j in joints):
            ids = list(range(1, n_joints + 1))
        else:
            raise OptcalError(f"collision URDF {urdf.name}: cannot match the robot's {n_joints} joints to its joints "
                              f"{', '.join(names)} (give the robot the URDF joint names as joint_labels)")
        self.slots = []
        for jid in ids:
            j = self.model.joints[jid]
            if j.nv != 1:
                raise OptcalError(f"collision URDF {urdf.name}: joint {self.model.names[jid]} is not a one-axis joint")
            self.slots.append((j.idx_q, j.nq))
        self.q0 = pin.neutral(self.model)
        self.data = self.model.createData()
        self.gdata = pin.GeometryData(self.geom)
        self.urdf = str(urdf)

    def _q(self, q):
        x = self.q0.copy()
        for (i, nq), v in zip(self.slots, q):
            if nq == 1:
                x[i] = v
            else:  # continuous joint: (cos q, sin q)
                x[i], x[i + 1] = np.cos(v), np.sin(v)
        return x

    def free(self, Q):
        pin = self.pin
        out = np.empty(len(Q), dtype=bool)
        for k, q in enumerate(np.asarray(Q, dtype=float)):
            out[k] = not pin.computeCollisions(self.model, self.data, self.geom, self.gdata, self._q(q), True)
        return out

    def colliding(self, q):
        self.pin.computeCollisions(self.model, self.data, self.geom, self.gdata, self._q(q), False)
        return [pair for pair, r in zip(self.pairs, self.gdata.collisionResults) if r.isCollision()]


class _Unavailable(Exception):
    """The geometry cannot be loaded: collisions are not checked (not an input error)."""


@functools.lru_cache(maxsize=16)
def _checker(urdf, labels, n_joints, mtime):
    pin = _pinocchio()
    try:
        return _Checker(pin, urdf, labels, n_joints), None
    except _Unavailable as exc:
        return None, str(exc)


def _get(problem):
    """(checker or None, status dict)."""
    urdf, reason = _source(problem)
    if urdf is None:
        return None, {"checked": False, "reason": reason, "urdf": None, "pairs": 0}
    if _pinocchio() is None:
        return None, {"checked": False, "urdf": urdf, "pairs": 0,
                      "reason": "pinocchio is not installed: pip install 'optcal[collision]'"}
    path = Path(urdf)
    mtime = path.stat().st_mtime if path.is_file() else None
    checker, reason = _checker(str(path), problem.robot.joint_labels, problem.n_joints, mtime)
    if checker is None:
        return None, {"checked": False, "reason": reason, "urdf": urdf, "pairs": 0}
    return checker, {"checked": True, "reason": "", "urdf": checker.urdf, "pairs": len(checker.pairs),
                     "srdf": checker.srdf}


def collision_status(problem):
    """Whether self-collision is checked for ``problem``.

    Returns
    -------
    dict
        ``checked`` (bool), ``reason`` (why not, else ""), ``urdf`` (the geometry's file), ``pairs`` (geometry
        pairs checked).
    """
    return _get(problem)[1]


def collision_free(problem, Q):
    """True for each configuration (N, d) [rad or m] free of self-collision; None when not checked."""
    checker, _ = _get(problem)
    if checker is None:
        return None
    return checker.free(np.asarray(Q, dtype=float).reshape(-1, problem.n_joints))


def colliding_pairs(problem, q):
    """The geometry pairs in collision at one configuration q (d,); None when not checked."""
    checker, _ = _get(problem)
    if checker is None:
        return None
    return checker.colliding(np.asarray(q, dtype=float).ravel())


def status_line(status):
    """One line for the design output."""
    if status["checked"]:
        return f"self-collision checked on {Path(status['urdf']).name} ({status['pairs']} geometry pairs)"
    return f"{NOT_CHECKED}: {status['reason']}"
