"""The primitive set is built once and kept in the user's cache directory, keyed by its parameters."""

from __future__ import annotations

import os
from pathlib import Path

import platformdirs

from cumuliform.atomic import file_lock

from .fileformat import FORMAT_VERSION, SUFFIX, PrimitiveFileError, read_primitive, write_primitive
from .params import PrimitiveParams
from .primitive_set import PrimitiveSet
from .simulate import SOLVER_VERSION, Progress, simulate_primitive

CACHE_ENV = "CUMULIFORM_CACHE_DIR"


def cache_dir() -> Path:
    """Where primitive sets are cached: $CUMULIFORM_CACHE_DIR, else the platform's user cache directory."""
    override = os.environ.get(CACHE_ENV)
    return Path(override) if override else platformdirs.user_cache_path("cumuliform") / "primitives"


def cache_path(params: PrimitiveParams) -> Path:
    """One file per parameter set, solver version and file format: a changed solver never reuses stale data."""
    return cache_dir() / f"primitive-{params.digest()}-s{SOLVER_VERSION}-f{FORMAT_VERSION}{SUFFIX}"


def cache_lock_path(params: PrimitiveParams) -> Path:
    """The lock file beside a cached set, held while it is read or built (``cached_primitive``)."""
    path = cache_path(params)
    return path.with_name(f".{path.name}.lock")


def cached_primitive(params: PrimitiveParams | None = None, progress: Progress | None = None,
                     rebuild: bool = False) -> tuple[PrimitiveSet, Path, bool]:
    """The primitive set for ``params`` (default: paper Figure 2), building and caching it on first use.

    Returns (primitive, path of the cached file, whether it was built now). A damaged cache file is rebuilt.
    Processes that want the same set at once build it once: the others wait for it under a lock file beside it
    (two runs or a run and the preview started together on a fresh install; the test suite's workers).
    """
    params = params or PrimitiveParams()
    path = cache_path(params)
    with file_lock(cache_lock_path(params)):
        if path.exists() and not rebuild:
            try:
                return read_primitive(path), path, False
            except PrimitiveFileError:
                pass
        write_primitive(path, simulate_primitive(params, progress))
        return read_primitive(path), path, True
