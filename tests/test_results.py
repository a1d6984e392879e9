"""The one result convention: common fields, status table, JSON round trips, read_design."""

import dataclasses
import json

import numpy as np
import pytest

import optcal as oc
from optcal.doe import ExchangeResult, PolishResult, ShrinkResult, SizeResult
from optcal.identification import IdentificationResult
from optcal.io import to_json
from optcal.results import STATUS, Result
from optcal.simulation import DesignStudy, StudyResult, SweepResult


@pytest.mark.parametrize("cls", [oc.DesignResult, SizeResult, ExchangeResult, ShrinkResult, PolishResult,
                                 DesignStudy, StudyResult, SweepResult, IdentificationResult])
def test_every_result_has_the_common_fields(cls):
    assert issubclass(cls, Result)
    names = {f.name for f in dataclasses.fields(cls)}
    assert {"success", "status", "message", "nit"} <= names


def test_status_table_is_validated():
    assert STATUS[0] == "success" and all(code in STATUS for code in (1, -1, -2, -3))
    with pytest.raises(oc.OptcalError, match="unknown status 7"):
        Result(status=7)
    r = Result(status=-3, success=False, message="O1 below O1_min")
    assert r.status_text == STATUS[-3]
    assert Result.from_dict(r.to_dict()) == r
    with pytest.raises(oc.OptcalError, match="unknown field"):
        Result.from_dict({"success": True, "bogus": 1})


@pytest.fixture(scope="module")
def design3():
    problem = oc.load_problem("paper_3dof")
    return problem, oc.design(problem, 6, 0.9, rng=0, n_tries=2, certificate="none")


def test_design_result_round_trip(design3, tmp_path):
    problem, r = design3
    assert r.success and r.status in (0, 1) and r.nit == r.stages["exchange"]["iterations"]
    assert r.n_distinct == 6 and r.settings["n_poses"] == 6 and r.settings["method"] == "proposed"
    path = tmp_path / "d.json"
    path.write_text(to_json(r.to_dict()))
    back = oc.read_design(path, problem)
    assert isinstance(back, oc.DesignResult)
    np.testing.assert_allclose(back.Q, r.Q, rtol=0, atol=1e-12)
    again, stored = back.to_dict(), json.loads(path.read_text())
    np.testing.assert_allclose(again.pop("configurations_deg"), stored.pop("configurations_deg"), rtol=1e-14)
    assert again == stored
    for key in ("success", "status", "message", "nit", "n_distinct", "stages", "settings"):
        assert getattr(back, key) == getattr(r, key), key
    assert back.indices == {k: r.indices[k] for k in ("O1", "O2", "O3", "O4", "O5")}


def test_read_design_refuses_another_problem_and_bad_fields(design3, tmp_path):
    problem, r = design3
    path = tmp_path / "d.json"
    path.write_text(to_json(r.to_dict()))
    with pytest.raises(oc.OptcalError, match="made for problem 'paper_3dof', not 'paper_4dof'"):
        oc.read_design(path, oc.load_problem("paper_4dof"))
    data = r.to_dict()
    data["status"] = "converged"
    path.write_text(to_json(data))
    with pytest.raises(oc.OptcalError, match="'status' must be an integer"):
        oc.read_design(path)
    with pytest.raises(oc.OptcalError, match="not found"):
        oc.read_design(tmp_path / "missing.json")


def test_repeated_configurations_are_counted():
    problem = oc.load_problem("paper_3dof")
    q = problem.candidates()[[3, 3, 100, 3, 100, 900]]
    r = oc.DesignResult(problem=problem.name, method="user", seed=None, n=6, joint_names=problem.joint_names, Q=q,
                        indices=oc.observability_indices(problem.model.jacobian_batch(q)))
    assert r.n_distinct == 3 and r.to_dict()["n_distinct"] == 3


