"""Bad input, tried as an attacker would, over every command.

Each corpus case runs ``optcal.cli.main`` in-process in a fresh directory holding pre-existing output files
of known content, and checks: exit code 2, nothing on stdout, exactly one line on stderr
(``optcal CMD: error: ...``) holding the expected words and no traceback, every pre-existing file byte for
byte unchanged and no file added (no stray temporary, no half-written output).

The classes covered: files that are not UTF-8 text (binary, UTF-16, Latin-1), missing, directories or
unreadable; configuration CSVs matched by name (wrong, duplicate, missing columns, no header, bad cells,
out-of-limit rows); JSON with strings, booleans, NaN or the wrong shape where numbers belong; broken problem
files (not Python, raising, calling sys.exit, returning the wrong thing) and broken URDFs (a loop, a missing
parent link, two roots, an unknown joint type, malformed XML, a tip link not in the tree); numbers out of range
on the command line; outputs naming a directory, a missing directory or the same file twice (nothing
written, not even the other outputs); robots whose numbers overflow, whose links have zero length, whose
declared set is rank deficient, or whose candidate pool would not fit in memory.
"""

import builtins
import hashlib
import json
import os
import time

import numpy as np
import pytest

import optcal as oc
from optcal.cli import main

from reference import TABLE5_DEG

HEADER = "q1_deg,q2_deg,q3_deg,q4_deg"
TABLE5_CSV = HEADER + "\n" + "\n".join(",".join(str(v) for v in row) for row in TABLE5_DEG) + "\n"
SENTINEL = b"pre-existing output: must survive a failed command\n"
OUTPUTS = ("old.json", "old.csv", "old.png", "old.html")

LIM = '<limit lower="-1.5" upper="2.0" effort="1" velocity="1"/>'


def _urdf(joints, links=None):
    """A URDF text: ``joints`` = [(name, type, parent, child)], links default to those named."""
    if links is None:
        links = list(dict.fromkeys(x for _, _, parent, child in joints for x in (parent, child)))
    body = "".join(f'<link name="{n}"/>' for n in links)
    body += "".join(f'<joint name="{j}" type="{t}"><parent link="{p}"/><child link="{c}"/>{LIM}</joint>'
                    for j, t, p, c in joints)
    return f'<?xml version="1.0"?>\n<robot name="r">{body}</robot>\n'


_PROBLEM = """import optcal as oc
from optcal import deg
TABLE = [(0, 0.0, 0, 0.1, 0), (-90 * deg, 0.0, 0, 0.0, 0), (0, {a3}, 0, 0.0, 0), (0, {a4}, 0, 0.0, 0)]
SPEC = oc.ProblemSpec("{name}", TABLE, convention="mdh", limits=(-180 * deg, 180 * deg),
                      removed=("beta1", "d2", "d3", "d4"), grid_step=30 * deg)
make_problem = SPEC.make_problem
"""

PROBLEMS = {
    "exit0.py": "import sys\nsys.exit(0)\n",
    "exit0_make.py": "import sys\ndef make_problem(**kw):\n    sys.exit(0)\n",
    "valueerror.py": "def make_problem(**kw):\n    raise ValueError('no such arm')\n",
    "zerodiv.py": "def make_problem(**kw):\n    return 1 / 0\n",
    "none.py": "def make_problem(**kw):\n    return None\n",
    "attr.py": "make_problem = 42\n",
    "big.py": _PROBLEM.format(name="big", a3="1e308", a4="0.5"),
    "zero.py": _PROBLEM.format(name="zero", a3="0.0", a4="0.0"),
    # the pose set declared for position measurement: alpha4, theta4, beta4 only move the orientation
    "rankdef.py": ("import optcal as oc\nP = oc.load_problem('paper_4dof')\n"
                   "def make_problem(**kw):\n    return P.replace(name='rankdef', measurement='position', n_min=None)\n"),
    # six joints at a 2° grid: 180**6 = 3.4e13 candidates
    "huge.py": ("import optcal as oc\nfrom optcal import deg\n"
                "R = oc.robot_from_table('h', [(0, 0.3, 0, 0.1, 0)] * 6)\n"
                "def make_problem(**kw):\n    return oc.Problem('huge', R, ('a1', 'd1', 'a2'), grid_step=2 * deg)\n"),
    "tinygrid.py": ("import optcal as oc\n"
                    "R = oc.robot_from_table('t', [(0, 0.3, 0, 0.1, 0)])\n"
                    "def make_problem(**kw):\n    return oc.Problem('tinygrid', R, ('a1',), grid_step=1e-9)\n"),
    "rp.py": ("import optcal as oc\nimport numpy as np\n"
              "R = oc.robot_from_table('rp', [(0, 0.3, 0, 0.1, 0), (0, 0.2, 0, 0.0, 0)], kinds=('revolute', 'prismatic'),"
              " limits=[(-np.pi, np.pi), (0.0, 0.5)])\n"
              "def make_problem(**kw):\n    return oc.Problem('rp', R, ('a1', 'd1', 'a2'), measurement='position')\n"),
}

URDFS = {
    "loop.urdf": _urdf([("j1", "revolute", "a", "b"), ("j2", "revolute", "b", "c"), ("j3", "revolute", "a", "c")]),
    "missing_parent.urdf": _urdf([("j1", "revolute", "ghost", "b")], links=["a", "b"]),
    "two_roots.urdf": _urdf([("j1", "revolute", "a", "b"), ("j2", "revolute", "c", "d")]),
    "unknown_type.urdf": _urdf([("j1", "spherical", "a", "b")]),
    "malformed.urdf": '<robot name="r"><link name="a"></robot>',
    "arm.urdf": _urdf([("j1", "revolute", "a", "b"), ("j2", "revolute", "b", "c")]),
    # what urdfdom refuses: an entity, a number Python reads but URDF does not, nesting beyond its parser
    "entity.urdf": _urdf([("j1", "revolute", "a", "b")]).replace(
        '<?xml version="1.0"?>\n', '<?xml version="1.0"?>\n<!DOCTYPE robot [<!ENTITY L "-1.5">]>\n').replace(
        'lower="-1.5"', 'lower="&L;"'),
    "underscore.urdf": _urdf([("j1", "revolute", "a", "b")]).replace('upper="2.0"', 'upper="2.0_0"'),
    "deep.urdf": _urdf([("j1", "revolute", "a", "b")]).replace('<link name="a"/>',
                                                               '<link name="a">' + "<x>" * 200 + "</x>" * 200 + "</link>"),
}


