"""The paper's 4-DOF robot (Table 2), modified DH / Hayati, full-pose measurement.

Source: "A Novel Optimal Design of Measurement Configurations in Robot Calibration", Table 2
(kinematic parameters), Table 4 (n_L = 3, n_M = 50) and Section 5.2 (joint ranges (-180°, 180°],
30° candidate grid: 12**4 = 20 736 configurations).

Units: lengths in metres, angles in radians (``deg`` converts).

The paper's Table 4 prints m = 15, but Table 2's "-" marks leave 16 parameters, which are jointly
identifiable for pose measurements (DOMAIN.md, erratum); we declare those 16.
"""

import optcal as oc
from optcal import deg

NAME = "paper_4dof"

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


def make_problem(measurement="pose", grid_step=30 * deg, limits=(-180 * deg, 180 * deg),
                 parameters=None, n_min=None, n_max=50):
    """The problem; keyword overrides give variants.

    ``measurement="position"`` (the declared set then drops REMOVED_POSITION), ``grid_step=15 * deg``,
    ``limits=[(lo, hi), ...]`` (one pair per joint, or one pair for all), ``parameters=[...]``.
    ``n_min=None`` gives ceil(m / rows) (paper eq. 8), which is Table 4's n_L for pose measurement.
    """
    robot = oc.robot_from_table(NAME, TABLE, limits=limits)
    if parameters is None:
        removed = REMOVED + (REMOVED_POSITION if measurement == "position" else ())
        parameters = [p for p in robot.parameter_names if p not in removed]
    return oc.Problem(name=NAME, robot=robot, parameters=tuple(parameters), measurement=measurement,
                      grid_step=grid_step, n_min=n_min, n_max=n_max, source=__doc__.strip())