def test_size_result_round_trip():
    size = oc.select_size(oc.load_problem("paper_3dof"), n_sets=2, rng=0)
    data = json.loads(to_json(size.to_dict()))
    assert {"O1_mean", "O3_mean", "n", "O1_min", "sizes", "n_sets"} <= set(data)  # the size-file layout
    back = SizeResult.from_dict(data)
    np.testing.assert_array_equal(back.o1, size.o1)
    assert back.n == size.n and back.o1_min == size.o1_min and back.nit == size.o1.size


def test_design_settings_validate_and_override():
    s = oc.DesignSettings(n_poses=10, o1_min=0.9)
    assert s.replace(method="DETMAX-O1").method == "detmax-o1"
    for bad, message in [({"n_tries": 0}, "n_tries .* at least 1"), ({"method": "greedy"}, "unknown method"),
                         ({"certificate": "maybe"}, "unknown certificate mode"), ({"K": 1.5}, "whole number"),
                         ({"o1_min": -1}, "non-negative"), ({"threshold": 2}, "between 0 and 1"),
                         ({"shrink": "no"}, "True or False"), ({"ipopt_options": [1]}, "ipopt_options")]:
        with pytest.raises(oc.OptcalError, match=message):
            oc.DesignSettings(**bad)
    with pytest.raises(oc.OptcalError, match="unknown design setting"):
        oc.design(oc.load_problem("paper_3dof"), 5, bogus=1)


def test_study_settings_validate():
    assert oc.StudySettings(runs=3).replace(method="ipopt").method == "ipopt"
    for bad, message in [({"runs": 0}, "runs must be at least 1"), ({"noise": "loud"}, "unknown noise preset"),
                         ({"weighting": "x"}, "unknown weighting"), ({"n_validation": True}, "whole number")]:
        with pytest.raises(oc.OptcalError, match=message):
            oc.StudySettings(**bad)


def test_identification_result_round_trip(p4):
    from optcal.identification import IdentificationResult

    q = p4.candidates()[::2001][:10]
    p_true = p4.model.nominal.copy()
    p_true[p4.param_index] += 1e-3
    meas = oc.simulate_measurements(p4, q, p_true, sigma_pos=1e-6, sigma_rot=1e-4, rng=0)
    res = oc.identify(p4, q, meas, method="lls", sigma_rot=1e-4)
    assert isinstance(res, Result) and res.success and res.status == 0 and res.nit >= 1
    data = json.loads(to_json(res.to_dict()))
    back = IdentificationResult.from_dict(data)
    np.testing.assert_allclose(back.x, res.x, rtol=0, atol=0)
    np.testing.assert_allclose(back.cov, res.cov, rtol=1e-15)
    assert back.to_dict() == data and back.residuals is None


# --- every Result subclass: JSON round trip, the common fields, a short repr -----------------------------

def _import_all_modules():
    import importlib
    import pkgutil

    for info in pkgutil.walk_packages(oc.__path__, "optcal."):
        if not info.name.endswith("__main__"):
            importlib.import_module(info.name)


def _subclasses(cls):
    for sub in cls.__subclasses__():
        yield sub
        yield from _subclasses(sub)


_import_all_modules()
_RESULT_CLASSES = sorted(set(_subclasses(Result)), key=lambda c: f"{c.__module__}.{c.__name__}")

# fields a class's own JSON layout documents as not stored (they come back as None)
_NOT_STORED = {"IdentificationResult": {"residuals", "jac"}}


_BY_NAME = {"sizes": np.array([5, 6, 7]), "order": (2, 0, 1), "indices": np.array([4, 1, 2])}


def _value(name, annotation, rng):
    """A synthetic value of a field from its (string) annotation."""
    text = str(annotation)
    if name in _BY_NAME:
        return _BY_NAME[name]
    if "ndarray" in text:
        return rng.normal(size=(3, 2))
    for kind, value in (("dict", {"a": 1.5, "b": "x"}), ("list", ["a", "b"]), ("tuple", ("q1", "q2")),
                        ("bool", True), ("int", 3), ("float", 0.25), ("str", f"{name} text")):
        if text.startswith(kind):
            return value
    raise AssertionError(f"no synthetic value for {name}: {annotation}")