def _binary():
    return b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(range(256))


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Every input file of the corpus, good and bad, in one directory: name -> path."""
    d = tmp_path_factory.mktemp("inputs")
    p4 = oc.load_problem("paper_4dof")
    q = np.radians(TABLE5_DEG)
    meas = oc.simulate_measurements(p4, q, sigma_pos=1e-6, sigma_rot=1e-3, rng=0)
    oc.write_measurements(d / "meas.csv", p4, meas)
    meas_text = (d / "meas.csv").read_text()
    design = {"problem": "paper_4dof", "configurations_deg": TABLE5_DEG}
    truth = {"parameters": {"a1": 0.001, "theta2": 0.002}}
    size = {"problem": "paper_4dof", "sizes": [3, 4, 5], "O1_mean": [0.5, 0.6, 0.65], "O3_mean": [0.1, 0.2, 0.25]}
    rows = TABLE5_CSV.splitlines()
    texts = {
        "configs.csv": TABLE5_CSV,
        "design.json": json.dumps(design),
        "truth.json": json.dumps(truth),
        "size.json": json.dumps(size),
        # configuration CSVs
        "c_empty.csv": "",
        "c_header_only.csv": HEADER + "\n",
        "c_no_header.csv": "\n".join(rows[1:]) + "\n",
        "c_abcd.csv": "a,b,c,d\n" + "\n".join(rows[1:]) + "\n",
        "c_dup.csv": "q1_deg,q1_deg,q3_deg,q4_deg\n" + "\n".join(rows[1:]) + "\n",
        "c_missing_col.csv": "q1_deg,q2_deg,q3_deg\n1,2,3\n",
        "c_extra_col.csv": HEADER + ",q5_deg\n1,2,3,4,5\n",
        "c_ragged.csv": HEADER + "\n1,2,3,4\n1,2,3\n",
        "c_text_cell.csv": HEADER + "\n1,2,abc,4\n",
        "c_empty_cell.csv": HEADER + "\n1,2,,4\n",
        "c_nan.csv": HEADER + "\n1,2,nan,4\n",
        "c_inf.csv": HEADER + "\n1,2,inf,4\n",
        "c_limits.csv": HEADER + "\n0,0,0,0\n0,0,0,200\n",
        "c_two_rows.csv": HEADER + "\n0,0,0,0\n10,20,30,40\n",
        "c_quote.csv": HEADER + '\n1,2,"3,4\n',
        "c_long_field.csv": HEADER + "\n1,2,3," + "4" * 200000 + "\n",
        "c_long_header.csv": "x" * 10000 + "\n1\n",
        "rp_deg.csv": "q1_deg,q2_deg\n0,0.1\n",
        # design JSONs
        "d_strings.json": json.dumps({"configurations_deg": [["1.5", 0, 0, 0]] * 4}),
        "d_bools.json": json.dumps({"configurations_deg": [[True, 0, 0, 0]] * 4}),
        "d_nan.json": '{"configurations_deg": [[NaN, 0, 0, 0], [0, 0, 0, 0], [1, 2, 3, 4]]}',
        "d_ragged.json": json.dumps({"configurations_deg": [[1, 2, 3, 4], [1, 2, 3]]}),
        "d_flat.json": json.dumps({"configurations_deg": [1, 2, 3, 4]}),
        "d_list.json": json.dumps([[1, 2, 3, 4]]),
        "d_none.json": json.dumps({"configurations": TABLE5_DEG}),
        "d_other.json": json.dumps({"problem": "paper_3dof", "configurations_deg": TABLE5_DEG}),
        "d_seed.json": json.dumps({**design, "seed": "zero"}),
        "d_success.json": json.dumps({**design, "success": "false"}),
        "d_limits.json": json.dumps({"configurations_deg": [[0, 0, 0, 400]] * 4}),
        "d_syntax.json": '{"configurations_deg": [[1, 2, 3, 4],}',
        "d_deep.json": "[" * 100000 + "]" * 100000,
        "d_overflow.json": '{"configurations_deg": [[1e999, 0, 0, 0], [0, 0, 0, 0], [1, 2, 3, 4]]}',
        "d_bigint.json": '{"configurations_deg": [[' + "1" * 5000 + ', 0, 0, 0]]}',

        # truth / params JSONs
        "t_strings.json": json.dumps({"parameters": {"a1": "0.001"}}),
        "t_bool.json": json.dumps({"parameters": {"a1": True}}),
        "t_infinity.json": '{"parameters": {"a1": Infinity}}',
        "t_unknown.json": json.dumps({"parameters": {"nope": 1.0}}),
        "t_bigint.json": '{"parameters": {"a1": 1' + "0" * 400 + '}}',
        "t_failed.json": json.dumps({"success": False, "message": "did not converge", "parameters": {"a1": 0.1}}),
        "t_other.json": json.dumps({"problem": "ur5e", "parameters": {"a1": 0.1}}),
        "t_no_params.json": json.dumps({"a1": 0.1}),
        # size JSONs
        "s_strings.json": json.dumps({**size, "O1_mean": ["0.5", "0.6", "0.65"]}),
        "s_other.json": json.dumps({**size, "problem": "paper_3dof"}),
        "s_lengths.json": json.dumps({**size, "O3_mean": [0.1]}),
        # measurement CSVs
        "m_reordered_bad.csv": meas_text.replace("q1_deg", "q9_deg", 1),
        "m_dup.csv": meas_text.replace("q2_deg", "q1_deg", 1),
        "m_no_quat.csv": "\n".join(",".join(l.split(",")[:7]) for l in meas_text.splitlines()) + "\n",
        "m_bad_quat.csv": meas_text.splitlines()[0] + "\n" + "\n".join(
            ",".join(l.split(",")[:7] + ["0.9", "0", "0", "0"]) for l in meas_text.splitlines()[1:]) + "\n",
        "m_two.csv": "\n".join(meas_text.splitlines()[:3]) + "\n",
        "m_limits.csv": meas_text.splitlines()[0] + "\n" + "\n".join(
            ",".join(["200"] + l.split(",")[1:]) for l in meas_text.splitlines()[1:]) + "\n",
        "m_repeated.csv": meas_text.splitlines()[0] + "\n" + (meas_text.splitlines()[1] + "\n") * 10,
        "m_huge.csv": meas_text.splitlines()[0] + "\n" + "\n".join(
            ",".join(l.split(",")[:4] + ["1e308"] + l.split(",")[5:]) for l in meas_text.splitlines()[1:]) + "\n",
    }
    for name, text in {**texts, **PROBLEMS, **URDFS}.items():
        (d / name).write_text(text, encoding="utf-8")
    raw = {
        "binary.csv": _binary(), "binary.json": _binary(), "binary.py": _binary(), "binary.urdf": _binary(),
        "utf16.csv": TABLE5_CSV.encode("utf-16"),
        "utf16le.csv": TABLE5_CSV.encode("utf-16-le"),
        "utf16.json": json.dumps(design).encode("utf-16"),
        "utf16.urdf": URDFS["arm.urdf"].encode("utf-16"),
        "latin1.csv": (HEADER + "\n1,2,3,4 # Prüfstand\n").encode("latin-1"),
        "latin1.json": json.dumps({"title": "Prüfstand", **size}, ensure_ascii=False).encode("latin-1"),
        "m_utf16.csv": meas_text.encode("utf-16"),
        "m_binary.csv": _binary(),
        "passwd.txt": b"root:x:0:0:root:/root:/bin/bash\n",
        "unreadable.csv": TABLE5_CSV.encode(),
        "unreadable.json": json.dumps(design).encode(),
    }
    for name, data in raw.items():
        (d / name).write_bytes(data)
    (d / "adir.py").mkdir()
    (d / "adir.csv").mkdir()
    (d / "afile").write_text("x")
    os.mkfifo(d / "fifo.csv")  # reading it would block for ever
    with open(d / "sparse.csv", "wb") as fh:  # 300 MiB of zeros, no disk space used
        fh.truncate(300 * 2**20)
    return {p.name: p for p in d.iterdir()}


# (id, argv with {placeholders}, expected words in the message)
# Placeholders: {i[NAME]} an input file; {old_json} ... {old_html} pre-existing outputs; {outdir} a
# directory; {missing} a path in a directory that does not exist; {afile_sub} a path below a regular file;
# {long} a name longer than the file system allows.
P4 = "paper_4dof"
CASES = [
    # ---------------------------------------------------------------- info: problems and URDFs
    ("info-unknown", "info no_such_problem", "unknown problem 'no_such_problem'"),
    ("info-passwd", "info {i[passwd.txt]}", "is not a problem file"),
    ("info-etc-passwd", "info /etc/passwd", "is not a problem file"),
    ("info-directory", "info {i[adir.py]}", "is a directory, not a problem file"),
    ("info-missing-py", "info {missing}.py", "problem file not found"),
    ("info-sys-exit-import", "info {i[exit0.py]}", "failed to load: SystemExit"),
    ("info-sys-exit-make", "info {i[exit0_make.py]}", "make_problem failed: SystemExit"),
    ("info-value-error", "info {i[valueerror.py]}", "make_problem failed: ValueError: no such arm"),
    ("info-zero-division", "info {i[zerodiv.py]}", "make_problem failed: ZeroDivisionError"),
    ("info-returns-none", "info {i[none.py]}", "make_problem returned NoneType, not an optcal.Problem"),
    ("info-not-callable", "info {i[attr.py]}", "defines no make_problem"),
    ("info-binary-py", "info {i[binary.py]}", "failed to load"),
    ("info-tiny-grid", "info {i[tinygrid.py]}", "values for one joint, more than 1000000: use a coarser grid_step"),
    ("info-urdf-loop", "info {i[loop.urdf]}", "link 'c' has two parent joints"),
    ("info-urdf-missing-parent", "info {i[missing_parent.urdf]}", "parent link 'ghost' does not exist"),
    ("info-urdf-two-roots", "info {i[two_roots.urdf]}", "several root links (a, c)"),
    ("info-urdf-unknown-type", "info {i[unknown_type.urdf]}", "unknown joint type 'spherical'"),
    ("info-urdf-malformed", "info {i[malformed.urdf]}", "malformed XML"),
    ("info-urdf-tip", "info {i[arm.urdf]}:nowhere", "tip link 'nowhere' is not in the tree"),
    ("info-urdf-entity", "info {i[entity.urdf]}", "a <!DOCTYPE> declaration (DTD, entities) is not part of URDF"),
    ("info-urdf-underscore", "info {i[underscore.urdf]}", "<limit upper='2.0_0' is not a number (a finite ASCII"),
    ("info-urdf-deep", "info {i[deep.urdf]}", "<x> is nested 101 elements deep, deeper than the 100"),
    ("info-urdf-binary", "info {i[binary.urdf]}", "is not UTF-8 text"),
    ("info-urdf-utf16", "info {i[utf16.urdf]}", "is not UTF-8 text (it is UTF-16)"),
    ("info-urdf-missing", "info {missing}.urdf", "URDF file not found"),
    ("info-name-too-long", "info {long}", "file name too long"),
    ("info-path-too-long", "info {long}.py", "file name too long"),
    # ---------------------------------------------------------------- identifiability
    ("identifiability-seed", "identifiability " + P4 + " --seed -1", "argument --seed: value must be at least 0"),
    ("identifiability-seed-text", "identifiability " + P4 + " --seed x", "argument --seed: expected a whole number"),
    ("identifiability-overflow", "identifiability {i[big.py]}", "identification Jacobian is not finite or overflows"),
    ("identifiability-measurement", "identifiability " + P4 + " --measurement sonar", "invalid choice: 'sonar'"),
    ("identifiability-urdf-loop", "identifiability {i[loop.urdf]}", "two parent joints"),
    # ---------------------------------------------------------------- indices: configuration files
    ("indices-missing", "indices " + P4 + " --configs {missing}.csv", "configuration file not found"),
    ("indices-directory", "indices " + P4 + " --configs {i[adir.csv]}", "is a directory, not a configuration file"),
    ("indices-binary", "indices " + P4 + " --configs {i[binary.csv]}", "is not UTF-8 text (it holds binary data"),
    ("indices-utf16", "indices " + P4 + " --configs {i[utf16.csv]}", "is not UTF-8 text (it is UTF-16)"),
    ("indices-utf16-no-bom", "indices " + P4 + " --configs {i[utf16le.csv]}", "is not UTF-8 text (it looks like UTF-16)"),
    ("indices-latin1", "indices " + P4 + " --configs {i[latin1.csv]}", "is not UTF-8 text (byte 0xfc on line 2"),
    ("indices-unreadable", "indices " + P4 + " --configs {i[unreadable.csv]}", "permission denied"),
    ("indices-empty", "indices " + P4 + " --configs {i[c_empty.csv]}", "empty file (expected a header row q1_deg"),
    ("indices-header-only", "indices " + P4 + " --configs {i[c_header_only.csv]}", "no configurations after the header"),
    ("indices-no-header", "indices " + P4 + " --configs {i[c_no_header.csv]}", "the first row must be a header"),
    ("indices-abcd", "indices " + P4 + " --configs {i[c_abcd.csv]}", "unknown column(s) a, b, c, d"),
    ("indices-duplicate", "indices " + P4 + " --configs {i[c_dup.csv]}", "duplicate column(s) q1_deg"),
    ("indices-missing-column", "indices " + P4 + " --configs {i[c_missing_col.csv]}", "missing column(s) q4_deg"),
    ("indices-extra-column", "indices " + P4 + " --configs {i[c_extra_col.csv]}", "unknown column(s) q5_deg"),
    ("indices-ragged", "indices " + P4 + " --configs {i[c_ragged.csv]}", "line 3 has 3 cells, the header has 4"),
    ("indices-text-cell", "indices " + P4 + " --configs {i[c_text_cell.csv]}", "line 2, column q3_deg: 'abc' is not a number"),
    ("indices-empty-cell", "indices " + P4 + " --configs {i[c_empty_cell.csv]}", "column q3_deg: '' is not a number"),
    ("indices-nan", "indices " + P4 + " --configs {i[c_nan.csv]}", "'nan' is not a finite number"),
    ("indices-inf", "indices " + P4 + " --configs {i[c_inf.csv]}", "'inf' is not a finite number"),
    ("indices-out-of-limits", "indices " + P4 + " --configs {i[c_limits.csv]}", "configuration 2: joint q4 = 200° is outside"),
    ("indices-too-few", "indices " + P4 + " --configs {i[c_two_rows.csv]}", "2 configurations give 12 rows, fewer than the 16"),
    ("indices-open-quote", "indices " + P4 + " --configs {i[c_quote.csv]}", "malformed CSV"),
    ("indices-long-field", "indices " + P4 + " --configs {i[c_long_field.csv]}", "malformed CSV (field larger than"),
    ("indices-long-header", "indices " + P4 + " --configs {i[c_long_header.csv]}", "unknown column(s) xxxxxxxx"),
    ("indices-fifo", "indices " + P4 + " --configs {i[fifo.csv]}", "is not a regular file"),
    ("indices-dev-zero", "indices " + P4 + " --configs /dev/zero", "/dev/zero is not a regular file"),
    ("indices-too-large", "indices " + P4 + " --configs {i[sparse.csv]}", "is 300 MiB, larger than the 256 MiB"),
    ("indices-name-too-long", "indices " + P4 + " --configs {long}.csv", "file name too long"),
    ("indices-prismatic-unit", "indices {i[rp.py]} --configs {i[rp_deg.csv]}", "q2 is a prismatic joint: its column is q2_m"),
    ("indices-json-strings", "indices " + P4 + " --configs {i[d_strings.json]}", "configurations_deg[0][0] must be a number, got '1.5'"),
    ("indices-json-bools", "indices " + P4 + " --configs {i[d_bools.json]}", "configurations_deg[0][0] must be a number, got True"),
    ("indices-json-nan", "indices " + P4 + " --configs {i[d_nan.json]}", "NaN is not a JSON number"),
    ("indices-json-ragged", "indices " + P4 + " --configs {i[d_ragged.json]}", "configurations_deg[1] has 3 entries"),
    ("indices-json-flat", "indices " + P4 + " --configs {i[d_flat.json]}", "configurations_deg[0] must be a list of numbers"),
    ("indices-json-list", "indices " + P4 + " --configs {i[d_list.json]}", "a design JSON must be an object"),
    ("indices-json-key", "indices " + P4 + " --configs {i[d_none.json]}", "a 'configurations_deg' list is needed"),
    ("indices-json-problem", "indices " + P4 + " --configs {i[d_other.json]}", "made for problem 'paper_3dof'"),
    ("indices-json-syntax", "indices " + P4 + " --configs {i[d_syntax.json]}", "not valid JSON (Expecting value, line 1"),
    ("indices-json-deep", "indices " + P4 + " --configs {i[d_deep.json]}", "nested too deeply"),
    ("indices-json-overflow", "indices " + P4 + " --configs {i[d_overflow.json]}", "configurations_deg[0][0] must be finite"),
    ("indices-json-bigint", "indices " + P4 + " --configs {i[d_bigint.json]}", "not valid JSON (Exceeds the limit"),
    ("indices-json-binary", "indices " + P4 + " --configs {i[binary.json]}", "is not UTF-8 text"),
    ("indices-json-utf16", "indices " + P4 + " --configs {i[utf16.json]}", "is not UTF-8 text (it is UTF-16)"),
    ("indices-json-unreadable", "indices " + P4 + " --configs {i[unreadable.json]}", "permission denied"),
    ("indices-json-limits", "indices " + P4 + " --configs {i[d_limits.json]}", "joint q4 = 400° is outside its limits"),
    ("indices-overflow", "indices {i[big.py]} --configs {i[configs.csv]}", "identification Jacobian is not finite"),
    # ---------------------------------------------------------------- size
    ("size-sets-0", "size " + P4 + " --sets 0", "argument --sets: value must be at least 1, got 0"),
    ("size-sets-negative", "size " + P4 + " --sets -1", "argument --sets: value must be at least 1, got -1"),
    ("size-threshold-nan", "size " + P4 + " --threshold nan", "argument --threshold: value must be finite"),
    ("size-threshold-2", "size " + P4 + " --threshold 2", "--threshold must be between 0 and 1"),
    ("size-seed", "size " + P4 + " --seed -1", "argument --seed: value must be at least 0"),
    ("size-plot-directory", "size " + P4 + " --plot {outdir}", "it is a directory"),
    ("size-plot-missing-dir", "size " + P4 + " --plot {missing}.png", "does not exist"),
    ("size-plot-below-file", "size " + P4 + " --plot {afile_sub}.png", "is not a directory"),
    ("size-plot-format", "size " + P4 + " --plot {old_html}", "unknown image format 'html'"),
    ("size-vp-sizes", "size " + P4 + " --vp-sizes 5,x", "--vp-sizes must be comma-separated whole numbers"),
    ("size-sets-huge", "size " + P4 + " --sets 99999999999999999999", "n_sets must be at most 10000"),
    ("size-memory", "size {i[huge.py]}", "use a coarser grid_step or a sampled pool"),
    # ---------------------------------------------------------------- design
    ("design-tries-0", "design " + P4 + " --tries 0 --out {old_json}", "argument --tries: value must be at least 1, got 0"),
    ("design-tries-negative", "design " + P4 + " --tries -1", "argument --tries: value must be at least 1, got -1"),
    ("design-seed", "design " + P4 + " --seed -1 --out {old_json}", "argument --seed: value must be at least 0, got -1"),
    ("design-n-poses-0", "design " + P4 + " --n-poses 0", "--n-poses must be a positive number"),
    ("design-n-poses-text", "design " + P4 + " --n-poses ten", "--n-poses must be a whole number"),
    ("design-o1-nan", "design " + P4 + " --o1-min nan", "--o1-min must be finite"),
    ("design-o1-negative", "design " + P4 + " --o1-min -1", "--o1-min must be non-negative"),
    ("design-method", "design " + P4 + " --method best", "argument --method: invalid choice: 'best'"),
    ("design-out-directory", "design " + P4 + " --out {outdir}", "it is a directory"),
    ("design-out-dev-null", "design " + P4 + " --out /dev/null", "it exists and is not a regular file"),
    ("design-out-too-long", "design " + P4 + " --out {long}.json", "file name too long"),
    ("design-csv-missing-dir", "design " + P4 + " --out {old_json} --csv {missing}.csv", "does not exist"),
    ("design-same-file", "design " + P4 + " --out {old_csv} --csv {old_csv}", "--out and --csv name the same file"),
    ("design-pareto-0", "design " + P4 + " --pareto 0", "argument --pareto: value must be at least 1"),
    ("design-pareto-huge", "design " + P4 + " --pareto 99999999999999999999 --out {old_json}", "n_points"),
    ("design-tries-huge", "design " + P4 + " --tries 99999999999999999999 --out {old_json}", "must be at most 1000"),
    ("design-pareto-csv", "design " + P4 + " --pareto 3 --csv {old_csv}", "--csv goes with a single design"),
    ("design-rank-deficient", "design {i[rankdef.py]} --out {old_json}", "redundant: alpha4, theta4, beta4"),
    ("design-zero-links", "design {i[zero.py]} --n-poses 10 --o1-min 0.5 --out {old_json}", "redundant: theta3, theta4"),
    ("design-overflow", "design {i[big.py]} --out {old_json}", "identification Jacobian is not finite"),
    ("design-memory", "design {i[huge.py]} --out {old_json}", "the candidate pool of 'huge' (grid step 2°)"),
    ("design-sys-exit", "design {i[exit0.py]} --out {old_json}", "failed to load: SystemExit"),
    # ---------------------------------------------------------------- codegen
    ("codegen-out-file", "codegen " + P4 + " --out {old_json}", "not a directory"),
    ("codegen-out-missing-parent", "codegen " + P4 + " --out {missing}/pkg", "does not exist"),
    ("codegen-prefix", "codegen " + P4 + " --out {outdir}/pkg --prefix 1abc", "prefix"),
    ("codegen-prefix-long", "codegen " + P4 + " --out {outdir}/pkg --prefix {long}", "is too long"),
    ("codegen-out-too-long", "codegen " + P4 + " --out {outdir}/{long}", "file name too long"),
    ("codegen-params-binary", "codegen " + P4 + " --out {outdir}/pkg --params {i[binary.json]}", "is not UTF-8 text"),
    ("codegen-params-strings", "codegen " + P4 + " --out {outdir}/pkg --params {i[t_strings.json]}", "parameter 'a1' must be a finite number, got '0.001'"),
    ("codegen-params-unknown", "codegen " + P4 + " --out {outdir}/pkg --params {i[t_unknown.json]}", "unknown parameter(s) 'nope'"),
    ("codegen-measurement", "codegen " + P4 + " --out {outdir}/pkg --measurement sonar", "invalid choice"),
    # ---------------------------------------------------------------- identify: measurement CSVs
    ("identify-missing", "identify " + P4 + " --measurements {missing}.csv --out {old_json}", "measurement file not found"),
    ("identify-directory", "identify " + P4 + " --measurements {i[adir.csv]}", "is a directory, not a measurement file"),
    ("identify-binary", "identify " + P4 + " --measurements {i[m_binary.csv]} --out {old_json}", "is not UTF-8 text"),
    ("identify-utf16", "identify " + P4 + " --measurements {i[m_utf16.csv]} --out {old_json}", "is not UTF-8 text (it is UTF-16)"),
    ("identify-latin1", "identify " + P4 + " --measurements {i[latin1.csv]}", "is not UTF-8 text"),
    ("identify-unknown-column", "identify " + P4 + " --measurements {i[m_reordered_bad.csv]} --out {old_json}", "unknown column(s) q9_deg"),
    ("identify-duplicate", "identify " + P4 + " --measurements {i[m_dup.csv]}", "duplicate column(s) q1_deg"),
    ("identify-no-quaternion", "identify " + P4 + " --measurements {i[m_no_quat.csv]}", "a pose problem needs the orientation quaternion"),
    ("identify-bad-quaternion", "identify " + P4 + " --measurements {i[m_bad_quat.csv]}", "not a unit quaternion"),
    ("identify-limits", "identify " + P4 + " --measurements {i[m_limits.csv]} --out {old_json}", "line 2: joint q1 = 200 is outside its limits"),
    ("identify-too-few", "identify " + P4 + " --measurements {i[m_two.csv]} --out {old_json}", "measurements"),
    ("identify-repeated", "identify " + P4 + " --measurements {i[m_repeated.csv]} --out {old_json}", "rank"),
    ("identify-configs-csv", "identify " + P4 + " --measurements {i[configs.csv]}", "missing column(s) x, y, z"),
    ("identify-out-directory", "identify " + P4 + " --measurements {i[meas.csv]} --out {outdir}", "it is a directory"),
    ("identify-out-missing", "identify " + P4 + " --measurements {i[meas.csv]} --out {missing}.json", "does not exist"),
    ("identify-sigma-0", "identify " + P4 + " --measurements {i[meas.csv]} --sigma-pos 0", "argument --sigma-pos: value must be positive"),
    ("identify-sigma-nan", "identify " + P4 + " --measurements {i[meas.csv]} --sigma-rot nan", "argument --sigma-rot: value must be finite"),
    ("identify-sigma-inf", "identify " + P4 + " --measurements {i[meas.csv]} --sigma-pos inf", "argument --sigma-pos: value must be finite"),
    ("identify-f-scale", "identify " + P4 + " --measurements {i[meas.csv]} --f-scale -1", "argument --f-scale: value must be positive"),
    ("identify-sigma-subnormal", "identify " + P4 + " --measurements {i[meas.csv]} --sigma-pos 1e-320 --out {old_json}",
     "is below 1e-12 (no instrument is that precise"),
    ("identify-f-scale-huge", "identify " + P4 + " --measurements {i[meas.csv]} --f-scale 1e308", "f_scale must be at most 1e6"),
    ("identify-rho", "identify " + P4 + " --measurements {i[meas.csv]} --rho-threshold 2", "argument --rho-threshold: value must be at most 1"),
    ("identify-overflow", "identify {i[big.py]} --measurements {i[meas.csv]} --out {old_json}", "not finite"),
    ("identify-huge-position", "identify " + P4 + " --measurements {i[m_huge.csv]} --method lls --out {old_json}",
     "the weighted residuals at the start point overflow"),
    # ---------------------------------------------------------------- measure
    ("measure-truth-out-missing", "measure " + P4 + " --design {i[design.json]} --truth-errors paper --out {old_csv} "
     "--truth-out {missing}.json", "does not exist"),
    ("measure-out-directory", "measure " + P4 + " --design {i[design.json]} --truth-errors paper --out {outdir}", "it is a directory"),
    ("measure-same-file", "measure " + P4 + " --design {i[design.json]} --truth-errors paper --out {old_csv} "
     "--truth-out {old_csv}", "--out and --truth-out name the same file"),
    ("measure-truth-with-out", "measure " + P4 + " --design {i[design.json]} --truth {i[truth.json]} --out {old_csv} "
     "--truth-out {old_json}", "--truth-out goes with --truth-errors"),
    ("measure-sigma-huge", "measure " + P4 + " --design {i[design.json]} --truth-errors paper --sigma-pos 1e308 "
     "--out {old_csv}", "argument --sigma-pos: value must be at most 1"),
    ("measure-sigma-inf", "measure " + P4 + " --design {i[design.json]} --truth-errors paper --sigma-enc inf --out {old_csv}",
     "argument --sigma-enc: value must be finite"),
    ("measure-sigma-rot", "measure " + P4 + " --design {i[design.json]} --truth-errors paper --sigma-rot 10 --out {old_csv}",
     "rotations wrap around"),
    ("measure-angle-error", "measure " + P4 + " --design {i[design.json]} --truth-errors paper --angle-error 1000 "
     "--out {old_csv}", "argument --angle-error: value must be at most 90"),
    ("measure-length-error", "measure " + P4 + " --design {i[design.json]} --truth-errors paper --length-error 1e308 "
     "--out {old_csv}", "argument --length-error: value must be at most 1"),
    ("measure-seed", "measure " + P4 + " --design {i[design.json]} --truth-errors paper --seed -1 --out {old_csv}",
     "argument --seed: value must be at least 0"),
    ("measure-truth-strings", "measure " + P4 + " --design {i[design.json]} --truth {i[t_strings.json]} --out {old_csv}",
     "parameter 'a1' must be a finite number, got '0.001'"),
    ("measure-truth-bool", "measure " + P4 + " --design {i[design.json]} --truth {i[t_bool.json]} --out {old_csv}",
     "parameter 'a1' must be a finite number, got True"),
    ("measure-truth-infinity", "measure " + P4 + " --design {i[design.json]} --truth {i[t_infinity.json]} --out {old_csv}",
     "Infinity is not a JSON number"),
    ("measure-truth-bigint", "measure " + P4 + " --design {i[design.json]} --truth {i[t_bigint.json]} --out {old_csv}",
     "parameter 'a1' must be finite, got an integer of 401 digits"),
    ("measure-truth-failed", "measure " + P4 + " --design {i[design.json]} --truth {i[t_failed.json]} --out {old_csv}",
     "the identification did not succeed"),
    ("measure-truth-other", "measure " + P4 + " --design {i[design.json]} --truth {i[t_other.json]} --out {old_csv}",
     "identified for problem 'ur5e'"),
    ("measure-truth-shape", "measure " + P4 + " --design {i[design.json]} --truth {i[t_no_params.json]} --out {old_csv}",
     "needs a 'parameters' object"),
    ("measure-truth-binary", "measure " + P4 + " --design {i[design.json]} --truth {i[binary.json]} --out {old_csv}",
     "is not UTF-8 text"),
    ("measure-design-strings", "measure " + P4 + " --design {i[d_strings.json]} --truth-errors paper --out {old_csv}",
     "must be a number, got '1.5'"),
    ("measure-design-binary", "measure " + P4 + " --design {i[binary.csv]} --truth-errors paper --out {old_csv}",
     "is not UTF-8 text"),
    ("measure-design-columns", "measure " + P4 + " --design {i[c_abcd.csv]} --truth-errors paper --out {old_csv}",
     "unknown column(s) a, b, c, d"),
    ("measure-overflow", "measure {i[big.py]} --design {i[configs.csv]} --truth-errors paper --out {old_csv}",
     "not finite"),
    # ---------------------------------------------------------------- simulate
    ("simulate-plot-directory", "simulate " + P4 + " --random 10 --runs 2 --plot {outdir}", "it is a directory"),
    ("simulate-plot-missing", "simulate " + P4 + " --random 10 --runs 2 --plot {missing}.png", "does not exist"),
    ("simulate-plot-format", "simulate " + P4 + " --random 10 --runs 2 --plot {old_json}", "unknown image format 'json'"),
    ("simulate-runs-0", "simulate " + P4 + " --random 10 --runs 0 --plot {old_png}", "argument --runs: value must be at least 1, got 0"),
    ("simulate-runs-negative", "simulate " + P4 + " --random 10 --runs -1", "argument --runs: value must be at least 1"),
    ("simulate-seed", "simulate " + P4 + " --random 10 --seed -1", "argument --seed: value must be at least 0"),
    ("simulate-workers-0", "simulate " + P4 + " --random 10 --workers 0", "argument --workers: value must be at least 1"),
    ("simulate-random-0", "simulate " + P4 + " --random 0", "argument --random: value must be at least 1"),
    ("simulate-random-huge", "simulate " + P4 + " --random 1000000 --runs 1 --plot {old_png}", "a random design needs 1 <= n <= 20736"),
    ("simulate-runs-huge", "simulate " + P4 + " --random 10 --runs 99999999999999999999 --plot {old_png}",
     "runs must be at most 1000000"),
    ("simulate-validation", "simulate " + P4 + " --random 10 --n-validation 0", "argument --n-validation: value must be at least 1"),
    ("simulate-sizes", "simulate " + P4 + " --sweep --sizes 5:3 --plot {old_png}", "--sizes must look like"),
    ("simulate-sizes-small", "simulate " + P4 + " --sweep --sizes 1:4 --runs 2 --plot {old_png}",
     "sizes must lie between 3 (the fewest configurations with more rows than the 16 parameters)"),
    ("simulate-random-small", "simulate " + P4 + " --random 2 --runs 2 --plot {old_png}", "fewer than the 16 parameters"),
    ("simulate-nothing", "simulate " + P4 + " --plot {old_png}", "nothing to simulate"),
    ("simulate-designs-binary", "simulate " + P4 + " --designs {i[binary.csv]} --plot {old_png}", "is not UTF-8 text"),
    ("simulate-designs-bools", "simulate " + P4 + " --designs {i[d_bools.json]} --plot {old_png}", "got True"),
    ("simulate-sigma-huge", "simulate " + P4 + " --random 10 --sigma-pos 1e308 --plot {old_png}", "argument --sigma-pos: value must be at most 1"),
    ("simulate-length-error-0", "simulate " + P4 + " --random 10 --runs 2 --length-error 0 --plot {old_png}",
     "length error must be a positive number"),
    ("simulate-memory", "simulate {i[huge.py]} --random 10 --runs 1 --plot {old_png}", "candidate pool of 'huge'"),
    # ---------------------------------------------------------------- report
    ("report-out-directory", "report " + P4 + " --design {i[design.json]} --out {outdir}", "it is a directory"),
    ("report-out-missing", "report " + P4 + " --design {i[design.json]} --out {missing}.html", "does not exist"),
    # ---------------------------------------------------------------- validate
    ("validate-huge-measurement", "validate " + P4 + " --params {i[truth.json]} --measurements {i[m_huge.csv]} "
     "--plot {old_png}", "the measured positions are not finite or farther than 1e+06 m from the base: check the "
     "measurements"),
    ("report-design-missing", "report " + P4 + " --design {missing}.json --out {old_html}", "design file not found"),
    ("report-design-binary", "report " + P4 + " --design {i[binary.json]} --out {old_html}", "is not UTF-8 text"),
    ("report-design-strings", "report " + P4 + " --design {i[d_strings.json]} --out {old_html}", "got '1.5'"),
    ("report-design-seed", "report " + P4 + " --design {i[d_seed.json]} --out {old_html}", "'seed' must be a whole number"),
    ("report-design-success", "report " + P4 + " --design {i[d_success.json]} --out {old_html}", "'success' must be true or false"),
    ("report-design-columns", "report " + P4 + " --design {i[c_dup.csv]} --out {old_html}", "duplicate column(s) q1_deg"),
    ("report-size-latin1", "report " + P4 + " --design {i[design.json]} --size {i[latin1.json]} --out {old_html}", "is not UTF-8 text"),
    ("report-size-strings", "report " + P4 + " --design {i[design.json]} --size {i[s_strings.json]} --out {old_html}",
     "size curves: O1_mean[0] must be a number, got '0.5'"),
    ("report-size-other", "report " + P4 + " --design {i[design.json]} --size {i[s_other.json]} --out {old_html}",
     "made for problem 'paper_3dof'"),
    ("report-size-lengths", "report " + P4 + " --design {i[design.json]} --size {i[s_lengths.json]} --out {old_html}",
     "must be lists of the same length"),
]


def _snapshot(root):
    """Every file below ``root``: relative path -> sha256 (directories as 'dir')."""
    out = {}
    for p in sorted(root.rglob("*")):
        out[str(p.relative_to(root))] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture
def unreadable(inputs, monkeypatch):
    """Make the ``unreadable.*`` inputs unreadable: chmod 000, or (as root, who reads anything) an open()
    that raises PermissionError for them."""
    paths = {str(inputs[n]) for n in ("unreadable.csv", "unreadable.json")}
    if os.geteuid() != 0:
        for p in paths:
            os.chmod(p, 0)
        yield
        for p in paths:
            os.chmod(p, 0o644)
        return
    real_open = builtins.open

    def guarded(file, *args, **kwargs):
        if str(file) in paths:
            raise PermissionError(13, "Permission denied", str(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", guarded)
    yield


@pytest.mark.parametrize("argv, expect", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input(argv, expect, inputs, tmp_path, capsys, monkeypatch, unreadable):
    work = tmp_path / "work"
    work.mkdir()
    for name in OUTPUTS:
        (work / name).write_bytes(SENTINEL)
    (work / "afile").write_text("a regular file\n")
    monkeypatch.chdir(work)  # a default output (report.html) would land here and be caught
    places = {f"old_{n.split('.')[1]}": str(work / n) for n in OUTPUTS}
    places.update(outdir=str(work), missing=str(work / "missing" / "x"), afile_sub=str(work / "afile" / "x"),
                  long="x" * 5000)
    args = [a.format(i=inputs, **places) for a in argv.split()]
    before = _snapshot(work)
    command = args[0]
    code = main(args)
    out, err = capsys.readouterr()
    assert code == 2, (code, err)
    assert out == ""
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert err.startswith(f"optcal {command}: error: "), err
    assert "Traceback" not in err
    assert expect in err, err
    assert _snapshot(work) == before  # outputs untouched, no temporary left, nothing created


def test_corpus_size():
    """At least 80 cases, and every command is attacked."""
    commands = {}
    for case in CASES:
        commands[case[1].split()[0]] = commands.get(case[1].split()[0], 0) + 1
    assert len(CASES) >= 80 and len({c[0] for c in CASES}) == len(CASES)
    assert set(commands) == {"info", "identifiability", "indices", "size", "design", "codegen", "identify",
                             "measure", "simulate", "report", "validate"}


# ------------------------------------------------------------------------------------ lenient input, accepted

def test_bom_and_column_order_are_accepted(inputs, tmp_path, capsys):
    """A UTF-8 BOM (Excel's "CSV UTF-8") is accepted; columns in another order are matched by name."""
    p4 = oc.load_problem("paper_4dof")
    want = np.radians(TABLE5_DEG)
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + TABLE5_CSV.encode())
    np.testing.assert_array_equal(oc.read_configurations(bom, p4), want)
    shuffled = tmp_path / "shuffled.csv"
    shuffled.write_text("q4_deg,q3_deg,q2_deg,q1_deg\n"
                        + "\n".join(",".join(str(v) for v in row[::-1]) for row in TABLE5_DEG) + "\n")
    np.testing.assert_array_equal(oc.read_configurations(shuffled, p4), want)
    # the same configurations with the joints swapped are a different design: different indices
    swapped = tmp_path / "swapped.csv"
    swapped.write_text(shuffled.read_text().replace("q4_deg,q3_deg,q2_deg,q1_deg", HEADER, 1))
    assert not np.array_equal(oc.read_configurations(swapped, p4), want)
    meas_bom = tmp_path / "meas_bom.csv"
    meas_bom.write_bytes(b"\xef\xbb\xbf" + inputs["meas.csv"].read_bytes())
    a = oc.read_measurements(inputs["meas.csv"], p4)
    b = oc.read_measurements(meas_bom, p4)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.position, b.position)


