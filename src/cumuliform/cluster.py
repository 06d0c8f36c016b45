"""Frames on a Dask cluster: ``--workers N`` starts a local one, ``--scheduler ADDRESS`` joins an existing one.

Dask distributed does the scheduling, the shipping of data and the recovery from lost workers; cumuliform gives it
one task per frame. The ``FrameJob`` (the simulation with its primitive set: about 50 MB for the default
primitive) is scattered to every worker once, so no worker simulates or builds anything. A worker writes a
frame's files into a private temp folder and sends their bytes back; only the process that started the run
writes the output folder, so workers need no shared file system and the manifest has one writer.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numba

from cumuliform import __version__
from cumuliform._threading import KERNEL_LOCK
from cumuliform.frames import FRAME_FORMAT_VERSION, FrameJob

FrameDone = Callable[[int, dict[str, bytes], dict[str, float]], None]
"""on_done(step, files (name relative to the output folder -> bytes), timings in seconds)."""


class ClusterError(RuntimeError):
    """The cluster cannot run this job: unreachable, no workers, another cumuliform, a worker lost for good."""


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@dataclass(frozen=True)
class ClusterOptions:
    workers: int | None = None
    """Start a local cluster of this many worker processes."""
    scheduler: str | None = None
    """Or use the existing Dask scheduler at this address (e.g. tcp://10.0.0.5:8786)."""
    threads_per_worker: int | None = None
    """Numba threads each worker renders with. None: the cores divided among the local workers; on an existing
    cluster, each worker's own default (its cores)."""

    def __post_init__(self) -> None:
        if (self.workers is None) == (self.scheduler is None):
            raise ValueError("a cluster needs either a number of local workers or a scheduler address")
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"workers = {self.workers}: expected a whole number >= 1")
        if self.threads_per_worker is not None and self.threads_per_worker < 1:
            raise ValueError(f"threads per worker = {self.threads_per_worker}: expected a whole number >= 1")

    def numba_threads(self) -> int | None:
        if self.threads_per_worker is not None:
            return self.threads_per_worker
        return max(1, available_cores() // self.workers) if self.workers else None


NANNY_TRIM = "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_"
"""Dask's nannies start workers with MALLOC_TRIM_THRESHOLD_=65536, which also turns off glibc's adaptive mmap
threshold: every frame's large arrays are then mapped fresh and their pages faulted in again. Measured on fig5 at
1280x720: 1.62 s a frame instead of 1.50 s. Local workers start without it (docs/cluster.md for other clusters)."""


def compute_frame(job: FrameJob, step: int, names: list[str],
                  numba_threads: int | None) -> tuple[dict[str, bytes], dict[str, float]]:
    """The Dask task: the files of one frame, as bytes, and the seconds it spent per part."""
    with KERNEL_LOCK:  # a worker with several Dask threads takes frames one after another
        if numba_threads:
            numba.set_num_threads(min(numba_threads, numba.config.NUMBA_NUM_THREADS))
        with tempfile.TemporaryDirectory(prefix="cumuliform-frame-") as temp:
            timings = job.write(step, names, Path(temp))
            files = {name: (Path(temp) / name).read_bytes() for name in job.files(step, names)}
    return files, timings


def worker_facts() -> dict[str, Any]:
    return {"version": __version__, "frame_format": FRAME_FORMAT_VERSION}


class FrameCluster:
    """A Dask client (and, for local workers, the cluster it started) for the frames of one run."""

    def __init__(self, options: ClusterOptions) -> None:
        self.options = options
        self.cluster: Any = None
        self.client: Any = None
        self.start_s = 0.0
        """Seconds to start (or reach) the cluster and check its workers."""
        self.ship_s = 0.0
        """Seconds to send the job (simulation and primitive) to every worker."""

    def __enter__(self) -> "FrameCluster":
        import dask
        from distributed import Client, LocalCluster

        options = self.options
        started = time.perf_counter()
        try:
            if options.scheduler:
                try:  # waits up to Dask's connect timeout (distributed.comm.timeouts.connect, 30 s)
                    self.client = Client(options.scheduler)
                except (OSError, TimeoutError, ValueError) as error:
                    raise ClusterError(f"--scheduler {options.scheduler}: no Dask scheduler answers there "
                                       f"({error})") from None
                try:
                    self.client.wait_for_workers(1, timeout=60)
                except TimeoutError:
                    raise ClusterError(f"--scheduler {options.scheduler}: the scheduler has no workers (start some "
                                       f"with 'dask worker {options.scheduler} --nthreads 1')") from None
            else:
                with dask.config.set({NANNY_TRIM: None}):
                    self.cluster = LocalCluster(n_workers=options.workers, threads_per_worker=1, processes=True,
                                                dashboard_address=None, silence_logs=logging.ERROR)
                self.client = Client(self.cluster)
            self._check_workers()
        except BaseException:
            self.__exit__()
            raise
        self.start_s = time.perf_counter() - started
        return self

    def _check_workers(self) -> None:
        for address, facts in self.client.run(worker_facts).items():
            if facts != worker_facts():
                raise ClusterError(f"Dask worker {address} runs cumuliform {facts['version']} (frame format "
                                   f"{facts['frame_format']}), this is {__version__} (frame format "
                                   f"{FRAME_FORMAT_VERSION}): install the same version on every worker")

    def memory_limits(self) -> dict[str, int]:
        """Each worker's memory limit in bytes (0: none set)."""
        workers = self.client.scheduler_info(n_workers=-1)["workers"]
        return {address: int(info.get("memory_limit") or 0) for address, info in workers.items()}

    def run(self, job: FrameJob, tasks: list[tuple[int, list[str]]], on_done: FrameDone) -> None:
        """Compute every (step, kinds) task on the cluster, calling ``on_done`` here as each one finishes."""
        from distributed import as_completed
        from distributed.client import FutureCancelledError
        from distributed.scheduler import KilledWorker

        started = time.perf_counter()
        shipped = self.client.scatter(job, broadcast=True, hash=False)
        self.ship_s = time.perf_counter() - started
        threads = self.options.numba_threads()
        futures = [self.client.submit(compute_frame, shipped, step, kinds, threads, pure=False)
                   for step, kinds in tasks]
        step_of = {future.key: step for future, (step, _) in zip(futures, tasks)}
        try:
            for future, (files, timings) in as_completed(futures, with_results=True):
                on_done(step_of[future.key], files, timings)
                future.release()
        except (KilledWorker, FutureCancelledError) as error:
            raise ClusterError(f"Dask gave up on a frame: {error} (a worker died computing it: too little memory "
                               "per worker? see --max-memory)") from None

    def __exit__(self, *exc: object) -> None:
        for part in (self.client, self.cluster):
            if part is not None:
                try:
                    part.close()
                except Exception:  # closing a half-started cluster must not hide the error that stopped it
                    pass
        self.client = self.cluster = None

