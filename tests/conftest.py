import pytest


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    """Tests never touch the user's real cache directory."""
    monkeypatch.setenv("CUMULIFORM_CACHE_DIR", str(tmp_path / "cache"))


@pytest.fixture(scope="session")
def default_primitive_set():
    """The default primitive (paper Figure 2), simulated once per test session (about 10-15 s)."""
    from cumuliform.primitive.simulate import simulate_primitive

    return simulate_primitive()
