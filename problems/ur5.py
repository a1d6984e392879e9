"""Universal Robots UR5 (CB3), vendor standard DH, laser-tracker cell.

References:
    Universal Robots, "DH parameters for calculations of kinematics and dynamics" (support article,
    UR5 row): d1 = 0.089159, a2 = -0.425, a3 = -0.39225, d4 = 0.10915, d5 = 0.09465, d6 = 0.0823 m,
    alpha = pi/2, 0, 0, pi/2, -pi/2, 0.
    The same numbers are in the ROS-Industrial ``ur_description`` URDF (``problems/urdf/ur5.urdf``,
    see ``ur5_urdf.py``): the tests check that both give the same forward kinematics.

Model: standard DH with Hayati's beta (nominal 0; beta2, beta3 for the parallel axes 2, 3, 4), a
tracker-to-base frame and a tool frame whose translation is the reflector; ``parameters="auto"``
declares a maximal identifiable subset (30 parameters with pose, 27 with position-only measurement).

Joint limits: the hardware turns +-360 deg, but angles one turn apart give the same pose, so the base
and the wrists get one turn (-180, 180] deg; the shoulder [-180, 0] deg keeps the upper arm above the
table the arm stands on; the elbow [-160, 160] deg stops short of the forearm folding onto the upper arm.

Candidate grid: 60 deg on base and wrists (6 values each), 45 deg on the shoulder (5), 80 deg on the
elbow (5): 6 * 5 * 5 * 6**3 = 32 400 configurations (kept under 100 000 until sampled pools exist).

Self-collision: checked on the collision meshes of ``problems/urdf/ur5.urdf`` (the URDF twin, same joint
angles), when pinocchio is installed.

Units: metres and radians (``deg`` converts).
"""

from pathlib import Path

import optcal as oc
from optcal import deg

#        theta [rad]  d [m]      a [m]     alpha [rad]
TABLE = [(0.0,        0.089159,  0.0,      90 * deg),
         (0.0,        0.0,      -0.425,     0 * deg),
         (0.0,        0.0,      -0.39225,   0 * deg),
         (0.0,        0.10915,   0.0,      90 * deg),
         (0.0,        0.09465,   0.0,     -90 * deg),
         (0.0,        0.0823,    0.0,       0 * deg)]

LIMITS = [(-180 * deg, 180 * deg), (-180 * deg, 0 * deg), (-160 * deg, 160 * deg),
          (-180 * deg, 180 * deg), (-180 * deg, 180 * deg), (-180 * deg, 180 * deg)]

# The cell: the robot base seen from the laser tracker, from a rough set-up measurement (xyz [m],
# URDF roll-pitch-yaw [rad]); calibration identifies the six base_* corrections to it.
TRACKER = ((1.8, 0.4, -0.6), (0.0, 0.0, 180 * deg))
# The reflector (SMR) nest on the flange, in the flange frame (z along the last axis) [m].
REFLECTOR = (0.05, 0.0, 0.03)

# Self-collision is checked on the URDF twin's collision meshes (``ur5_urdf.py``: same joint angles and zero
# position), where pinocchio is installed (pip install 'optcal[collision]').
CELL = oc.Cell(collision_urdf=Path(__file__).parent / "urdf" / "ur5.urdf")

SPEC = oc.ProblemSpec("ur5", TABLE, convention="dh", limits=LIMITS, tracker=TRACKER, reflector=REFLECTOR,
                      parameters="auto", grid_step=(60 * deg, 45 * deg, 80 * deg, 60 * deg, 60 * deg, 60 * deg),
                      cell=CELL, source=__doc__,
                      design_noise="tracker")  # design: criterion V weighted by the tracker's 0.02 mm + 5 ppm

# make_problem(measurement="position" | parameters=[...] | limits=[...] | grid_step=... | tracker=... | ...)
make_problem = SPEC.make_problem
