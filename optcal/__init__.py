"""optcal: which robot configurations to measure, and the kinematic parameters they identify.

    import optcal as oc
    problem = oc.load_problem("paper_4dof")
    J = problem.model.jacobian_batch(problem.candidates())   # (N, 6, 16), exact
    oc.observability_indices(J[:10])                         # O1 ... O5

The public names below are imported on first use (PEP 562), so ``import optcal`` and the command line
start without loading CasADi, SciPy or matplotlib until a command needs them.
"""

import importlib

__version__ = "0.1.0"

# public name -> the module that defines it
_EXPORTS = {
    "errors": ("OptcalError", "SolverError", "WorkerError"),
    "results": ("Result", "STATUS"),
    "conventions": ("CONVENTIONS", "MEASUREMENTS", "deg"),
    "problem": ("Frame", "Joint", "Problem", "Robot", "robot_from_table"),
    "kinematics": ("KinematicModel",),
    "rotations": ("pose_error", "rotation_vector"),
    "indices": ("indices_from_singular_values", "information_matrix", "lambda_min", "log_det",
                "observability_indices", "singular_values", "weak_directions", "weakest_direction"),
    "identifiability": ("IdentifiabilityResult", "analyse_identifiability", "identifiability_report",
                        "identifiable_parameters"),
    "urdf": ("robot_from_urdf",),
    "problem_spec": ("ProblemSpec",),
    "cell": ("Cell",),
    "io": ("list_problems", "load_problem", "read_configurations", "write_configurations_csv", "write_json"),
    "report": ("design_report", "write_report"),
    "codegen": ("compile_codegen", "generate_c"),
    "identification": ("IdentificationResult", "identify"),
    "measurements": ("Measurements", "parameter_errors", "read_measurements", "simulate_measurements",
                     "write_measurements"),
    "simulation": ("StudySettings", "simulate_study", "size_sweep"),
    "validation": ("ValidationResult", "validate"),
    "plan": ("PlanResult", "home_configuration", "order_plan"),
    "compensation": ("CompensationResult", "compensate", "compensation_errors", "measured_errors"),
    "export": ("EXPORTERS", "export_plan", "register_exporter"),
    "model_export": ("export_model", "read_ur_kinematics"),
    "doe": ("Pool", "candidate_pool", "DesignResult", "DesignSettings", "SizeResult", "design", "pareto_front",
            "read_design", "select_size", "size_spread", "validation_configurations"),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_WHERE) + ["__version__"]


def __getattr__(name):
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'optcal' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
