"""Fixtures of the sequence tests: the recorded frames (tracer images cached in the pytest
cache) and one Dask LocalCluster of 2 worker processes (one thread each) for the module."""
import pytest
import sequence_data


@pytest.fixture(scope="session")
def frames(request, tmp_path_factory):
    cache = getattr(request.config, "cache", None)
    folder = cache.mkdir("flame_tomography_sequence") if cache is not None else tmp_path_factory.mktemp("seq")
    return sequence_data.recorded_frames(folder)


@pytest.fixture(scope="session")
def client():
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    c = distributed.Client(cluster)
    yield c
    c.close()
    cluster.close()
