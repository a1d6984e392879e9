"""The paper's 5-DOF robot (Table 3), modified DH / Hayati, full-pose measurement.

Source: "A Novel Optimal Design of Measurement Configurations in Robot Calibration", Table 3
(kinematic parameters), Table 4 (m = 20, n_L = 4, n_M = 50) and Section 5.2 (joint ranges
(-180°, 180°], 30° candidate grid: 12**5 = 248 832 configurations).

Units: lengths in metres, angles in radians (``deg`` converts).
"""

import optcal as oc
from optcal import deg

NAME = "paper_5dof"
N_MIN = 4  # Table 4: n_L

# joint: alpha [rad], a [m], theta [rad], d [m], beta [rad]; "-" in the paper -> not identified
TABLE = [
    (0 * deg, 0.0, 0 * deg, 0.0, 0 * deg),
    (-90 * deg, 0.0, 0 * deg, 0.0, 0 * deg),
    (0 * deg, 0.45, 0 * deg, 0.0, 0 * deg),
    (-90 * deg, 0.02, 0 * deg, 0.5, 0 * deg),
    (90 * deg, 0.0, 0 * deg, 0.0, 0 * deg),
]
REMOVED = ("beta1", "d2", "d3", "beta4", "beta5")  # marked "-" in Table 3
def make_problem(measurement="pose", grid_step=30 * deg, limits=(-180 * deg, 180 * deg),
                 parameters=None, n_min=N_MIN, n_max=50):
    """The problem; keyword overrides give variants (``measurement="position"``, ``grid_step=15 * deg``,
    ``limits=[(lo, hi), ...]`` per joint or one pair for all, ``parameters=[...]``)."""
    robot = oc.robot_from_table(NAME, TABLE, limits=limits)
    if parameters is None:
        parameters = [p for p in robot.parameter_names if p not in REMOVED]
    return oc.Problem(name=NAME, robot=robot, parameters=tuple(parameters), measurement=measurement,
                      grid_step=grid_step, n_min=n_min, n_max=n_max, source=__doc__.strip())