def test_prismatic_columns_round_trip(inputs, tmp_path):
    """Configuration CSVs name a prismatic joint's column ``qj_m`` and hold metres, like measurement CSVs."""
    rp = oc.load_problem(str(inputs["rp.py"]))
    q = np.array([[0.3, 0.25], [-1.0, 0.1], [2.0, 0.4]])
    path = tmp_path / "rp.csv"
    oc.write_configurations_csv(path, rp, q)
    lines = path.read_text().splitlines()
    assert lines[0] == "q1_deg,q2_m" and lines[1].split(",")[1] == "0.25"
    np.testing.assert_allclose(oc.read_configurations(path, rp), q, atol=1e-12)
    meas = oc.simulate_measurements(rp, q)
    oc.write_measurements(tmp_path / "m.csv", rp, meas)
    assert (tmp_path / "m.csv").read_text().splitlines()[0] == "q1_deg,q2_m,x,y,z"


# ------------------------------------------------------------------------------------ the mechanisms

def test_rank_deficient_indices_warn(inputs, tmp_path, capsys):
    """Identical rows: the indices are printed (exit 0) with one warning naming the rank and the distinct count."""
    path = tmp_path / "same.csv"
    path.write_text(HEADER + "\n" + "10,20,30,40\n" * 5)
    assert main(["indices", "paper_4dof", "--configs", str(path)]) == 0
    out, err = capsys.readouterr()
    assert "O1 = " in out
    assert err.count("\n") == 1 and err.startswith("optcal indices: warning: the identification matrix has rank ")
    assert "of 16 (1 distinct configuration of 5)" in err
    assert main(["indices", "paper_4dof", "--configs", str(inputs["configs.csv"])]) == 0
    assert capsys.readouterr().err == ""  # Table 5 is full rank: no warning


