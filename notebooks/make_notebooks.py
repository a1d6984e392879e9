"""Write the notebooks in this folder from the cell texts below (nbformat 4, no outputs).

    python notebooks/make_notebooks.py          # rewrite every notebook
    python notebooks/make_notebooks.py --check  # exit 1 if a notebook differs from this script

The notebooks use only optcal's public API and ``problems/``. Each reads ``OPTCAL_NOTEBOOK_QUICK=1``
(set by the test suite) to run with small settings; without it they use the paper's settings and run
in a few minutes.
"""

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

SETUP = '''\
import os
import numpy as np
import optcal as oc

QUICK = os.environ.get("OPTCAL_NOTEBOOK_QUICK") == "1"  # the test suite's small settings
np.set_printoptions(precision=4, suppress=True)'''

TABLE5 = '''\
# Table 5 of the paper: its proposed 10-configuration design for the 4-DOF robot, degrees
TABLE5_DEG = [[143.4, 68, -122, 90], [96, -60, 169.5, -36], [-105, 150, 30, -30], [40, 90, 178, 70],
              [134.4, 180, -60, 180], [90, -60, 70, -144], [148.5, 152, 170, 180], [-92, -40, 165, 0],
              [-90, 180, 180, 180], [148.5, 0, -158, 30]]'''

NOTEBOOKS = {}

# ------------------------------------------------------------------------------------------------
NOTEBOOKS["01_set_size"] = [
    ("md", """\
# 1. How many configurations? Observability against the size of the set (paper Figures 4–6)

For each of the paper's three robots we draw random configuration sets of every size h = n_L … 50 from
the candidate pool (each joint on a 30° grid), compute the observability indices O1 (D-optimality,
(σ1⋯σm)^(1/m)/√n) and O3 (the smallest singular value σm) of each set, and plot them against h.

The paper's observation: **O1 rises and then levels off, O3 keeps rising**. The size n is chosen where
O1 has converged, and O1ˢ, the level it converges to, becomes the lower limit on O1 when the design then
maximises O3. The paper draws one set per size; we average `N_SETS` sets per size so that the curve is
smooth enough for a rule to read n from it (the rule is printed below: the smallest size from which the
mean O1 stays within 5 % of its plateau)."""),
    ("code", SETUP + '''
from optcal.plots import plot_size_curves

N_SETS = 3 if QUICK else 30   # random sets per size (the paper: 1)'''),
    ("code", '''\
results = {}
for name in ["paper_3dof", "paper_4dof", "paper_5dof"]:
    problem = oc.load_problem(name)
    results[name] = size = oc.select_size(problem, n_sets=N_SETS, rng=0)
    print(f"{name}: m = {problem.n_params}, pool {problem.pool_size} configurations, "
          f"h = {problem.n_min}..{problem.n_max}:  n = {size.n},  O1s = {size.o1_min:.4f}")
print()
print(results["paper_4dof"].rule)'''),
    ("md", """\
### 3-DOF robot (Figure 4)
The grey dots are the individual random sets, the blue line their mean; the red dotted lines mark the
selected n and O1ˢ."""),
    ("code", 'plot_size_curves(results["paper_3dof"], title="3-DOF robot")'),
    ("md", """\
### 4-DOF robot (Figure 5)
The paper reads n = 10 and O1ˢ = 0.934 from its Figure 5. With 30 sets per size our rule gives the same
n = 10 and O1ˢ ≈ 0.934 (with `QUICK` settings the curve is noisier and the numbers move a little)."""),
    ("code", 'plot_size_curves(results["paper_4dof"], title="4-DOF robot")'),
    ("md", """\
### 5-DOF robot (Figure 6)
The 5-DOF pool has 12⁵ = 248 832 configurations; O1 levels off lower (about 0.79) and later than for the
smaller robots."""),
    ("code", 'plot_size_curves(results["paper_5dof"], title="5-DOF robot")'),
    ("md", """\
### One draw per size, as in the paper
With a single random set per size the O1 curve is already recognisable, but n read from it depends on
the draw; that is why `optcal size` averages several sets (`--sets`)."""),
    ("code", '''\
single = oc.select_size(oc.load_problem("paper_4dof"), n_sets=1, rng=0)
print(f"one set per size: n = {single.n}, O1s = {single.o1_min:.4f}")
plot_size_curves(single, title="4-DOF robot, one random set per size")'''),
    ("md", """\
**What to look at.** In all three figures O1 climbs steeply over the first few sizes and is flat from
n on, while O3 keeps growing with h (it is a sum-like quantity: more configurations always add
information in the weakest direction). This is the paper's basis for choosing n from O1 and then
optimising O3. The same numbers come from the command line: `optcal size paper_4dof --plot size.png`."""),
]

