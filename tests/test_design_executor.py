"""Multi-start design on an executor: the exchange's tries in parallel give the serial design exactly."""

import concurrent.futures
import multiprocessing

import numpy as np
import pytest

import optcal as oc
from optcal.doe import exchange_design


def _same(a, b):
    np.testing.assert_array_equal(a.Q, b.Q)
    assert a.indices == b.indices
    assert a.stages["exchange"] == b.stages["exchange"]
    assert a.nit == b.nit


def test_tries_in_threads_and_processes_equal_serial(p3, pool3):
    kw = dict(shrink=False, polish=False, certificate="none", n_tries=4, pool=pool3)
    serial = oc.design(p3, 7, 0.9, rng=3, **kw)
    with concurrent.futures.ThreadPoolExecutor(2) as ex:
        threaded = oc.design(p3, 7, 0.9, rng=3, executor=ex, **kw)
    with concurrent.futures.ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as ex:
        processes = oc.design(p3, 7, 0.9, rng=3, executor=ex, **kw)
    _same(serial, threaded)
    _same(serial, processes)
    assert len(serial.stages["exchange"]["tries"]) == 4
    assert len({(t["O1"], t["O3"]) for t in serial.stages["exchange"]["tries"]}) > 1  # the tries differ


def test_exchange_tries_equal_one_at_a_time(pool3):
    """exchange_design on an executor equals the tries run one by one from the same random starts:
    try t of ``rng`` draws its random start in order, whoever completes it."""
    J = pool3.J
    with concurrent.futures.ThreadPoolExecutor(3) as ex:
        par = exchange_design(J, 7, None, "D", n_tries=3, rng=5, executor=ex, init=("random", "incremental"))
    ser = exchange_design(J, 7, None, "D", n_tries=3, rng=5, init=("random", "incremental"))
    np.testing.assert_array_equal(par.indices, ser.indices)
    assert par.tries == ser.tries and [t["init"] for t in ser.tries] == ["random", "incremental", "random"]
    # the same as before parallel tries existed: one Generator, one random start per try, in order
    rng = np.random.default_rng(5)
    from optcal.doe.exchange import detmax, initial_incremental

    N = J.shape[0]
    starts = [np.sort(rng.choice(N, size=7, replace=False)), None, None]
    starts[1] = initial_incremental(J, 7, rng, int(np.ceil(J.shape[2] / J.shape[1])))
    starts[2] = np.sort(rng.choice(N, size=7, replace=False))
    by_hand = [detmax(J, S, None, "D") for S in starts]
    assert [(t["O1"], t["O3"]) for t in ser.tries] == [(r.o1, r.o3) for r in by_hand]
    best = max(by_hand, key=lambda r: (r.logdet, r.lmin))
    np.testing.assert_array_equal(best.indices, ser.indices)


def test_a_bad_executor_is_refused(p3, pool3):
    with pytest.raises(oc.OptcalError, match="executor must be a concurrent.futures.Executor or a Dask"):
        oc.design(p3, 7, 0.9, rng=0, pool=pool3, executor="dask", shrink=False, polish=False, certificate="none")