def test_zero_length_links_are_refused_in_seconds(inputs, capsys):
    """Zero-length links make theta3, theta4 redundant; design says so up front instead of running for minutes."""
    t = time.perf_counter()
    assert main(["design", str(inputs["zero.py"]), "--quiet"]) == 2
    elapsed = time.perf_counter() - t
    err = capsys.readouterr().err
    assert "not identifiable from this pool: rank 14 of 16; redundant: theta3, theta4" in err
    assert elapsed < 30, elapsed


def test_memory_refusal_says_how_large(monkeypatch):
    """A pool that does not fit half the available memory even without stored Jacobian blocks is refused with
    its size and advice; one that fits only with float32 blocks is stored so (optcal.doe._pool.plan_storage)."""
    from optcal import _checks

    p4 = oc.load_problem("paper_4dof")
    N = 20736
    base = N * (4 * 8 + 96)  # configurations (4 joints) and per-candidate work arrays, bytes
    monkeypatch.setattr(_checks, "available_memory", lambda: int(1.9 * base))
    with pytest.raises(oc.OptcalError) as exc:
        oc.Pool(p4)
    msg = str(exc.value)
    assert "the candidate pool of 'paper_4dof' (grid step 30°) (20 736 configurations x 6 rows x 16 parameters)" in msg
    assert "would take 2.65 MB even with the Jacobian blocks recomputed on every pass" in msg
    assert "more than 50% of the 5.04 MB of memory available; use a coarser grid_step or a sampled pool" in msg
    assert "\n" not in msg
    monkeypatch.setattr(_checks, "available_memory", lambda: int(2.1 * (base + N * 6 * 16 * 4)))
    pool = oc.Pool(p4)
    assert pool.storage == "float32" and pool.J.dtype == np.float32 and pool.J.shape == (20736, 6, 16)
    monkeypatch.setattr(_checks, "available_memory", lambda: int(2.1 * (base + N * 6 * 16 * 8)))
    assert oc.Pool(p4).J.dtype == np.float64
    assert _checks.available_memory.__call__() > 0


