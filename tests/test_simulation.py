"""The Monte-Carlo calibration study: reproducibility, worker independence, linear theory, CLI."""

import concurrent.futures
import json

import numpy as np
import pytest

import optcal as oc
from optcal.cli import main
from optcal.plots import plot_study, plot_sweep, save_figure
from optcal.simulation import random_configurations, simulate_study, size_sweep

from reference import TABLE5_DEG


@pytest.fixture(scope="module")
def designs(p4):
    return {"table5": np.radians(TABLE5_DEG), "random": random_configurations(p4, 10, rng=1)}


def _arrays(result):
    return [np.concatenate([getattr(d, k) for k in ("delta_mean", "delta_var", "p_mean", "p_var")])
            for d in result.designs]


def test_same_seed_same_result_with_1_and_2_workers(p4, designs):
    serial = simulate_study(p4, designs, runs=12, rng=7, workers=1, chunk=5)
    parallel = simulate_study(p4, designs, runs=12, rng=7, workers=2, chunk=3)
    with concurrent.futures.ThreadPoolExecutor(2) as ex:
        threaded = simulate_study(p4, designs, runs=12, rng=7, executor=ex, chunk=4)
    for a, b, c in zip(_arrays(serial), _arrays(parallel), _arrays(threaded)):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    np.testing.assert_array_equal(serial.designs[0].typical_delta, parallel.designs[0].typical_delta)
    other = simulate_study(p4, designs, runs=12, rng=8)
    assert not np.array_equal(_arrays(serial)[0], _arrays(other)[0])


def test_ipopt_in_threads(p4, designs):
    """IPOPT solvers are per thread: a thread pool running IPOPT gives the serial result."""
    serial = simulate_study(p4, designs, runs=6, rng=3, method="ipopt")
    with concurrent.futures.ThreadPoolExecutor(2) as ex:
        threaded = simulate_study(p4, designs, runs=6, rng=3, method="ipopt", executor=ex, chunk=1)
    for a, b in zip(_arrays(serial), _arrays(threaded)):
        np.testing.assert_allclose(a, b, rtol=1e-10)
    lls = simulate_study(p4, designs, runs=6, rng=3, method="lls")
    for a, b in zip(_arrays(serial), _arrays(lls)):
        np.testing.assert_allclose(a, b, rtol=1e-2)


def test_noise_free_study_recovers_the_truth(p4, designs):
    res = simulate_study(p4, designs, runs=5, rng=0, noise="none")
    for d in res.designs:
        assert d.failures == 0
        assert np.nanmax(d.delta_mean) < 1e-9  # mm
        assert np.nanmax(d.p_mean) < 1e-6      # %


def test_study_matches_linear_theory(p4, designs):
    """Mean δ_D² and mean P_Ω over runs equal the values predicted from the covariance (σ² (XᵀWX)⁻¹)."""
    runs = 300
    res = simulate_study(p4, designs, runs=runs, rng=11)
    model = p4.model
    Jv = model.jacobian_batch(res.q_validation)[:, :3, :]   # position rows at the validation set
    w = np.array([1 / 1e-6] * 3 + [1 / 1e-3] * 3)            # the 'paper' noise preset
    idx = p4.param_index
    err = np.abs(oc.measurements.parameter_errors(p4, rng=0)[idx])  # sizes (signs do not matter)
    for d in res.designs:
        Xw = (model.jacobian_batch(d.q) * w[None, :, None]).reshape(-1, model.n_params)
        C = np.linalg.inv(Xw.T @ Xw)
        expected_d2 = np.mean(np.einsum("vij,jk,vik->v", Jv, C, Jv)) * 1e6           # mm²
        simulated_d2 = np.mean(d.delta_var + d.delta_mean**2)
        assert simulated_d2 == pytest.approx(expected_d2, rel=0.10)
        expected_p = np.mean(np.sqrt(2 / np.pi) * np.sqrt(np.diag(C)) / err) * 100    # E|N(0, s²)| = s √(2/π)
        assert np.mean(d.p_mean) == pytest.approx(expected_p, rel=0.10)
        assert d.indices["m"] == 16 and d.failures == 0