# ------------------------------------------------------------------------------------------------
NOTEBOOKS["02_o1_vs_o3"] = [
    ("md", """\
# 2. O1 and O3 on the same sets (paper Figures 7–9, V_P of eq. 33)

For the 4-DOF robot, 50 random sets of each size n = 5, 10, 20 are drawn, sorted by O1, and both indices
are plotted for each set. The spread of an index over the 50 sets is measured by

V_P = (O_max − O_min) / O_min × 100 %   (eq. 33).

The paper's point: **the composition of a set changes O3 far more than O1**, and the two are hardly
related, so maximising O1 (classical DETMAX) does not give a good O3."""),
    ("code", SETUP + '''
from optcal.plots import plot_spread

N_SETS = 50   # as in the paper (cheap: one SVD per set)
problem = oc.load_problem("paper_4dof")
spread = oc.size_spread(problem, (5, 10, 20), n_sets=N_SETS, rng=0)'''),
    ("code", '''\
PAPER_VP = {5: (27.9, 224.3), 10: (9.8, 137.2), 20: (7.7, 73.6)}   # quoted in the paper's Section 5.2
print(f"{'n':>3} {'V_P(O1) ours':>13} {'paper':>7} {'V_P(O3) ours':>13} {'paper':>7}  corr(O1, O3)")
for h, s in spread.items():
    r = np.corrcoef(s["O1"], s["O3"])[0, 1]
    print(f"{h:>3} {s['V_P_O1']:>12.1f}% {PAPER_VP[h][0]:>6.1f}% {s['V_P_O3']:>12.1f}% {PAPER_VP[h][1]:>6.1f}%  {r:8.2f}")'''),
    ("md", """\
The table compares our V_P with the values quoted in the paper. V_P is a range statistic over 50 random
draws, so it changes from seed to seed (try another `rng`); the pattern is what carries over: V_P of O3
is several times V_P of O1 at every size, and both shrink as n grows. The correlation column shows that
O1 and O3 of the same set are only loosely related."""),
    ("code", 'plot_spread(spread, title="4-DOF robot: 50 random sets per size, sorted by O1")'),
    ("md", """\
**What to look at.** Top row: the blue O1 curve rises gently (it is sorted), the green O3 curve of the
same sets jumps up and down over a much wider relative range. Bottom row: O3 against O1 is a cloud, not a
line. Hence the paper's design problem (28): maximise O3 subject to O1 ≥ O1ˢ."""),
]

# ------------------------------------------------------------------------------------------------
NOTEBOOKS["03_design_4dof"] = [
    ("md", """\
# 3. Designing the 4-DOF measurement set: proposed vs DETMAX-O1 vs random

The paper's comparison (Section 5.4): n = 10 configurations for the 4-DOF robot, designed by

* **proposed**: modified DETMAX maximising O3 subject to O1 ≥ O1ˢ = 0.934, then set shrinking (here also
  an IPOPT polish off the grid);
* **DETMAX-O1**: classical DETMAX maximising O1 (D-optimality) only;
* **random**: n configurations drawn from the pool.

We also evaluate the paper's own Table 5 configurations with our model."""),
    ("code", SETUP + '''
from optcal.plots import plot_design_indices, plot_design_robot, plot_pareto

N_TRIES = 2 if QUICK else 6        # initial-set tries of the exchange
PARETO_POINTS = 2 if QUICK else 6  # O1s values swept for the Pareto front

problem = oc.load_problem("paper_4dof")
pool = oc.Pool(problem)               # the 20 736 grid configurations and their Jacobian blocks, once
print(problem.name, problem.n_params, "parameters,", problem.pool_size, "candidates")'''),
    ("code", '''\
designs = {
    "proposed": oc.design(problem, 10, 0.934, "proposed", n_tries=N_TRIES, rng=0, pool=pool),
    "DETMAX-O1": oc.design(problem, 10, method="detmax-o1", n_tries=N_TRIES, rng=0, pool=pool),
    "random": oc.design(problem, 10, method="random", rng=0, pool=pool),
}
for name, d in designs.items():
    print(f"{name:10s} success={d.success}  status: {d.status}  ({sum(d.timings.values()):.1f} s)")'''),
    ("code", TABLE5 + '''
q_table5 = np.radians(TABLE5_DEG)
table5 = oc.observability_indices(problem.model.jacobian_batch(q_table5))

PAPER = {"proposed": {"O1": 0.9389, "O3": 1.0827}, "DETMAX-O1": {"O1": 0.8442, "O3": 0.5925},
         "random": {"O1": 0.7270, "O3": 0.4051}, "paper Table 5": {"O1": 0.9389, "O3": 1.0827}}
ours = {name: d.indices for name, d in designs.items()}
ours["paper Table 5"] = table5
print(f"{'design':<14}{'O1 ours':>9}{'O1 paper':>10}{'O3 ours':>9}{'O3 paper':>10}")
for name, idx in ours.items():
    print(f"{name:<14}{idx['O1']:>9.4f}{PAPER[name]['O1']:>10.4f}{idx['O3']:>9.4f}{PAPER[name]['O3']:>10.4f}")'''),
    ("md", """\
**Reading the table.** The paper quotes O1 / O3 = 0.9389 / 1.0827 for its proposed design (Table 5),
0.8442 / 0.5925 for DETMAX-O1 and 0.7270 / 0.4051 for random selection.

* Evaluated with our model, the paper's Table 5 gives **O3 = 1.0827, exactly the quoted value** (so model
  and units agree), but **O1 = 0.909, not 0.9389**, and 0.909 is below the paper's own limit O1ˢ = 0.934.
  Dropping single parameters does not give 0.9389 either: the quoted O1 is not reproducible from the
  published table.
* Our proposed design meets the constraint with O1 = 0.934 exactly (the constraint is active) and reaches
  O3 ≈ 1.06. Table 5 has a larger O3 (1.0827), but only because it does not meet the paper's own
  constraint (its O1 is 0.909 < 0.934); on the Pareto plot below it lies left of the red O1ˢ line, in the
  region where larger O3 is possible.
* Our DETMAX-O1 design has a *higher* O1 than the paper's (it is the D-optimal design: 0.95–0.96 against
  0.8442), with a much lower O3 than the proposed design, as in the paper. Random sets of 10 have
  O1 ≈ 0.83–0.94 here (mean 0.897), above the paper's 0.7270.

The ordering the paper reports holds: in O3, proposed > DETMAX-O1 > random."""),
    ("code", '''plot_design_indices(ours, reference=PAPER, title="4-DOF robot, n = 10: our indices (bars) and the paper's (black)")'''),
    ("md", """\
### Certificate: how far from the best possible?
For designs made of n grid configurations, `optcal` computes upper bounds on O3 and O1 that **no** design
from the pool can exceed (E- and D-certificates, see `optcal.doe.certificate`). The gap between a
design and the bound says how much could still be gained. The proposed design is off the grid (set
shrinking / IPOPT polish), which the bound does not strictly cover; it is still the right yardstick."""),
    ("code", '''\
for name, d in designs.items():
    c = d.certificate
    print(f"{name:10s} O3 = {d.indices['O3']:.4f} <= {c.O3_upper:.4f} (gap {c.O3_gap_percent:5.1f} %)   "
          f"O1 = {d.indices['O1']:.4f} <= {c.O1_upper:.4f} (gap {c.O1_gap_percent:5.1f} %)")
print()
print(designs["proposed"].certificate.note)'''),
    ("md", """\
### The O1–O3 trade-off (beyond the paper)
Raising O1ˢ forces the exchange towards D-optimal sets and lowers the best O3 reachable. `pareto_front`
sweeps O1ˢ between the best-O3 design and the D-optimal design and keeps the non-dominated (O1, O3)
points; the designs above are marked on it. The red dotted line is the paper's O1ˢ = 0.934. The front
is made of grid designs; designs that leave the 30° grid (our proposed one after set shrinking and the
IPOPT polish, the paper's Table 5 with angles such as 143.4° and 169.5°) can lie above it. Table 5 sits
near the front's left end, at O1 ≈ 0.91: it buys its O3 with an O1 below the paper's limit."""),
    ("code", '''\
front = oc.pareto_front(pool.J, 10, n_points=PARETO_POINTS, n_tries=1 if QUICK else 4, rng=0)
for p in front:
    print(f"O1 = {p['O1']:.4f}  O3 = {p['O3']:.4f}")
marks = {**ours}
plot_pareto(front, designs=marks, o1_min=0.934, title="4-DOF robot, n = 10: O1–O3 trade-off on the 30° grid")'''),
    ("md", """\
### What will be measured
The robot drawn in each of the proposed configurations (base at the origin, red square: the end effector,
short red/green/blue lines: its frame). Well-spread, dissimilar poses are what makes σmin large."""),
    ("code", '''plot_design_robot(problem, designs["proposed"].Q, title="proposed design (degrees)")'''),
    ("code", '''\
import tempfile
from pathlib import Path

out = Path(tempfile.mkdtemp(prefix="optcal_nb3_"))
oc.write_json(out / "proposed.json", designs["proposed"].to_dict())        # the file `optcal design --out` writes
oc.write_configurations_csv(out / "proposed.csv", problem, designs["proposed"].Q)
print((out / "proposed.csv").read_text())

oc.write_report(out / "report.html", problem, out / "proposed.json")   # what `optcal report` writes
print("report:", out / "report.html")'''),
    ("md", """\
The same designs come from the command line, e.g.
`optcal design paper_4dof --n-poses 10 --o1-min 0.934 --out proposed.json --csv proposed.csv`,
and `optcal report paper_4dof --design proposed.json --out report.html` turns the JSON into the page
written above (indices, certificate, configuration table and the stick figures), to share."""),
]

