"""optcal: which robot configurations to measure, and the kinematic parameters they identify.

    import optcal as oc
    problem = oc.load_problem("paper_4dof")
    J = problem.model.jacobian_batch(problem.candidates())   # (N, 6, 16), exact
    oc.observability_indices(J[:10])                         # O1 ... O5
"""

from .errors import OptcalError, SolverError
from .problem import CONVENTIONS, MEASUREMENTS, Frame, Joint, Problem, Robot, deg, robot_from_table
from .kinematics import KinematicModel, pose_error, rotation_vector
from .indices import (indices_from_singular_values, information_matrix, lambda_min, log_det,
                      observability_indices, singular_values)
from .identifiability import (IdentifiabilityResult, analyse_identifiability, identifiability_report,
                              identifiable_parameters)
from .urdf import robot_from_urdf
from .problem_spec import ProblemSpec
from .io import list_problems, load_problem, read_configurations
from .codegen import compile_codegen, generate_c
from .identification import IdentificationResult, identify
from .measurements import Measurements, read_measurements, simulate_measurements, write_measurements
from .simulation import simulate_study, size_sweep
from .doe import DesignResult, SizeResult, design, pareto_front, select_size, size_spread

__version__ = "0.1.0"

__all__ = [
    "OptcalError", "SolverError", "CONVENTIONS", "MEASUREMENTS", "Frame", "Joint", "Problem", "Robot", "deg",
    "robot_from_table", "KinematicModel", "pose_error", "rotation_vector", "indices_from_singular_values",
    "information_matrix", "lambda_min", "log_det", "observability_indices", "singular_values",
    "IdentifiabilityResult", "analyse_identifiability", "identifiability_report", "list_problems",
    "load_problem", "read_configurations", "compile_codegen", "generate_c", "__version__",
]
__all__ += ["IdentificationResult", "identify", "Measurements", "read_measurements", "simulate_measurements",
            "write_measurements", "simulate_study", "size_sweep"]
__all__ += ["identifiable_parameters", "robot_from_urdf", "ProblemSpec"]
__all__ += ["DesignResult", "SizeResult", "design", "pareto_front", "select_size", "size_spread"]