def test_size_sweep_and_plots(p4, tmp_path):
    sweep = size_sweep(p4, [3, 6, 20], runs=25, rng=2)
    med = [s.summary()["delta_mean"]["median"] for s in sweep.studies]
    assert med[0] > med[1] > med[2]
    assert sum(s.run_success.size for s in sweep.studies) == 75
    data = sweep.to_dict()
    assert data["sizes"] == [3, 6, 20] and len(data["results"]) == 3
    save_figure(plot_sweep(sweep), tmp_path / "sweep.png")
    study = simulate_study(p4, {"a": random_configurations(p4, 10, rng=0)}, runs=5, rng=0)
    save_figure(plot_study(study), tmp_path / "study.png")
    for name in ("sweep.png", "study.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rank_deficient_runs_are_counted_as_failures(p4):
    same = np.tile(np.radians([[10.0, 20, 30, 40]]), (4, 1))
    res = simulate_study(p4, {"degenerate": same}, runs=3, rng=0)
    d = res.designs[0]
    assert d.failures == 3 and np.all(np.isnan(d.delta_mean))
    assert np.isnan(d.summary()["delta_mean"]["mean"])


def test_bad_arguments(p4, designs):
    with pytest.raises(oc.OptcalError, match="runs must be at least 1, got 0"):
        simulate_study(p4, designs, runs=0)
    with pytest.raises(oc.OptcalError, match="unknown noise preset"):
        simulate_study(p4, designs, runs=1, noise="loud")
    with pytest.raises(oc.OptcalError, match="outside its limits"):
        simulate_study(p4, {"x": np.full((10, 4), 4.0)}, runs=1)
    with pytest.raises(oc.OptcalError, match="no designs"):
        simulate_study(p4, {}, runs=1)


# ------------------------------------------------------------------------------------------- CLI


def _design_file(path, q_deg):
    path.write_text(json.dumps({"configurations_deg": q_deg}))
    return path


def test_cli_simulate(tmp_path, capsys):
    a = _design_file(tmp_path / "table5.json", TABLE5_DEG)
    plot = tmp_path / "fig.png"
    assert main(["simulate", "paper_4dof", "--designs", str(a), "--random", "10", "--runs", "8", "--workers", "1",
                 "--plot", str(plot)]) == 0
    text = capsys.readouterr().out
    assert "table5: n = 10, runs = 8" in text and "random-10" in text and "mean δ_D [mm]" in text
    assert plot.read_bytes()[:4] == b"\x89PNG"
    assert main(["simulate", "paper_4dof", "--designs", str(a), "--runs", "4", "--workers", "1", "--json",
                 "--sweep", "--sizes", "3:5", "--seed", "1"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["study"]["designs"][0]["runs"] == 4 and data["study"]["settings"]["sigma_pos"] == 1e-6
    assert [r["n"] for r in data["sweep"]["results"]] == [3, 4, 5]
    # the Python API with the same seed gives the same numbers
    p4 = oc.load_problem("paper_4dof")
    api = simulate_study(p4, {"table5": np.radians(TABLE5_DEG)}, runs=4, rng=1)
    assert data["study"]["designs"][0]["summary"]["delta_mean"]["mean"] == pytest.approx(
        api.designs[0].summary()["delta_mean"]["mean"], rel=1e-12)


def test_cli_simulate_n_validation_and_its_deprecated_spelling(capsys):
    base = ["simulate", "paper_4dof", "--random", "10", "--runs", "2", "--workers", "1", "--json"]
    assert main(base + ["--n-validation", "7"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["study"]["n_validation"] == 7 and out.err == ""
    assert main(base + ["--validation", "6"]) == 0   # the old spelling still works, with a one-line warning
    out = capsys.readouterr()
    assert json.loads(out.out)["study"]["n_validation"] == 6
    assert out.err.count("\n") == 1 and "--validation N is deprecated, use --n-validation N" in out.err


def test_cli_study_json_reads_back(capsys):
    from optcal.simulation import StudyResult

    assert main(["simulate", "paper_4dof", "--random", "10", "--runs", "3", "--n-validation", "5", "--workers", "1",
                 "--json"]) == 0
    back = StudyResult.from_dict(json.loads(capsys.readouterr().out)["study"])
    assert back.runs == 3 and back.q_validation.shape[0] == 5 and back.designs[0].run_success.size == 3


@pytest.mark.parametrize("args, expect", [
    (["--designs", "MISSING.json"], "design file not found"),
    ([], "nothing to simulate"),
    (["--random", "10", "--runs", "0"], "argument --runs: value must be at least 1, got 0"),
    (["--sweep", "--sizes", "5:3"], "--sizes must look like"),
    (["--random", "10", "--noise", "none", "--sigma-rot", "-2"], "argument --sigma-rot: value must be at least 0"),
])
def test_cli_simulate_bad_input(args, expect, tmp_path, capsys):
    plot = tmp_path / "fig.png"
    args = [a.replace("MISSING", str(tmp_path / "missing")) for a in args]
    assert main(["simulate", "paper_4dof", "--workers", "1", "--plot", str(plot)] + args) == 2
    err = capsys.readouterr().err
    assert expect in err and err.count("\n") == 1
    assert not plot.exists()


# ------------------------------------------------------------------------------ workers and chunks


def test_worker_choice_rule():
    from optcal.simulation import _choose_workers, _chunk_size

    # the 200-run study: ~1.4 s of runs against ~1 s per worker start-up -> one process
    assert _choose_workers(1.4, 1.0, 2) == 1
    assert _choose_workers(3.5, 1.0, 2) == 1    # would save 0.75 s: less than another start-up
    assert _choose_workers(5.0, 1.0, 2) == 2    # saves 1.5 s
    assert _choose_workers(14.0, 1.0, 2) == 2   # 2000 runs: 1 + 7 s instead of 14 s
    assert _choose_workers(14.0, 1.0, 1) == 1
    assert _choose_workers(30.0, 1.0, 8) == 8
    assert _chunk_size(0.007, 2000, 2) == 29    # >= 0.2 s of work per task
    assert _chunk_size(0.007, 10, 2) == 5       # but every worker gets a task
    assert _chunk_size(1.0, 100, 2) == 1


def test_auto_workers_and_chunks_do_not_change_results(p4, designs, monkeypatch):
    import optcal._workers as sim   # the engine: where the worker choice reads these names

    serial = simulate_study(p4, designs, runs=40, rng=7, workers=1)
    chosen = []
    choose = sim._choose_workers
    monkeypatch.setattr(sim, "_WORKER_START", 0.0)  # pretend start-up is free: auto picks a pool
    monkeypatch.setattr(sim, "_cpu_times", lambda: None)  # and the (shared) machine idle
    monkeypatch.setattr(sim, "_choose_workers", lambda *a: chosen.append(choose(*a)) or chosen[-1])
    auto = simulate_study(p4, designs, runs=40, rng=7, workers="auto")
    assert chosen == [min(2, sim._available_cpus())]  # (80 runs: the timed ones leave work for the pool)
    with concurrent.futures.ThreadPoolExecutor(2) as ex:
        threaded = simulate_study(p4, designs, runs=40, rng=7, executor=ex)  # chunk from the timed runs
    for a, b, c in zip(_arrays(serial), _arrays(auto), _arrays(threaded)):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    for d_serial, d_auto in zip(serial.designs, auto.designs):
        np.testing.assert_array_equal(d_serial.typical_delta, d_auto.typical_delta)
        np.testing.assert_array_equal(d_serial.typical_p, d_auto.typical_p)
    s1 = size_sweep(p4, [3, 8], runs=6, rng=4, workers=1)
    s2 = size_sweep(p4, [3, 8], runs=6, rng=4, workers="auto", chunk=2)
    for a, b in zip(s1.studies, s2.studies):
        np.testing.assert_array_equal(a.delta_mean, b.delta_mean)


def test_cli_workers_capped_and_checked(capsys):
    args = ["simulate", "paper_4dof", "--random", "10", "--runs", "4", "--json"]
    assert main(args + ["--workers", "1"]) == 0
    one = capsys.readouterr()
    assert main(args + ["--workers", "1000"]) == 0
    capped = capsys.readouterr()
    assert capped.out == one.out and one.err == ""
    assert capped.err.splitlines() == [f"optcal simulate: warning: workers=1000 capped to "
                                       f"{oc.simulation._available_cpus()}, the CPUs available"]
    for bad in ("0", "-3"):
        assert main(args + ["--workers", bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--workers" in err
    assert main(args + ["--workers", "x"]) == 2  # argparse's own error: exit 2, one line
    assert capsys.readouterr().err.count("\n") == 1
