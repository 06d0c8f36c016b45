"""Numba's threading layer: chosen by cumuliform, and a process that ran kernels from a worker thread exits."""

import os
import subprocess
import sys
import time

SCRIPT = """
import threading
import numpy as np
import numba
import cumuliform
from cumuliform.grid import GridSpec
from cumuliform.volume import splat

def work():
    grid = GridSpec(np.zeros(3), 1.0, (16, 16, 16))
    points = np.random.default_rng(0).uniform(0, 16, (20000, 3))
    splat(points, np.ones(len(points)), grid, threads=2)

thread = threading.Thread(target=work)
thread.start()
thread.join()
print(numba.threading_layer())
"""


def _run(env_layer: str | None) -> tuple[str, float]:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_THREADING_LAYER"}
    if env_layer is not None:
        env["NUMBA_THREADING_LAYER"] = env_layer
    started = time.monotonic()
    done = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip().splitlines()[-1], time.monotonic() - started


def test_kernels_from_a_worker_thread_run_on_workqueue_and_the_process_exits():
    # The hang this guards against (TBB's finalize after kernels ran on a non-main thread) lasted 17 minutes;
    # the bound is generous so that only a hang, not a slow machine, fails it.
    layer, seconds = _run(None)
    assert layer == "workqueue"
    assert seconds < 120


def test_a_users_threading_layer_is_kept():
    layer, _ = _run("omp")  # GNU OpenMP: part of Numba's Linux wheels
    assert layer == "omp"