def _certificate():
    from optcal.doe.certificate import Certificate

    return Certificate(O3_upper=0.5, O3_upper_nmax=0.6, O3_gap_percent=1.0, O1_upper=0.7, O1_gap_percent=2.0,
                       O3_relaxed={"O3_relaxed": 0.49, "iterations": 3}, pool="a pool", mode="quick",
                       covers={"O3_upper": "O3 over the pool"}, note="a note")


def _design_study(rng, q=True):
    from optcal.simulation import DesignStudy

    runs = 4
    return DesignStudy(name="d", q=rng.uniform(-1, 1, size=(5, 2)) if q else None, n=5,
                       delta_mean=np.array([0.1, np.nan, 0.3, 0.2]), delta_var=rng.uniform(size=runs),
                       p_mean=rng.uniform(size=runs), p_var=rng.uniform(size=runs),
                       run_success=np.array([True, False, True, True]), run_nit=np.array([3, 0, 4, 5]),
                       typical_delta=rng.uniform(size=6), typical_p=rng.uniform(size=3),
                       indices={k: float(i) for i, k in enumerate(("O1", "O2", "O3", "O4", "O5"))},
                       success=True, status=1, message="3 of 4 runs", nit=runs)


def _instance(cls):
    """A synthetic instance of ``cls`` with every field set (coherent where the class's JSON layout needs it)."""
    rng = np.random.default_rng(0)
    common = dict(success=True, status=1, message="something happened", nit=7)
    name = cls.__name__
    if name == "IdentificationResult":
        names, all_names = ("a", "b"), ("a", "b", "c")
        x, x_nom = np.array([1.0, 2.0]), np.array([0.5, 1.5])
        cov = np.array([[2.0, 0.1], [0.1, 1.0]])
        std = np.sqrt(np.diag(cov))
        return cls(**common, method="lls", loss="linear", problem="p", names=names, all_names=all_names, x=x,
                   p=np.array([1.0, 2.0, 3.0]), parameters=dict(zip(names, x)), errors=dict(zip(names, x - x_nom)),
                   std=dict(zip(names, std)), x_nominal=x_nom, x_error=x - x_nom, x_std=std, cov=cov,
                   cov_sigma=cov / 2.0, s2=2.0, dof=4, cost=1.5, residuals=None,
                   residual_position_mm=np.array([0.1, 0.2, 0.3]), residual_rotation_deg=np.array([0.01, 0.0, 0.02]),
                   rms_position_mm=0.2, rms_rotation_deg=0.013, jac=None, rank=2, sigma_pos=1e-5, sigma_rot=1e-4,
                   f_scale=3.0, sigma_pos_ppm=1.0, sigma_position=np.array([1e-5, 2e-5, 3e-5]), warnings=["w"],
                   sigma_factor={"position": 1.1}, outliers=[{"index": 1}], outlier_threshold=4.0,
                   correlation=np.array([[1.0, 0.2], [0.2, 1.0]]), correlated_pairs=[{"a": "a", "b": "b"}],
                   rho_threshold=0.95, weak_estimates=[{"name": "a"}])
    if name == "DesignResult":
        return cls(**common, problem="paper_3dof", method="proposed", seed=1, n=3, joint_names=("q1", "q2"),
                   Q=rng.uniform(-1, 1, size=(3, 2)), indices={k: 0.1 * i for i, k in enumerate(("O1", "O2", "O3"))},
                   o1_min=0.5, certificate=_certificate(), stages={"exchange": {"O3": 0.4}}, timings={"total": 1.0},
                   size_selection={"n": 3}, settings={"method": "proposed"}, measurement="position",
                   min_separation=0.08, collision={"checked": False}, criterion={"name": "O3"},
                   weakest_direction={"ratio": 0.1})
    if name == "DesignStudy":
        return _design_study(rng)
    if name == "StudyResult":
        return cls(**common, problem="p", designs=[_design_study(rng), _design_study(rng, q=False)],
                   settings={"runs": 4}, runs=4, q_validation=rng.uniform(size=(6, 2)), parameters=("a", "b", "c"))
    if name == "SweepResult":
        return cls(**common, problem="p", sizes=np.array([5, 6]), studies=[_design_study(rng), _design_study(rng)],
                   settings={"runs": 4}, runs=4)
    if name == "ValidationResult":
        q = rng.uniform(size=(3, 2))
        return cls(**common, problem="p", measurement="position", source="truth", sampled=True, q=q,
                   error_before_mm=rng.uniform(size=3), error_after_mm=rng.uniform(size=3),
                   before={"mean": 1.0, "max": 2.0}, after={"mean": 0.5, "max": 1.0}, n_drawn=3, seed=2)
    if name == "CompensationResult":
        n = 3
        return cls(**common, problem="p", measurement="pose", kind="joints", frame="base", task="pose",
                   orientation="kept", intended=rng.normal(size=(n, 4, 4)), q_program=rng.normal(size=(n, 2)),
                   q=rng.normal(size=(n, 2)), correction=rng.normal(size=(n, 2)), residual_pos=rng.uniform(size=n),
                   residual_rot=np.array([0.1, np.nan, 0.2]), target_status=["ok", "unreachable", "ok"],
                   reasons=["", "out of reach", ""], labels=["target 1", "target 2", "target 3"])
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in common:
            kwargs[f.name] = _value(f.name, f.type, rng)
    return cls(**common, **kwargs)