def test_available_memory_reads_the_system():
    from optcal import _checks

    avail = _checks.available_memory()
    assert avail is None or 0 < avail < 2**60


def test_write_outputs_is_all_or_nothing(tmp_path, monkeypatch):
    """A failure while writing the second file leaves the first target as it was and no temporary."""
    import optcal.io as oio

    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("old a\n")
    real = os.fdopen
    calls = []

    def failing(fd, *args, **kwargs):
        calls.append(fd)
        if len(calls) == 2:
            os.close(fd)
            raise OSError(28, "No space left on device")
        return real(fd, *args, **kwargs)

    monkeypatch.setattr(os, "fdopen", failing)
    with pytest.raises(oc.OptcalError, match=r"cannot write .*b.txt: no space left on device"):
        oio.write_outputs({a: "new a\n", b: b"new b\n"})
    assert a.read_text() == "old a\n" and sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]
    monkeypatch.setattr(os, "fdopen", real)
    oio.write_outputs({a: "new a\n", b: b"new b\n"})
    assert a.read_text() == "new a\n" and b.read_bytes() == b"new b\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]


class _Stop(KeyboardInterrupt):
    pass


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
@pytest.mark.parametrize("other_thread", [False, True])
def test_write_outputs_signal_between_renames_is_delivered_after_all_of_them(tmp_path, monkeypatch, sig,
                                                                            other_thread):
    """A signal arriving after the first of three renames: every output is new, then the signal acts.

    With another thread running, the kernel may hand the signal to that thread; the handler must still
    wait for the renames.
    """
    import signal
    import threading

    import optcal.io as oio

    signum = getattr(signal, sig)
    paths = [tmp_path / f"out{k}.txt" for k in range(3)]
    for p in paths:
        p.write_text("old\n")
    fired = []

    def handler(signum, frame):
        fired.append(signum)
        raise _Stop()

    real = os.replace
    renamed = []

    def replace_then_signal(src, dst):
        real(src, dst)
        renamed.append(dst)
        if len(renamed) == 1:
            os.kill(os.getpid(), signum)
            time.sleep(0.05)  # time for a handler to run here, as it would on a loaded machine

    previous = signal.signal(signum, handler)
    stop = threading.Event()
    helper = threading.Thread(target=stop.wait, daemon=True)
    if other_thread:
        helper.start()
    monkeypatch.setattr(os, "replace", replace_then_signal)
    try:
        with pytest.raises(_Stop):
            oio.write_outputs({p: "new\n" for p in paths})
    finally:
        signal.signal(signum, previous)
        stop.set()
    assert fired == [signum]  # delivered once, after the block
    assert [p.read_text() for p in paths] == ["new\n"] * 3  # all or nothing: here all
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out0.txt", "out1.txt", "out2.txt"]
    assert signal.getsignal(signum) is previous


