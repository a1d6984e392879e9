"""Unimation PUMA 560, standard DH as in Corke's Robotics Toolbox, laser-tracker cell.

References:
    P. Corke, Robotics Toolbox for Python, ``roboticstoolbox/models/DH/Puma560.py`` (standard DH,
    kinematics from P. Corke and B. Armstrong-Helouvry, "A search for consensus among model
    parameters reported for the PUMA 560 robot", ICRA 1994, pp. 1608-1613; joint limits from Wang
    and Chen, IEEE Trans. Robotics and Automation 7(4), 1991): d1 = 0.672 (mounting surface to
    shoulder axis), a2 = 0.4318, d3 = 0.15005, a3 = 0.0203, d4 = 0.4318 m;
    alpha = pi/2, 0, -pi/2, pi/2, -pi/2, 0.

Model: standard DH with Hayati's beta (nominal 0; beta2 for the parallel shoulder and elbow axes), a
tracker-to-base frame and a tool frame whose translation is the reflector; ``parameters="auto"``
declares a maximal identifiable subset (30 parameters with pose, 27 with position-only measurement).

Joint limits: the toolbox's, except joint 6, whose +-266 deg exceed a turn: one turn (-180, 180] deg
gives every pose once.

Candidate grid: 60 deg on every joint: 6 * 5 * 5 * 5 * 4 * 6 = 18 000 configurations (kept under
100 000 until sampled pools exist).

Units: metres and radians (``deg`` converts).
"""

import optcal as oc
from optcal import deg

#        theta [rad]  d [m]     a [m]    alpha [rad]
TABLE = [(0.0,        0.672,    0.0,     90 * deg),
         (0.0,        0.0,      0.4318,   0 * deg),
         (0.0,        0.15005,  0.0203, -90 * deg),
         (0.0,        0.4318,   0.0,     90 * deg),
         (0.0,        0.0,      0.0,    -90 * deg),
         (0.0,        0.0,      0.0,      0 * deg)]

LIMITS = [(-160 * deg, 160 * deg), (-45 * deg, 225 * deg), (-225 * deg, 45 * deg),
          (-110 * deg, 170 * deg), (-100 * deg, 100 * deg), (-180 * deg, 180 * deg)]

# The cell: the robot base seen from the laser tracker (rough set-up measurement, xyz [m], URDF
# roll-pitch-yaw [rad]) and the reflector on the flange, off the last axis, in the flange frame [m].
TRACKER = ((2.0, -0.3, -0.2), (0.0, 0.0, 180 * deg))
REFLECTOR = (0.04, 0.0, 0.06)

SPEC = oc.ProblemSpec("puma560", TABLE, convention="dh", limits=LIMITS, tracker=TRACKER, reflector=REFLECTOR,
                      parameters="auto", grid_step=60 * deg, source=__doc__,
                      design_noise="tracker")  # design: criterion V weighted by the tracker's 0.02 mm + 5 ppm

# make_problem(measurement="position" | parameters=[...] | limits=[...] | grid_step=... | tracker=... | ...)
make_problem = SPEC.make_problem
