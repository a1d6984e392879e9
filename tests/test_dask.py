"""Scale-out: the Monte-Carlo study on a local Dask cluster gives the serial result bit for bit.

Needs the ``dask`` extra (``pip install -e ".[dask]"``; the ``test`` extra includes it, so CI runs this).
"""

import os

import numpy as np
import pytest

import optcal as oc
from optcal.simulation import random_configurations, simulate_study, size_sweep

distributed = pytest.importorskip("distributed", reason="dask.distributed is not installed (pip install -e '.[dask]')")


def _problems_built():
    import optcal.simulation

    return len(optcal.simulation._WORKER_PROBLEMS)


def _arrays(result):
    return [np.concatenate([getattr(d, k) for k in ("delta_mean", "delta_var", "p_mean", "p_var")])
            for d in result.designs]


@pytest.fixture(scope="module")
def client():
    # two worker processes, one thread each; started and stopped here (a few seconds)
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                       silence_logs=50)
    c = distributed.Client(cluster)
    try:
        yield c
    finally:
        c.close()
        cluster.close()


def test_study_on_a_dask_cluster_equals_serial(p4, client):
    designs = {"random-a": random_configurations(p4, 8, rng=1), "random-b": random_configurations(p4, 12, rng=2)}
    serial = simulate_study(p4, designs, runs=10, rng=11, workers=1)
    # through the client's concurrent.futures executor, several tasks (chunk=3) spread over both workers
    on_dask = simulate_study(p4, designs, runs=10, rng=11, executor=client.get_executor(), chunk=3)
    # the client itself is accepted too, with the chunk size chosen from the cluster's 2 threads
    on_client = simulate_study(p4, designs, runs=10, rng=11, executor=client)
    for a, b, c in zip(_arrays(serial), _arrays(on_dask), _arrays(on_client)):
        assert np.isfinite(a).all()
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    for d0, d1 in zip(serial.designs, on_dask.designs):
        np.testing.assert_array_equal(d0.typical_delta, d1.typical_delta)
        np.testing.assert_array_equal(d0.typical_p, d1.typical_p)
    # the work really ran in the cluster's worker processes: they built the problem's model
    pids = set(client.run(os.getpid).values())
    assert len(pids) == 2 and os.getpid() not in pids
    assert sum(client.run(_problems_built).values()) >= 1
    other = simulate_study(p4, designs, runs=10, rng=12, executor=client.get_executor(), chunk=3)
    assert not np.array_equal(_arrays(serial)[0], _arrays(other)[0])


def test_size_sweep_on_a_dask_cluster_equals_serial(p4, client):
    serial = size_sweep(p4, [4, 9], runs=6, rng=5, workers=1)
    on_dask = size_sweep(p4, [4, 9], runs=6, rng=5, executor=client.get_executor(), chunk=2)
    for a, b in zip(serial.studies, on_dask.studies):
        np.testing.assert_array_equal(a.delta_mean, b.delta_mean)
        np.testing.assert_array_equal(a.p_mean, b.p_mean)


def test_an_executor_that_is_neither_is_refused(p4):
    with pytest.raises(oc.OptcalError, match="executor must be a concurrent.futures.Executor or a Dask"):
        simulate_study(p4, {"a": random_configurations(p4, 8, rng=1)}, runs=2, rng=0, executor=object())


def test_multi_start_design_on_a_dask_cluster_equals_serial(client):
    """The exchange's tries on the cluster (the pool's Jacobian scattered to the workers once): the serial
    design, bit for bit, through the client or its executor."""
    p3 = oc.load_problem("paper_3dof")
    kw = dict(shrink=False, polish=False, certificate="none", n_tries=4)
    serial = oc.design(p3, 7, 0.9, rng=2, **kw)
    for executor in (client, client.get_executor()):
        on_dask = oc.design(p3, 7, 0.9, rng=2, executor=executor, **kw)
        np.testing.assert_array_equal(on_dask.Q, serial.Q)
        assert on_dask.indices == serial.indices and on_dask.stages["exchange"] == serial.stages["exchange"]
