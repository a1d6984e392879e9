"""Universal Robots UR5e (``ur5e.py``) in a laser-tracker cell with its constraints declared.

The robot, model, joint limits and declared parameters are ``ur5e.py``'s; this file adds the cell
(``oc.Cell``, all in the robot base frame, metres and radians):

- the tracker 2.5 m in front of the robot, 0.3 m to the side and 0.5 m above the base (its
  tracker-to-base frame below; the cell takes the tracker position from it);
- the tracker's range 0.5 to 10 m (a typical absolute-distance-meter tracker);
- the robot stands on a table whose top is the base plane z = 0: the reflector and every joint frame
  origin stay at z >= 0.05 m (frame origins lie on the joint axes; the links are about 5 cm thick);
- a 1.5 in. corner-cube reflector with a +-30 deg acceptance angle, its axis along the flange z axis
  (``REFLECTOR_NORMAL``): it must face the tracker within 30 deg;
- configurations of a design at least 5 deg apart in joint space (the default).

The UR5e has no collision URDF among the known ones (example-robot-data ships the UR3/5/10), so
self-collision is not checked here; ``ur5_urdf`` checks it.

Units: metres and radians (``deg`` converts).
"""

from pathlib import Path

import optcal as oc
from optcal import deg

UR5E = Path(__file__).with_name("ur5e.py")

# The robot base seen from the tracker (xyz [m], URDF roll-pitch-yaw [rad]): the tracker is then at
# (2.5, 0.3, 0.5) m in the robot base frame, facing the robot.
TRACKER = ((2.5, 0.3, -0.5), (0.0, 0.0, 180 * deg))
REFLECTOR_NORMAL = (0.0, 0.0, 1.0)   # the reflector's axis in the tool (flange) frame

CELL = oc.Cell(r_min=0.5, r_max=10.0, floor=0.05, cone_half_angle=30 * deg, reflector_normal=REFLECTOR_NORMAL,
               min_separation=5 * deg)


def make_problem(**overrides):
    """The UR5e cell problem; keyword overrides as in ``ur5e.py`` (``measurement="position"``, ``cell=...``)."""
    fields = {"name": "ur5e_cell", "tracker": TRACKER, "cell": CELL, "source": __doc__}
    fields.update(overrides)
    return oc.load_problem(UR5E, **fields)
