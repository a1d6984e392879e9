"""Franka Emika Panda (7 axes), vendor modified DH, laser-tracker cell.

References:
    Franka Emika, "Robot and interface specifications" (FCI documentation): modified (Craig) DH,
    a = 0, 0, 0, 0.0825, -0.0825, 0, 0.088 m; d = 0.333, 0, 0.316, 0, 0.384, 0, 0 m;
    alpha = 0, -pi/2, pi/2, pi/2, -pi/2, pi/2, pi/2; flange d = 0.107 m; joint limits
    q1, q3, q5, q7 in [-2.8973, 2.8973], q2 in [-1.7628, 1.7628], q4 in [-3.0718, -0.0698],
    q6 in [-0.0175, 3.7525] rad. The same numbers are in example-robot-data's ``panda.urdf``
    (panda_link0 to panda_link8): the tests check that both give the same forward kinematics.

Model: modified DH / Hayati (``rotx(alpha)·transx(a)·rotz(theta+q)·transz(d)·roty(beta)``, each row
one joint, beta nominal 0), the flange as the tool frame's constant origin (d = 0.107 m along the last
axis), a tracker-to-base frame and the reflector as the tool frame's translation;
``parameters="auto"`` declares a maximal identifiable subset (34 parameters with pose, 31 with
position-only measurement).

Candidate grid: 60 deg on every joint: 6 * 4 * 6 * 3 * 6 * 4 * 6 = 62 208 configurations (larger pools are
sampled: ``--pool sample:N``).

Units: metres and radians (``deg`` converts).
"""

import optcal as oc
from optcal import deg

#        alpha [rad]  a [m]     theta [rad]  d [m]   beta [rad]
TABLE = [(0 * deg,     0.0,     0.0,         0.333,  0.0),
         (-90 * deg,   0.0,     0.0,         0.0,    0.0),
         (90 * deg,    0.0,     0.0,         0.316,  0.0),
         (90 * deg,    0.0825,  0.0,         0.0,    0.0),
         (-90 * deg,  -0.0825,  0.0,         0.384,  0.0),
         (90 * deg,    0.0,     0.0,         0.0,    0.0),
         (90 * deg,    0.088,   0.0,         0.0,    0.0)]

LIMITS = [(-2.8973, 2.8973), (-1.7628, 1.7628), (-2.8973, 2.8973), (-3.0718, -0.0698),
          (-2.8973, 2.8973), (-0.0175, 3.7525), (-2.8973, 2.8973)]

FLANGE = ((0.0, 0.0, 0.107), (0.0, 0.0, 0.0))  # the flange frame after joint 7 (xyz [m], rpy [rad])

# The cell: the robot base seen from the laser tracker (rough set-up measurement, xyz [m], URDF
# roll-pitch-yaw [rad]) and the reflector on the flange, off the last axis, in the flange frame [m].
TRACKER = ((1.5, 0.5, -0.4), (0.0, 0.0, 180 * deg))
REFLECTOR = (0.04, 0.0, 0.02)

SPEC = oc.ProblemSpec("panda", TABLE, convention="mdh", limits=LIMITS, tool=FLANGE, tracker=TRACKER,
                      reflector=REFLECTOR, parameters="auto", grid_step=60 * deg, source=__doc__,
                      design_noise="tracker")  # design: criterion V weighted by the tracker's 0.02 mm + 5 ppm

# make_problem(measurement="position" | parameters=[...] | limits=[...] | grid_step=... | tracker=... | ...)
make_problem = SPEC.make_problem
