"""Fixtures of the end-to-end quality tests: tracer and Cycles data made once per session
(the rendered images also cached across sessions in the pytest cache, keyed by a hash of
their inputs; ``recon_data``)."""
import pytest
import recon_data


@pytest.fixture(scope="session")
def render_cache(request, tmp_path_factory):
    """The pytest cache's folder for rendered images (a temporary one with ``-p no:cacheprovider``)."""
    cache = getattr(request.config, "cache", None)
    return cache.mkdir("flame_tomography_renders") if cache is not None else tmp_path_factory.mktemp("renders")


def _once(make, render_cache):
    """``get(phantom, setup=recon_data.SMALL)``: ``make``'s data set, made once per session."""
    made = {}

    def get(kind: str, setup: recon_data.Setup = recon_data.SMALL):
        if (kind, setup) not in made:
            made[kind, setup] = make(kind, setup, render_cache)
        return made[kind, setup]
    return get


@pytest.fixture(scope="session")
def tracer_data(render_cache):
    """``tracer_data(phantom, setup=recon_data.SMALL)``: tracer images, made once per session."""
    return _once(recon_data.make_data, render_cache)


@pytest.fixture(scope="session")
def cycles_data(render_cache):
    """``cycles_data(phantom, setup=recon_data.SMALL)``: Cycles renders, made once per session."""
    return _once(recon_data.make_cycles_data, render_cache)