def test_write_outputs_refuses_devices_and_follows_links(tmp_path):
    import optcal.io as oio

    with pytest.raises(oc.OptcalError, match="it exists and is not a regular file"):
        oio.write_outputs({"/dev/null": "x"})
    target = tmp_path / "real.txt"
    target.write_text("old\n")
    link = tmp_path / "link.txt"
    link.symlink_to(target)
    oio.write_outputs({link: "new\n"})
    assert link.is_symlink() and target.read_text() == "new\n"


def test_measurements_csv_refuses_non_finite_values():
    p4 = oc.load_problem("paper_4dof")
    meas = oc.simulate_measurements(p4, np.radians(TABLE5_DEG))
    bad = oc.Measurements(q=meas.q, position=np.full_like(meas.position, np.inf), rotation=meas.rotation)
    from optcal.measurements import measurements_csv

    with pytest.raises(oc.OptcalError, match="positions are not finite numbers"):
        measurements_csv(p4, bad)
    with pytest.raises(oc.OptcalError, match="sigma_pos = 1e\\+308 is too large"):
        oc.simulate_measurements(p4, np.radians(TABLE5_DEG), sigma_pos=1e308)


def test_design_json_numbers_must_be_numbers():
    """np.array(..., dtype=float) would turn "1.5" into 1.5 and True into 1.0; the reader refuses both."""
    from optcal.doe import DesignResult

    good = DesignResult.from_dict({"configurations_deg": [[1, 2.5, 3, 4]]})
    np.testing.assert_allclose(good.Q, np.radians([[1, 2.5, 3, 4]]))
    for bad, words in [([["1.5", 0, 0, 0]], "got '1.5'"), ([[False, 0, 0, 0]], "got False"),
                       ([[None, 0, 0, 0]], "got None"), ([[[1], 0, 0, 0]], "got [1]"), ([], "non-empty")]:
        with pytest.raises(oc.OptcalError, match=words.replace("[", r"\[").replace("]", r"\]")):
            DesignResult.from_dict({"configurations_deg": bad})
    with pytest.raises(oc.OptcalError, match="'joint_names' must be a list of 4 names"):
        DesignResult.from_dict({"configurations_deg": [[1, 2, 3, 4]], "joint_names": "q1q2"})
    with pytest.raises(oc.OptcalError, match="'nit' must be a whole number"):
        DesignResult.from_dict({"configurations_deg": [[1, 2, 3, 4]], "nit": "many"})