# ------------------------------------------------------------------------------------------------
NOTEBOOKS["04_calibration_study"] = [
    ("md", """\
# 4. The calibration study (paper Figures 11–16)

Each *run* of the Monte-Carlo study (paper Figure 10): actual parameters = nominal + errors (0.1° on
angles, 0.01 m on lengths, random signs), simulated measurements of the design's configurations with
encoder and instrument noise, least-squares identification, then

* P_Ω (eq. 34): |identified − actual| / |error| per parameter, in %;
* δ_D (eq. 35): the end-effector position error [mm] on 100 validation configurations.

The paper repeats 500 runs. Set `RUNS = 500` below for the paper's setting (a few minutes); the default
is fewer runs so the notebook finishes quickly.

Noise: the paper's "N(0, 10⁻³), mm and rad" is read as standard deviations (`noise="paper"`:
σ_pos = 10⁻⁶ m, σ_rot = 10⁻³ rad, σ_enc = 10⁻⁸ rad)."""),
    ("code", SETUP + '''
from optcal.plots import plot_accuracy_study, plot_study_distributions, plot_study_typical, plot_sweep

RUNS = 500 if not QUICK else 20          # runs per design (the paper: 500)
SWEEP_RUNS = 100 if not QUICK else 5     # runs per size for Figures 11-12
SWEEP_SIZES = list(range(3, 21)) + [25, 30, 40, 50] if not QUICK else [3, 4, 5, 10, 20]
problem = oc.load_problem("paper_4dof")'''),
    ("md", """\
### Figures 11–12: random designs of growing size
A fresh random design of size n in every run. The errors fall steeply from n = 3 (barely more rows than
parameters) and level off: beyond n ≈ 10 more configurations buy little."""),
    ("code", '''\
sweep = oc.size_sweep(problem, SWEEP_SIZES, runs=SWEEP_RUNS, rng=0)
print(sweep.table())'''),
    ("code", "plot_sweep(sweep)"),
    ("md", """\
### Figures 13–16: the three designs, plus the paper's Table 5
The designs of notebook 3 (same seeds), without the certificates."""),
    ("code", TABLE5 + '''
pool = oc.Pool(problem)
N_TRIES = 2 if QUICK else 6
designs = {
    "proposed": oc.design(problem, 10, 0.934, "proposed", n_tries=N_TRIES, rng=0, pool=pool, certificate="none").Q,
    "DETMAX-O1": oc.design(problem, 10, method="detmax-o1", n_tries=N_TRIES, rng=0, pool=pool, certificate="none").Q,
    "random": oc.design(problem, 10, method="random", rng=0, pool=pool, certificate="none").Q,
    "paper Table 5": np.radians(TABLE5_DEG),
}
study = oc.simulate_study(problem, designs, runs=RUNS, rng=0)
print(study.table())'''),
    ("code", "plot_study_typical(study)"),
    ("code", "plot_study_distributions(study)"),
    ("code", '''\
PAPER_MEAN_DELTA_MM = {"proposed": 0.70, "DETMAX-O1": 1.0, "random": 2.1}   # paper, Figure 13(a)
print(f"{'design':<14}{'O1':>8}{'O3':>8}{'mean dD [mm]':>14}{'paper':>8}{'mean P [%]':>12}")
for d in study.designs:
    s = d.summary()
    paper = PAPER_MEAN_DELTA_MM.get(d.name)
    print(f"{d.name:<14}{d.indices['O1']:>8.4f}{d.indices['O3']:>8.4f}{s['delta_mean']['mean']:>14.4g}"
          f"{'' if paper is None else paper:>8}{s['p_mean']['mean']:>12.3g}")'''),
    ("md", """\
**How this compares with the paper.** The paper reports mean position errors of 0.70 / 1.0 / 2.1 mm
(proposed / DETMAX-O1 / random) from a single typical run. With noise σ_pos = 10⁻⁶ m our errors are a
few micrometres: the absolute values depend entirely on the noise reading, which the paper leaves
ambiguous (`noise="paper-variance"` or `sigma_pos=1e-3` give millimetres). What carries over is the
ordering by design: random designs are the worst, by a factor of about 1.5 in our 500-run study (not 3);
the O1-maximising design is as good as, or slightly better than, the proposed one in δ_D, while the
identification accuracy P_Ω is similar for all designs (the paper also found similar P_Ω in Figure 14).
The paper's Table 5, which has the largest O3 of all, does about as poorly as the random design in δ_D:
in this study a large O3 alone does not predict a small position error.
The box plots (Figures 15–16) show the spread over runs; a single run (Figures 13–14) can rank the
designs differently, which is the paper's own caution."""),
    ("md", """\
### Which design criterion gives the most accurate robot?
The quantity a user cares about is δ_D, the position error after calibration. Its linearised expectation
is the criterion **V** = tr(W M⁻¹): M is the information matrix of the σ-weighted rows (so M⁻¹ is the
covariance of the identified parameters) and W = mean of G_vᵀG_v over validation configurations v (G_v
the position rows of the identification Jacobian), the task space the robot works in. `oc.design(...,
criterion="V")` samples 200 validation configurations inside the joint limits (a different sample from
the study's 100 validation configurations, which come from the grid pool), and every stage (exchange, set
shrinking, IPOPT polish) minimises V; `o1_min` adds the paper's O1 ≥ O1ˢ. **A** = tr(M⁻¹) (σ-weighted) is
the summed parameter variance. Below: designs of the same n = 10, the study at both noise readings, and
paired differences against DETMAX-O1 (run r draws the same actual parameters for every design, so the
standard error of a difference is small)."""),
    ("code", '''\
CRIT_RUNS = 500 if not QUICK else 20
kw = dict(n_tries=N_TRIES, rng=0, pool=pool, certificate="none", shrink=not QUICK, polish=not QUICK)
criteria_designs = {
    "DETMAX-O1": oc.design(problem, 10, method="detmax-o1", **kw),
    "proposed (O3)": oc.design(problem, 10, 0.934, **kw),
    "D": oc.design(problem, 10, 0, criterion="D", **kw),
    "A": oc.design(problem, 10, 0, criterion="A", **kw),
    "V": oc.design(problem, 10, 0, criterion="V", **kw),
    "V, O1>=0.934": oc.design(problem, 10, 0.934, criterion="V", **kw),
}
for name, r in criteria_designs.items():
    c = r.criterion
    print(f"{name:<14} O1 = {r.indices['O1']:.4f}  O3 = {r.indices['O3']:.4f}  {c['name']} ({c['weighting']}) = "
          f"{c['value']:.5g}  weakest: " + ", ".join(p["parameter"] for p in r.weakest_direction["parameters"]))
print("V's predicted RMS position error:", f"{criteria_designs['V'].criterion['predicted_rms_position_mm']:.5f} mm")'''),
    ("code", '''\
criteria_studies = {}
for noise in ("paper", "paper-variance"):
    criteria_studies[f"paper_4dof, {noise}"] = st = oc.simulate_study(
        problem, {k: r.Q for k, r in criteria_designs.items()}, runs=CRIT_RUNS, rng=0, noise=noise)
    print(f"noise {noise!r}:")
    print(st.comparison_table("DETMAX-O1"), end="\\n\\n")'''),
    ("code", 'plot_accuracy_study(criteria_studies, reference="DETMAX-O1")'),
    ("md", """\
**What the 500-run study gives** (`python benchmarks/study_accuracy.py`, seed 0; the same designs as
here; z = paired difference / its standard error). At the `paper` noise (σ_pos = 1 µm) the V design has
mean δ_D = 1.024 ± 0.009 µm, DETMAX-O1 1.033 ± 0.010 µm, the proposed O3 design 1.275 ± 0.014 µm: V is
20 % better than the proposed design (z = −18) but only 0.8 % better than DETMAX-O1, which is not
significant in 500 runs (z = −0.9); D (off the grid) and A are the same as DETMAX-O1 within 1.2 %. With
3000 runs the difference is resolved: V is 1.5 ± 0.4 % better than DETMAX-O1 (z = −4.1). The certificate
says why no design can do much better: over the grid pool, tr(W M⁻¹) ≥ 1.2463e-12 m² (a relaxed-design
lower bound), which the V design (1.2487e-12) reaches to 0.1 % in RMS while DETMAX-O1 is 3.6 % above it:
for this robot the D-optimal design is already nearly V-optimal, and the linearised prediction
(√tr(W M⁻¹) on the study's validation configurations: 1.123 µm for V, 1.145 µm for DETMAX-O1) matches
the simulated RMS error (1.117 / 1.134 µm). At the `paper-variance` reading the encoder noise (10⁻⁴ rad,
not in the σ weights) dominates: all designs but the random one lie within 2 % (in 3000 runs the
polished D design is the best, 1.3 % below DETMAX-O1, and V is level with it), the linear prediction
without it is half the simulated error, and with it (the sandwich covariance of the σ-weighted least
squares) it matches. On the 5-DOF robot and the UR5e the V design beats every paper design (7 % and 17 %
below DETMAX-O1 at the paper noise, see the README; the polished D design is as good on the 5-DOF
robot), and the proposed O3 design is the worst of the three paper designs there: its
unweighted O3 counts rotation rows (σ = 1 mrad) like position rows (σ = 1 µm)."""),
]

