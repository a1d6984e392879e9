"""Universal Robots UR5 (CB3) from its URDF, laser-tracker cell: the same cell as ``ur5.py``.

References:
    ``problems/urdf/ur5.urdf``: ROS-Industrial ``ur_description`` (``ur5_robot.urdf`` as shipped by
    example-robot-data 6.0.0; BSD licence, see ``problems/urdf/LICENSE.ur5.md``), the chain from
    ``base_link`` to ``tool0`` (the flange frame of the UR controller).

Model: each joint's URDF origin and axis, with a six-parameter perturbation of every origin
(``x1 ... rz6``, nominal 0), a tracker-to-base frame and a tool frame (origin: the fixed
``wrist_3_link -> tool0`` transform; translation: the reflector); ``parameters="auto"`` declares a
maximal identifiable subset (30 parameters with pose, 27 with position-only measurement).

The URDF's ``base_link`` is turned by 180 deg about z from the controller's base frame (the URDF's
``base`` link, which the DH table of ``ur5.py`` uses), so the tracker frame here is ``ur5.py``'s turned
back by 180 deg: both files describe the same measurements.

Joint limits and grid: as ``ur5.py`` (the URDF allows +-360 deg except the elbow's +-180 deg):
6 * 5 * 5 * 6**3 = 32 400 configurations.

Units: metres and radians (``deg`` converts).
"""

from pathlib import Path

import optcal as oc
from optcal import deg

URDF = Path(__file__).parent / "urdf" / "ur5.urdf"

LIMITS = [(-180 * deg, 180 * deg), (-180 * deg, 0 * deg), (-160 * deg, 160 * deg),
          (-180 * deg, 180 * deg), (-180 * deg, 180 * deg), (-180 * deg, 180 * deg)]

# ur5.py's tracker (yaw 180 deg) composed with base -> base_link (yaw 180 deg): yaw 0.
TRACKER = ((1.8, 0.4, -0.6), (0.0, 0.0, 0.0))
REFLECTOR = (0.05, 0.0, 0.03)  # in the tool0 frame (z along the last axis) [m], as in ur5.py

SPEC = oc.ProblemSpec("ur5_urdf", urdf=URDF, base_link="base_link", tip_link="tool0", limits=LIMITS,
                      tracker=TRACKER, reflector=REFLECTOR, parameters="auto",
                      grid_step=(60 * deg, 45 * deg, 80 * deg, 60 * deg, 60 * deg, 60 * deg), source=__doc__,
                      design_noise="tracker")  # design: criterion V weighted by the tracker's 0.02 mm + 5 ppm

# make_problem(measurement="position" | parameters=[...] | limits=[...] | grid_step=... | tracker=... | ...)
make_problem = SPEC.make_problem