def _same(a, b):
    """Equal field values: arrays elementwise (NaN equal, to rounding), containers recursively."""
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(_same(getattr(a, f.name), getattr(b, f.name))
                                          for f in dataclasses.fields(a))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        return a.shape == b.shape and np.allclose(a, b, rtol=1e-12, atol=1e-15, equal_nan=True)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, (int, float)):
        return (np.isnan(a) and np.isnan(b)) or a == pytest.approx(b, rel=1e-12)
    return a == b


def test_result_classes_are_discovered():
    names = {c.__name__ for c in _RESULT_CLASSES}
    assert {"DesignResult", "IdentificationResult", "IdentifiabilityResult", "StudyResult", "DesignStudy",
            "CompensationResult", "ValidationResult", "PlanResult"} <= names


@pytest.mark.parametrize("cls", _RESULT_CLASSES, ids=lambda c: c.__name__)
def test_every_result_round_trips_through_json(cls):
    r = _instance(cls)
    text = json.dumps(r.to_dict(), allow_nan=False)
    back = cls.from_dict(json.loads(text))
    assert type(back) is cls
    for f in dataclasses.fields(cls):
        if f.name in _NOT_STORED.get(cls.__name__, ()):
            assert getattr(back, f.name) is None
            continue
        assert _same(getattr(r, f.name), getattr(back, f.name)), f"{cls.__name__}.{f.name} differs after the round trip"
    assert (back.success, back.status, back.message, back.nit) == (True, 1, "something happened"
                                                                   if cls.__name__ != "DesignStudy" else "3 of 4 runs",
                                                                   7 if cls.__name__ != "DesignStudy" else 4)


@pytest.mark.parametrize("cls", _RESULT_CLASSES, ids=lambda c: c.__name__)
def test_every_result_has_a_short_repr(cls):
    text = repr(_instance(cls))
    assert len(text) < 500, f"{cls.__name__} repr is {len(text)} characters"
    assert text.startswith(cls.__name__)


def test_study_settings_match_names_in_any_case_and_refuse_strings_for_numbers():
    s = oc.StudySettings(runs=3, method="IPOPT", weighting="Sigma", noise="Tracker", error_distribution="NORMAL")
    assert (s.method, s.weighting, s.noise, s.error_distribution) == ("ipopt", "sigma", "tracker", "normal")
    for bad, message in [({"sigma_pos": "1e-5"}, "sigma_pos must be a number"),
                         ({"angle_error": "0.1"}, "angle error must be a positive number"),
                         ({"method": "gauss"}, "unknown identification method 'gauss'")]:
        with pytest.raises(oc.OptcalError, match=message):
            oc.StudySettings(**bad)