# ------------------------------------------------------------------------------------------------
NOTEBOOKS["05_your_own_robot"] = [
    ("md", """\
# 5. Your own robot: formulating a new calibration problem

This notebook walks through a problem that is *not* in the paper: a 4-axis articulated arm (waist,
shoulder, elbow, wrist pitch) with a tool offset, measured by a **laser tracker** (position only, one
reflector on the tool), with **restricted joint ranges** (cables, the floor). Steps:

1. write the robot table (modified DH / Hayati, paper eq. 31), joint limits and tool frame;
2. check which parameters can be identified with position measurements;
3. choose the number of configurations and design them;
4. rehearse the calibration in simulation;
5. export the configurations (CSV, design JSON) and C code for the controller.

To make this a reusable problem file, put the same lines in `problems/my_arm.py` with a
`make_problem(**overrides)` function (see `problems/paper_4dof.py`); then every `optcal` command accepts
`my_arm` as PROBLEM."""),
    ("code", SETUP + '''
import tempfile
from pathlib import Path
from optcal import deg
from optcal.plots import plot_design_robot, plot_size_curves

RUNS = 200 if not QUICK else 10
N_SETS = 20 if not QUICK else 3
OUT = Path(tempfile.mkdtemp(prefix="optcal_my_arm_"))   # where the exported files go'''),
    ("md", """\
### 1. The robot table
Modified DH / Hayati: each link is `rotx(α)·transx(a)·rotz(θ+q)·transz(d)·roty(β)`, SI units. Shoulder,
elbow and wrist axes are parallel, which is exactly where Hayati's β is needed (standard DH,
`convention="dh"`, has no β and its parameters are ill-conditioned for parallel axes). The tool frame
puts the reflector 0.12 m beyond the wrist and 0.03 m off its axis."""),
    ("code", '''\
#        alpha [rad]   a [m]  theta [rad]  d [m]  beta [rad]
TABLE = [(0 * deg,      0.0,   0 * deg,     0.35,  0 * deg),    # waist
         (-90 * deg,    0.05, -90 * deg,    0.0,   0 * deg),    # shoulder
         (0 * deg,      0.40,  90 * deg,    0.0,   0 * deg),    # elbow
         (0 * deg,      0.35,  0 * deg,     0.0,   0 * deg)]    # wrist pitch
LIMITS = [(-170 * deg, 170 * deg), (-60 * deg, 90 * deg), (-120 * deg, 120 * deg), (-120 * deg, 120 * deg)]
robot = oc.robot_from_table("my_arm", TABLE, limits=LIMITS, tool=oc.Frame(x=0.12, y=0.03))
print(robot.n_joints, "joints;", len(robot.parameter_names), "kinematic parameters:")
print(", ".join(robot.parameter_names))'''),
    ("md", """\
### 2. What can a laser tracker identify?
Start from every parameter and let the rank-revealing QR pick a maximal identifiable subset. With position
measurements, parameters that only rotate the tool frame, and combinations along parallel axes, drop out."""),
    ("code", '''\
full = oc.analyse_identifiability(robot, None, "position", rng=0)
print(f"{full.count} parameters, rank {full.rank}")
print("identifiable:", ", ".join(full.identifiable))
print("redundant:   ", ", ".join(full.redundant))'''),
    ("code", '''\
problem = oc.Problem(name="my_arm", robot=robot, parameters=tuple(full.identifiable), measurement="position",
                     grid_step=20 * deg, n_max=40)
check = oc.analyse_identifiability(robot, problem.parameters, "position", rng=1)
assert check.full_rank   # the declared set is identifiable (a different random stack agrees)
print(f"{problem.n_params} declared parameters, {problem.n_rows} rows per configuration, "
      f"n_L = {problem.n_min}; candidate pool: {problem.pool_size} configurations on a 20° grid")'''),
    ("md", """\
### 3. How many configurations, and which?
Random-set O1 against the size (as in notebook 1), then the proposed design at the selected n and O1ˢ."""),
    ("code", '''\
size = oc.select_size(problem, n_sets=N_SETS, rng=0)
print(f"n = {size.n}, O1s = {size.o1_min:.4f}")
plot_size_curves(size, title="my_arm, position only")'''),
    ("code", '''\
proposed = oc.design(problem, size.n, size.o1_min, "proposed", n_tries=2 if QUICK else 6, rng=0)
random_set = oc.design(problem, size.n, method="random", rng=0)
for name, d in (("proposed", proposed), ("random", random_set)):
    c = d.certificate
    print(f"{name:9s} O1 = {d.indices['O1']:.4f}  O3 = {d.indices['O3']:.4g}  "
          f"(certified O3 <= {c['O3_upper']:.4g}, gap {c['O3_gap_percent']:.1f} %)  {d.status}")
print(np.degrees(proposed.Q).round(1))'''),
    ("code", 'plot_design_robot(problem, proposed.Q, title="my_arm: proposed configurations")'),
    ("md", """\
### 4. Rehearse the calibration
First one calibration by hand: the "true" robot differs from the nominal one by 0.1° / 1 mm errors, a
tracker with σ = 20 µm measures the designed configurations, and `oc.identify` recovers the parameters.
Then the Monte-Carlo study compares the proposed design with a random one."""),
    ("code", '''\

p_true = problem.model.nominal + oc.parameter_errors(problem, angle=0.1 * deg, length=1e-3, rng=1)
meas = oc.simulate_measurements(problem, proposed.Q, p_true, sigma_pos=20e-6, rng=2)
oc.write_measurements(OUT / "measurements.csv", problem, meas)        # what the tracker software would export
fit = oc.identify(problem, oc.read_measurements(OUT / "measurements.csv", problem), sigma_pos=20e-6)
print(f"success={fit.success}: {fit.message} | RMS residual {fit.rms_position_mm * 1000:.1f} um")
true_error = (p_true - problem.model.nominal)[problem.param_index]
print(f"{'parameter':<10}{'true error':>12}{'identified':>12}{'std':>10}")
for name, t, e, s in zip(fit.names, true_error, fit.x_error, fit.x_std):
    print(f"{name:<10}{t:>12.3e}{e:>12.3e}{s:>10.1e}")
print("worst |identified - true| / std:", f"{np.max(np.abs(fit.x_error - true_error) / fit.x_std):.1f}")'''),
    ("code", '''\
study = oc.simulate_study(problem, {"proposed": proposed.Q, "random": random_set.Q}, runs=RUNS, rng=0,
                          sigma_pos=20e-6, length_error=1e-3)
print(study.table())'''),
    ("md", """\
### 5. Export
The configurations in degrees for the robot program, the design JSON (input of `optcal report`,
`optcal measure`, `optcal simulate --designs`), and a C99 package of the model (forward kinematics,
prediction, identification Jacobian, Gauss–Newton step) for the controller."""),
    ("code", '''\

oc.write_configurations_csv(OUT / "my_arm_design.csv", problem, proposed.Q)
oc.write_json(OUT / "my_arm_design.json", proposed.to_dict())
c_dir = OUT / "my_arm_c"
oc.generate_c(problem, c_dir, prefix="my_arm", params=fit.p)   # the identified vector
print(sorted(p.name for p in OUT.iterdir()))
print(sorted(p.name for p in c_dir.iterdir()))
print((OUT / "my_arm_design.csv").read_text().splitlines()[:3])'''),
    ("md", """\
`c_dir` now holds `my_arm.c`, `my_arm.h`, `parameters.h` (with the identified vector), a demo and a
Makefile (`make -C <dir>`). The generated code computes exactly the Python model (the test suite checks it
to 1e-12)."""),
]

