"""The paper's 4-DOF robot (Table 2), modified DH / Hayati, full-pose measurement.

Source: "A Novel Optimal Design of Measurement Configurations in Robot Calibration", Table 2
(kinematic parameters), Table 4 (n_L = 3, n_M = 50) and Section 5.2 (joint ranges (-180°, 180°],
30° candidate grid: 12**4 = 20 736 configurations).

Units: lengths in metres, angles in radians (``deg`` converts).

The paper's Table 4 prints m = 15, but Table 2's "-" marks leave 16 parameters, which are jointly
identifiable for pose measurements; we declare those 16.
"""

import optcal as oc
from optcal import deg

# joint: alpha [rad], a [m], theta [rad], d [m], beta [rad]
TABLE = [
    (0 * deg, 0.0, 0 * deg, 0.1, 0 * deg),
    (-90 * deg, 0.0, 0 * deg, 0.0, 0 * deg),
    (0 * deg, 0.5, 0 * deg, 0.0, 0 * deg),
    (0 * deg, 0.5, 0 * deg, 0.0, 0 * deg),
]
REMOVED = ('beta1', 'd2', 'd3', 'd4')  # marked "-" in Table 2: not identified, fixed at nominal

# With position-only measurement (the reflector at the last frame's origin) these declared parameters
# only move the orientation and become unidentifiable (`optcal identifiability paper_4dof --measurement position`).
REMOVED_POSITION = ('alpha4', 'theta4', 'beta4')

SPEC = oc.ProblemSpec("paper_4dof", TABLE, convention="mdh", limits=(-180 * deg, 180 * deg), removed=REMOVED,
                      removed_position=REMOVED_POSITION, grid_step=30 * deg, n_max=50, source=__doc__,
                      design_criterion="O3")  # the paper's method: max O3 (keeps the study reproducible)

# make_problem(measurement="position" | grid_step=15 * deg | limits=[(lo, hi), ...] | parameters=[...] | n_min=...):
# n_min=None gives ceil(m / rows) (paper eq. 8), which is Table 4's n_L for pose measurement.
make_problem = SPEC.make_problem
