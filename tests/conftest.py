import os

import pytest

_SLOW_MODULES = {"test_cluster.py", "test_primitive_simulation.py", "test_render_mitsuba.py"}


def pytest_collection_modifyitems(items):
    """Markers by what a test needs, so a quick loop can leave them out (``-m "not slow and not mitsuba"``)."""
    for item in items:
        module = item.path.name
        if module in _SLOW_MODULES:
            item.add_marker(pytest.mark.slow)
        if module == "test_render_mitsuba.py" or "mitsuba" in item.name:
            item.add_marker(pytest.mark.mitsuba)
        if module == "test_export_blender.py":
            item.add_marker(pytest.mark.blender)
        if "openvdb" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.openvdb)


@pytest.fixture(scope="session")
def _session_cache(tmp_path_factory):
    """One cache per test run: pytest-xdist's workers share their run's temp folder, so a primitive one worker
    simulates, the others read (``cached_primitive`` makes them wait while it is built)."""
    root = tmp_path_factory.getbasetemp()
    cache = (root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root) / "cache"
    cache.mkdir(exist_ok=True)
    return cache


@pytest.fixture(autouse=True)
def _private_cache(_session_cache, monkeypatch):
    """Tests never touch the user's real cache directory; they share one of their own, so each primitive (the
    species' take tens of seconds) is simulated once per test run."""
    monkeypatch.setenv("CUMULIFORM_CACHE_DIR", str(_session_cache))


@pytest.fixture
def empty_cache(tmp_path, monkeypatch):
    """A cache of this test's own, for tests of the cache itself."""
    monkeypatch.setenv("CUMULIFORM_CACHE_DIR", str(tmp_path / "cache"))


@pytest.fixture(scope="session")
def default_primitive_set(_session_cache):
    """The default primitive (paper Figure 2), simulated once per test run (about 15-40 s), read by the others."""
    from cumuliform.primitive.cache import CACHE_ENV, cached_primitive

    with pytest.MonkeyPatch.context() as env:
        env.setenv(CACHE_ENV, str(_session_cache))
        return cached_primitive()[0]


@pytest.fixture
def cached_default_primitive(default_primitive_set):
    """Put the session's default primitive into this test's cache, so commands find it instead of rebuilding."""
    from cumuliform.primitive.cache import cache_path
    from cumuliform.primitive.fileformat import write_primitive
    from cumuliform.primitive.params import PrimitiveParams

    path = cache_path(PrimitiveParams())
    if not path.exists():
        write_primitive(path, default_primitive_set)
    return default_primitive_set
