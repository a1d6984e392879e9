"""Universal Robots UR5 from its URDF (``ur5_urdf.py``) in a laser-tracker cell with its constraints declared.

The worked example of the README ("A worked example: a UR5 and a laser tracker") and of
``notebooks/06_industrial_arm``. The robot, its model (each URDF joint origin with a six-parameter
perturbation), the joint limits and the grid are ``ur5_urdf.py``'s; this file puts it in a cell
(``oc.Cell``, all in the URDF's ``base_link`` frame, metres and radians):

- the tracker 2.5 m from the robot, 0.3 m to the side and 0.5 m above the base, facing it (the
  tracker-to-base frame below, a rough set-up measurement: its six parameters ``base_x … base_rz`` are
  identified with the robot; the cell takes the tracker position from it);
- the tracker's range 0.5 to 10 m (absolute-distance meter);
- the robot stands on a table whose top is the base plane z = 0: the reflector and every joint frame
  origin stay at z >= 0.05 m (URDF joint origins sit on the joint axes; the links are about 5 cm thick);
- one 1.5 in. corner-cube reflector (SMR) in a nest on the flange, 5 cm off the flange axis and 3 cm out
  (``REFLECTOR``, in the ``tool0`` frame, z along the last axis; its offset ``tool_x, tool_y, tool_z`` is
  identified), with a +-30 deg acceptance angle about the flange z axis (``REFLECTOR_NORMAL``): it must
  face the tracker within 30 deg;
- configurations of a design at least 5 deg apart in joint space (the default);
- self-collision checked on the URDF's collision meshes when pinocchio is installed (the ``collision``
  extra).

Measurement: position only by default (the tracker sees the reflector's position); ``measurement="pose"``
(CLI ``--measurement pose``) is the variant with a six-degree-of-freedom probe in place of the reflector.
``parameters="auto"`` declares a maximal identifiable subset: 27 parameters with position-only
measurement (the robot's 18, the tracker frame's 6, the reflector offset's 3), 30 with pose measurement
(the tool frame's rotation too).

Units: metres and radians (``deg`` converts).
"""

from pathlib import Path

import optcal as oc
from optcal import deg

UR5_URDF = Path(__file__).with_name("ur5_urdf.py")

# The robot base seen from the tracker (xyz [m], URDF roll-pitch-yaw [rad]): the tracker is then at
# (2.5, 0.3, 0.5) m in the robot's base_link frame, facing the robot.
TRACKER = ((2.5, 0.3, -0.5), (0.0, 0.0, 180 * deg))
REFLECTOR = (0.05, 0.0, 0.03)        # the reflector in the tool0 (flange) frame [m]
REFLECTOR_NORMAL = (0.0, 0.0, 1.0)   # the reflector's axis in the tool0 frame

CELL = oc.Cell(r_min=0.5, r_max=10.0, floor=0.05, cone_half_angle=30 * deg, reflector_normal=REFLECTOR_NORMAL,
               min_separation=5 * deg)


def make_problem(**overrides):
    """The UR5 cell problem; keyword overrides as in ``ur5_urdf.py`` (``measurement="pose"``, ``cell=...``)."""
    fields = {"name": "ur5_cell", "measurement": "position", "tracker": TRACKER, "reflector": REFLECTOR,
              "cell": CELL, "source": __doc__}
    fields.update(overrides)
    return oc.load_problem(UR5_URDF, **fields)
