"""The paper's 5-DOF robot (Table 3), modified DH / Hayati, full-pose measurement.

Source: "A Novel Optimal Design of Measurement Configurations in Robot Calibration", Table 3
(kinematic parameters), Table 4 (m = 20, n_L = 4, n_M = 50) and Section 5.2 (joint ranges
(-180°, 180°], 30° candidate grid: 12**5 = 248 832 configurations).

Units: lengths in metres, angles in radians (``deg`` converts).
"""

import optcal as oc
from optcal import deg

# joint: alpha [rad], a [m], theta [rad], d [m], beta [rad]
TABLE = [
    (0 * deg, 0.0, 0 * deg, 0.0, 0 * deg),
    (-90 * deg, 0.0, 0 * deg, 0.0, 0 * deg),
    (0 * deg, 0.45, 0 * deg, 0.0, 0 * deg),
    (-90 * deg, 0.02, 0 * deg, 0.5, 0 * deg),
    (90 * deg, 0.0, 0 * deg, 0.0, 0 * deg),
]
REMOVED = ('beta1', 'd2', 'd3', 'beta4', 'beta5')  # marked "-" in Table 3: not identified, fixed at nominal

# With position-only measurement (the reflector at the last frame's origin) these declared parameters
# only move the orientation and become unidentifiable (`optcal identifiability paper_5dof --measurement position`).
REMOVED_POSITION = ('alpha4', 'theta4', 'd4', 'alpha5', 'theta5')

SPEC = oc.ProblemSpec("paper_5dof", TABLE, convention="mdh", limits=(-180 * deg, 180 * deg), removed=REMOVED,
                      removed_position=REMOVED_POSITION, grid_step=30 * deg, n_max=50, source=__doc__,
                      design_criterion="O3")  # the paper's method: max O3 (keeps the study reproducible)

# make_problem(measurement="position" | grid_step=15 * deg | limits=[(lo, hi), ...] | parameters=[...] | n_min=...):
# n_min=None gives ceil(m / rows) (paper eq. 8), which is Table 4's n_L for pose measurement.
make_problem = SPEC.make_problem
