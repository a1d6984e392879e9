"""Input and output: problem loading, configuration files, reading text files, writing outputs.

A facade: the code lives in three modules, one job each, and every name is importable from here as before.

- :mod:`optcal._files`: reading text, JSON and CSV files and writing outputs all or nothing (file
  plumbing, no robot in it);
- :mod:`optcal.columns`: joint columns and units of configuration CSVs (degrees, metres), compensated
  program columns, parameter files;
- :mod:`optcal.loading`: :func:`load_problem`, :func:`list_problems`, :func:`problem_dirs`, URDF problems.

optcal's own modules import from those homes (``tests/test_architecture.py`` keeps the import graph free
of cycles); this module is for users and the command line.
"""

from __future__ import annotations

from ._files import (MAX_INPUT_BYTES, _LINE, _UTF16_32, _check_output, _clip, _is_number,  # noqa: F401
                     _iter_csv_rows, _no_constant, _reason, _umask, atomic_write, atomic_write_bytes, check_output,
                     check_outputs, decode_text, match_columns, read_csv_rows, read_csv_table, read_json, read_text,
                     to_json, write_json, write_outputs)
from .columns import (_fmt, _joints_from_columns, _joints_to_columns, _unit_hints, compensated_columns,  # noqa: F401
                      configurations_csv, joint_columns, read_configurations, read_parameter_file,
                      write_configurations_csv)
from .loading import (_MODULES, _REPO_PROBLEMS, _problem_module, _problem_path, _same_file,  # noqa: F401
                      _urdf_spec, list_problems, load_problem, problem_dirs)

__all__ = ["load_problem", "problem_dirs", "list_problems", "read_configurations", "write_configurations_csv",
           "configurations_csv", "joint_columns", "read_parameter_file", "read_text", "read_json",
           "read_csv_table", "check_output", "write_outputs", "atomic_write", "atomic_write_bytes", "write_json",
           "to_json", "MAX_INPUT_BYTES"]