# ------------------------------------------------------------------------------------------------
NOTEBOOKS["06_industrial_arm"] = [
    ("md", """\
# 6. An industrial arm, end to end: a UR5 and a laser tracker

One calibration from the robot's URDF to the accuracy it reaches, on a Universal Robots UR5
(`problems/urdf/ur5.urdf`) measured by a **laser tracker** that sees **one reflector** on the flange:

1. the problem: the URDF chain, an unknown tracker frame and reflector offset (both identified with
   the robot), the cell (tracker range, the table, the reflector's acceptance cone, self-collision);
2. identifiability: which parameters a position-only tracker can identify;
3. design: which configurations to measure, position-only and, for comparison, with a six-degree-of-freedom
   probe (pose), each with its optimality certificate;
4. the measuring order and a URScript program for the controller;
5. a rehearsal: a "true" robot with realistic errors (0.5 mm on lengths, 0.05° on angles) measured by a
   tracker with 0.02 mm + 5 ppm noise, identification, and the position error on 1000 validation
   configurations before and after calibration.

The same steps on the command line are in the README (*A worked example: a UR5 and a laser tracker*).
`problems/ur5_cell.py` declares the problem in a few lines (modelled on `problems/ur5e_cell.py`)."""),
    ("code", SETUP + """
import tempfile
from pathlib import Path
from optcal.plots import plot_design_robot, plot_plan, plot_validation

# QUICK (the test suite): the grid exchange only, two tries, fewer validation configurations
DESIGN_OPTIONS = dict(shrink=False, polish=False, n_tries=2) if QUICK else {}
N_VALIDATION = 300 if QUICK else 1000
OUT = Path(tempfile.mkdtemp(prefix="optcal_ur5_"))   # where the exported files go"""),
    ("md", """\
### 1. The problem
`ur5_cell` reads the chain `base_link → tool0` from the URDF: every joint keeps its URDF origin and axis
and gets six error parameters (a small translation and rotation of its origin, nominal 0). The base frame
is the tracker-to-robot transform, known only roughly (set-up measurement); the tool frame carries the
reflector, 5 cm off the flange axis. `parameters="auto"` declares a maximal identifiable subset. The cell,
in the robot's base frame: tracker at (2.5, 0.3, 0.5) m with a 0.5–10 m range, the table top at z = 0
(reflector and joint origins at z ≥ 5 cm), the reflector facing the tracker within ±30°, configurations
at least 5° apart, no self-collision on the URDF's meshes (when pinocchio is installed)."""),
    ("code", """\
problem = oc.load_problem("ur5_cell")          # position-only by default
print(f"{problem.name}: {problem.robot.n_joints} joints, {problem.measurement} measurement, "
      f"{problem.n_params} declared parameters")
print("declared:", ", ".join(problem.parameters))
print("cell:", problem.cell.describe(problem))
pool = oc.Pool(problem)
print("candidate pool:", pool.describe())"""),
    ("md", """\
### 2. Identifiability
Rank-revealing QR of the identification Jacobian stacked at random configurations. A position-only
tracker identifies 4R + 2P + 3 = 27 parameters of a 6R arm with base and tool frames: the robot's 18, the
tracker frame's 6 and the reflector offset's 3. The rotation of the tool frame (`tool_rx … tool_rz`) is
invisible to one reflector, and the first joint's errors are absorbed by the tracker frame."""),
    ("code", """\
report = oc.identifiability_report(problem)
d, c = report["declared"], report["complete"]
print(f"declared: {d['count']} parameters, rank {d['rank']}, full rank: {d['full_rank']}")
print(f"complete rank {c['formula']} = {c['rank']}: reached = {c['reached']}")
print("not identifiable (fixed at nominal):", ", ".join(report["full"]["redundant"]))"""),
    ("md", """\
### 3. Design: position-only, and with a pose probe
Size selection (random sets, O1 against the size), then the exchange maximising the problem's default
criterion V (the mean predicted position variance, weighted by the tracker's 0.02 mm + 5 ppm; the paper's
problems keep its max O3) subject to O1 ≥ O1ˢ, set shrinking and the IPOPT polish. The candidate pool is
the problem's grid filtered by the cell: the acceptance cone removes most of it. The certificate bounds O3
(and V) of *every* n-configuration design from that pool; the gap says how far the design can be from the
best one (a design moved off the grid by shrinking and polishing is not covered and may exceed the
bound)."""),
    ("code", """\
def show(name, d):
    c = d.certificate
    covered = "off-grid: not covered" if "off-grid" in c["note"] else "covered"
    print(f"{name}: n = {d.n}, O1 = {d.indices['O1']:.4f} (O1s {d.o1_min:.4f}), O3 = {d.indices['O3']:.4g}; "
          f"certificate O3 <= {c['O3_upper']:.4g}, gap {c['O3_gap_percent']:.1f} % ({covered}); "
          f"{d.n_distinct} distinct; {d.message}")

design_pos = oc.design(problem, rng=0, **DESIGN_OPTIONS)
show("position-only", design_pos)
print("pool:", design_pos.stages["pool"]["description"])"""),
    ("code", """\
problem_pose = oc.load_problem("ur5_cell", measurement="pose")   # a 6-DOF probe instead of the reflector
design_pose = oc.design(problem_pose, rng=0, **DESIGN_OPTIONS)
show("pose", design_pose)
if not QUICK:   # the grid exchange alone, which the certificate covers (QUICK designs are that already)
    show("pose, grid only", oc.design(problem_pose, design_pose.n, design_pose.o1_min, rng=0, shrink=False,
                                      polish=False))"""),
    ("code", 'plot_design_robot(problem, design_pos.Q[:10], title="ur5_cell: the first 10 configurations of the position-only design")'),
    ("md", """\
### 4. The measuring order and the robot program
The order keeps the joints' travel short (nearest-neighbour paths, 2-opt and Or-opt moves), from the home
configuration and back; the URScript program moves through it with `movej` and waits 2 s at each
configuration for the tracker reading. Check the joint zeros and directions of the model against the
controller's before running it on a robot."""),
    ("code", """\
plan = oc.order_plan(problem, design_pos, start="home", return_to_start=True, speeds=30 * oc.deg, rng=0)
print(f"move time at 30 deg/s: {plan.travel_before:.1f} -> {plan.travel_after:.1f} {plan.unit} "
      f"({plan.saving_percent:.0f} % shorter)")
script = oc.export_plan(problem, plan, "urscript")
(OUT / "ur5_plan.script").write_text(script)
print("\\n".join(script.splitlines()[:12]))"""),
    ("code", "plot_plan(plan)"),
    ("md", """\
### 5. A rehearsal: a true robot, a tracker, identification, validation
The "true" robot differs from the nominal one by errors drawn from N(0, 0.5 mm²) on lengths and
N(0, (0.05°)²) on angles, in every declared parameter (the tracker frame and the reflector offset too).
The tracker's noise is the `tracker` preset: σ = 0.02 mm + 5 ppm of the distance per coordinate (about
0.03 mm at 2 m; the reflector is 1.5–3.5 m from the tracker here), encoders 5 µrad. The measurements are written as the tracker software
would export them, read back and identified with each measurement weighted by its own σ."""),
    ("code", """\
p_true = problem.model.nominal + oc.parameter_errors(problem, angle=0.05 * oc.deg, length=0.5e-3,
                                                     distribution="normal", rng=1)
meas = oc.simulate_measurements(problem, plan.Q, p_true, noise="tracker", rng=2)
oc.write_measurements(OUT / "measurements.csv", problem, meas)
fit = oc.identify(problem, oc.read_measurements(OUT / "measurements.csv", problem), noise="tracker")
print(f"{fit.message}; rms residual {fit.rms_position_mm * 1000:.1f} um, s^2 = {fit.s2:.3f}, "
      f"sigma factor {fit.sigma_factor['position']:.2f}; sigma per measurement "
      f"{fit.sigma_position.min() * 1e6:.1f}-{fit.sigma_position.max() * 1e6:.1f} um")
print("warnings:", fit.warnings or "none")
true_error = (p_true - problem.model.nominal)[problem.param_index]
z = (fit.x_error - true_error) / fit.x_std
print(f"identified - true, in standard errors: max |z| = {np.max(np.abs(z)):.2f} over {len(z)} parameters")"""),
    ("code", """\
validation = oc.validate(problem, fit, truth=p_true, n=N_VALIDATION, rng=3)
print(validation.describe())
print(validation.table())"""),
    ("code", "plot_validation(validation)"),
    ("md", """\
The error before calibration (a few millimetres) comes from the parameter errors *and* the rough tracker
frame; after calibration it is a few hundredths of a millimetre, of the order of the tracker's noise
propagated through the identified parameters.

What an engineer has instead of the truth is a second set of measurements at configurations not used by
the identification: validating against them includes the tracker's noise, so the error after
calibration cannot fall below it."""),
    ("code", """\
meas_val = oc.simulate_measurements(problem, validation.q[:100], p_true, noise="tracker", rng=4)
measured = oc.validate(problem, fit, measurements=meas_val)
print(measured.describe())
print(measured.table())"""),    ("md", """\
### 6. Putting the calibration to work: the calibrated model out, a compensated program
The calibrated model goes where robot software reads it: a URDF (the user's `ur5.urdf` with the calibrated
joint origins, the tracker frame and the reflector as named fixed joints). The UR driver's kinematics YAML
needs joints that turn about z; this ROS-Industrial URDF turns four of them about y, so the export refuses
it in one line (a DH or factory-kinematics UR problem such as `ur5e` exports it).

Or the controller keeps its nominal model and the program is compensated offline: every target's joints
corrected so that the calibrated robot reaches, in the robot's base frame, the pose the nominal controller
meant (`frame="base"`, the default: where the tracker stood changes nothing). 50 validation configurations
stand in for a robot program; the true robot's error at them, as programmed and compensated."""),
    ("code", """\
urdf = oc.export_model(problem, fit.p, "urdf", out=OUT / "ur5_calibrated.urdf")
print(f"wrote {urdf['path']}: {urdf['text'].count('<joint ')} joints")
try:
    oc.export_model(problem, fit.p, "ur-yaml")
except oc.OptcalError as exc:
    print("ur-yaml refused:", exc)

program = validation.q[:50]
comp = oc.compensate(problem, fit, program)
print(comp.message)
for label, status, _ in comp.failures(3):
    print(f"  {label}: {status}")
errors = oc.compensation_errors(problem, comp, fit, p_true)
print(f"true robot's position error at the {errors['n']} compensated targets, {errors['frame']}:")
for key in ("uncompensated", "compensated", "model"):
    e = errors[key]["position_mm"]
    print(f"  {key:<14} mean {e['mean']:.4f} mm, max {e['max']:.4f} mm")"""),
]


def notebook(cells):
    out = []
    for kind, text in cells:
        lines = text.splitlines(keepends=True)
        if kind == "md":
            out.append({"cell_type": "markdown", "metadata": {}, "source": lines})
        else:
            out.append({"cell_type": "code", "execution_count": None, "metadata": {}, "outputs": [],
                        "source": lines})
    return {"cells": out,
            "metadata": {"kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
                         "language_info": {"name": "python"}},
            "nbformat": 4, "nbformat_minor": 5}


def render(name):
    nb = notebook(NOTEBOOKS[name])
    for k, cell in enumerate(nb["cells"]):
        cell["id"] = f"{name[:2]}-{k:02d}"
    return json.dumps(nb, indent=1, ensure_ascii=False) + "\n"


def main(argv):
    check = "--check" in argv
    stale = []
    for name in NOTEBOOKS:
        path = HERE / f"{name}.ipynb"
        text = render(name)
        if check:
            if not path.exists() or path.read_text() != text:
                stale.append(path.name)
        else:
            path.write_text(text)
    if stale:
        print("out of date (run python notebooks/make_notebooks.py):", ", ".join(stale))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