def test_internal_errors_are_one_line_with_exit_3(monkeypatch, capsys):
    """A bug still gives one line (exit 3), never a traceback; OPTCAL_DEBUG=1 gives the traceback back."""
    import optcal.cli.info as info

    def broken(args):
        raise TypeError("unsupported operand\nsecond line")

    monkeypatch.setattr(info, "run", broken)
    monkeypatch.delenv("OPTCAL_DEBUG", raising=False)
    assert main(["info", "paper_4dof"]) == 3
    err = capsys.readouterr().err
    assert err == ("optcal info: internal error: TypeError: unsupported operand\\nsecond line (please report; "
                   "OPTCAL_DEBUG=1 shows the traceback)\n")
    monkeypatch.setenv("OPTCAL_DEBUG", "1")
    with pytest.raises(TypeError):
        main(["info", "paper_4dof"])


def test_messages_stay_on_one_line(tmp_path, capsys):
    """A file name with a newline or undecodable bytes still gives one line."""
    path = tmp_path / "two\nlines.csv"
    assert main(["indices", "paper_4dof", "--configs", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "two\\nlines.csv" in err
    odd = os.fsdecode(bytes(tmp_path) + b"/caf\xe9.csv")
    assert main(["indices", "paper_4dof", "--configs", odd]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "configuration file not found" in err


def test_entry_point_bad_input_has_no_traceback(inputs, tmp_path):
    """The installed entry point, in a fresh process: a binary design file is one line and exit 2."""
    import subprocess
    import sys

    old = tmp_path / "m.csv"
    old.write_bytes(SENTINEL)
    proc = subprocess.run([sys.executable, "-m", "optcal", "measure", "paper_4dof", "--design",
                           str(inputs["binary.json"]), "--truth-errors", "paper", "--out", str(old)],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and "is not UTF-8 text" in proc.stderr and "Traceback" not in proc.stderr
    assert old.read_bytes() == SENTINEL


def test_embedded_nul_is_one_line(capsys):
    """Only reachable from Python (argv cannot hold NUL), but still one line, not a ValueError."""
    for argv, words in ((["info", "bad\0name"], "unknown problem 'bad\\x00name'"),
                        (["info", "bad\0name.py"], "problem file not found"),
                        (["indices", "paper_4dof", "--configs", "a\0.csv"], "embedded null"),
                        (["design", "paper_4dof", "--out", "a\0.json"], "embedded null")):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and words in err, err


# ------------------------------------------------------------------------------------ files and names from outside

def _one_line_refusal(argv, expect, work, capsys):
    """The test_bad_input checks for one command run in ``work``: exit 2, one stderr line, nothing changed."""
    before = _snapshot(work)
    code = main(argv)
    out, err = capsys.readouterr()
    assert code == 2, (code, err)
    assert out == "" and err.endswith("\n") and err.count("\n") == 1, err
    assert err.startswith(f"optcal {argv[0]}: error: ") and "Traceback" not in err, err
    assert expect in err, err
    assert _snapshot(work) == before
    return err


def test_a_local_problem_never_replaces_a_packaged_one(tmp_path, capsys, monkeypatch):
    """./problems/paper_4dof.py (or one on $OPTCAL_PROBLEMS) is refused naming both files, never executed;
    a local name the package does not have still loads."""
    work = tmp_path / "work"
    (work / "problems").mkdir(parents=True)
    (work / "old.json").write_bytes(SENTINEL)
    marker = tmp_path / "ran"
    (work / "problems" / "paper_4dof.py").write_text(f"open({str(marker)!r}, 'w').write('x')\n"
                                                     f"from optcal import load_problem\n"
                                                     f"make_problem = lambda **kw: load_problem('paper_3dof')\n")
    (work / "problems" / "mine.py").write_text(PROBLEMS["zero.py"].replace('"zero"', '"mine"'))
    monkeypatch.chdir(work)
    import optcal.io as oio

    packaged = oio._REPO_PROBLEMS / "paper_4dof.py"
    err = _one_line_refusal(["info", "paper_4dof"], "problem 'paper_4dof': ", work, capsys)
    assert f"{work / 'problems' / 'paper_4dof.py'} would shadow the packaged problem {packaged}" in err
    assert not marker.exists()
    with pytest.raises(oc.OptcalError, match="would shadow the packaged problem"):
        oc.load_problem("paper_4dof")
    other = tmp_path / "elsewhere"
    other.mkdir()
    (other / "paper_3dof.py").write_text((work / "problems" / "paper_4dof.py").read_text())
    monkeypatch.setenv("OPTCAL_PROBLEMS", str(other))
    _one_line_refusal(["info", "paper_3dof"], f"{other / 'paper_3dof.py'} would shadow the packaged problem", work,
                      capsys)
    assert not marker.exists()
    monkeypatch.delenv("OPTCAL_PROBLEMS")
    (other / "paper_3dof.py").write_bytes((oio._REPO_PROBLEMS / "paper_3dof.py").read_bytes())
    monkeypatch.setenv("OPTCAL_PROBLEMS", str(other))
    assert oc.load_problem("paper_3dof").name == "paper_3dof"  # a byte-identical copy (a checkout): the same code
    monkeypatch.delenv("OPTCAL_PROBLEMS")
    assert oc.load_problem("mine").name == "mine"  # a name of its own: loaded from ./problems
    assert oc.load_problem(str(work / "problems" / "paper_4dof.py")).name == "paper_3dof"  # a path: the user's choice
    assert marker.exists()


def test_names_from_a_urdf_cannot_forge_lines(tmp_path, capsys):
    """Joint, link and robot names with a newline, a tab or another control character are printed escaped: `optcal
    info` prints exactly its own lines (a joint named "j1\\nfixed at nominal: everything" forged one)."""
    lim = '<limit lower="-1.5" upper="2.0" effort="1" velocity="1"/>'
    text = ('<robot name="evil&#10;robot"><link name="a"/><link name="b&#10;URDF forged"/><link name="c"/>'
            f'<joint name="j1&#10;fixed at nominal: everything" type="revolute"><parent link="a"/>'
            f'<child link="b&#10;URDF forged"/><origin xyz="0.1 0 0"/>{lim}</joint>'
            f'<joint name="j2&#9;tab&#x85;&#x2028;" type="revolute"><parent link="b&#10;URDF forged"/><child link="c"/>'
            f'<origin xyz="0.1 0 0"/>{lim}</joint></robot>')
    path = tmp_path / "evil.urdf"
    path.write_text(text)
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert [l for l in lines if l.startswith("fixed at nominal:")] == [lines[-1]]
    assert not any(l.startswith(("URDF forged", "robot\\n")) for l in lines)
    assert "j1\\nfixed at nominal: everything" in out and "b\\nURDF forged" in out and "j2\\ttab\\x85\\u2028" in out
    assert "\t" not in out and "\x85" not in out and "\u2028" not in out
    from optcal import _checks

    assert _checks.printable("a\nb\x1b\u200bc") == "a\\nb\\x1b\\u200bc" and _checks.printable("x" * 10, limit=6) == "xxx..."


@pytest.mark.parametrize("value", ["1e200", "1e308"])
def test_validate_huge_parameters_is_one_line(tmp_path, capsys, monkeypatch, value):
    """Calibrated parameters of 1e200 m: one error line, no numpy overflow warning before it."""
    work = tmp_path / "work"
    work.mkdir()
    (work / "old.png").write_bytes(SENTINEL)
    (work / "p.json").write_text('{"parameters": {"a1": %s, "a2": %s}}' % (value, value))
    (work / "t.json").write_text('{"parameters": {"a1": 0.001}}')
    monkeypatch.chdir(work)
    _one_line_refusal(["validate", "paper_4dof", "--params", "p.json", "--truth", "t.json", "--n", "10", "--plot",
                       "old.png"], "the predicted positions are not finite or farther than 1e+06 m from the base",
                      work, capsys)


def test_a_problem_name_cannot_forge_lines(tmp_path, capsys):
    """A problem file naming its problem "p4\\nforged line": info and validate print it escaped."""
    path = tmp_path / "evil.py"
    path.write_text("import optcal as oc\nP = oc.load_problem('paper_4dof')\n"
                    "def make_problem(**kw):\n    return P.replace(name='p4\\nforged line', **kw)\n")
    truth = tmp_path / "t.json"
    truth.write_text('{"parameters": {"a1": 0.001}}')
    for argv in (["info", str(path)], ["validate", str(path), "--params", str(truth), "--truth", str(truth), "--n", "5"]):
        assert main(argv) == 0
        out = capsys.readouterr().out
        assert "p4\\nforged line" in out and not any(l.startswith("forged line") for l in out.splitlines()), out
