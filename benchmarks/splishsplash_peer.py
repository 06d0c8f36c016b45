#!/usr/bin/env python3
"""Peer-solver timing: SPlisHSPlasH (pysplishsplash, DFSPH) on a ~N-particle dam break.

Standalone; the parent process uses only the standard library. It

1. ensures a dedicated virtual environment at ``benchmarks/.peer-venv`` with
   ``pysplishsplash==2.19.0`` (created on first use, progress on stderr);
2. writes a scene JSON into ``benchmarks/.peer-work/``: the bundled
   ``DamBreakModel`` geometry (fluid column in the corner of a closed box tank,
   Bender et al. 2019 volume-map boundary), scaled so that the fluid block holds
   about ``--particles`` particles on a regular grid, DFSPH (simulationMethod 4)
   with SPlisHSPlasH's default CFL / solver tolerances and all exports disabled;
3. runs it inside the peer venv in a subprocess (``LD_PRELOAD`` of the system GL
   dispatch library, ``OMP_NUM_THREADS=--threads``): a short warm-up run first
   (builds the boundary volume-map cache in ``.peer-work/Cache``), then the timed
   run, which counts solver steps in the time-step callback and stops the
   simulator cleanly (``STOP_AT`` set below the current time) after
   ``1 + --steps`` steps. The clock runs from the end of step 1 to the end of
   step ``1 + steps``, so scene loading, boundary data and the first
   neighbourhood search / z-sort are excluded;
4. prints one JSON object to stdout.

Other scripts can ``sys.path.insert(0, os.path.dirname(__file__))`` and
``from splishsplash_peer import run_peer``.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time

PEER_PACKAGE = "pysplishsplash"
PEER_VERSION = "2.19.0"
GL_PRELOAD = "/lib/x86_64-linux-gnu/libGLdispatch.so.0"

HERE = os.path.dirname(os.path.abspath(__file__))
VENV_DIR = os.path.join(HERE, ".peer-venv")
WORK_DIR = os.path.join(HERE, ".peer-work")

# SPlisHSPlasH defaults (Simulation / TimeStep constructors): standard CFL with
# factor 0.5, dt in [1e-4, 5e-3] s; DFSPH density error 0.01 %, divergence
# error 0.1 %, 2..100 iterations.
DEFAULT_CFL_FACTOR = 0.5
DEFAULT_MAX_ERROR_PCT = 0.01
DEFAULT_MAX_ERROR_V_PCT = 0.1


class PeerError(RuntimeError):
    """Setting up or running the peer solver failed (message says why)."""


def _log(msg: str) -> None:
    print(f"[splishsplash_peer] {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------
# venv
# ---------------------------------------------------------------------------

def _venv_python() -> str:
    return os.path.join(VENV_DIR, "bin", "python")


def _peer_env(threads: int) -> dict:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    env.pop("PYTHONHOME", None)
    if os.path.exists(GL_PRELOAD):
        pre = env.get("LD_PRELOAD", "")
        if GL_PRELOAD not in pre.split(":"):
            env["LD_PRELOAD"] = f"{GL_PRELOAD}:{pre}" if pre else GL_PRELOAD
    env["OMP_NUM_THREADS"] = str(int(threads))
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _probe_import() -> tuple[bool, str]:
    """Import pysplishsplash in the venv; returns (ok, version-or-diagnostic)."""
    code = ("import importlib.metadata as m, pysplishsplash, pysplishsplash.Exec;"
            "print(m.version('pySPlisHSPlasH'))")
    try:
        p = subprocess.run([_venv_python(), "-c", code], env=_peer_env(1),
                           capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as e:
        return False, f"could not run the venv python: {e}"
    if p.returncode == 0:
        return True, p.stdout.strip().splitlines()[-1]
    why = (p.stderr or p.stdout).strip()[-2000:]
    if p.returncode < 0:
        why = f"killed by signal {-p.returncode}. {why}"
        if not os.path.exists(GL_PRELOAD):
            why += (f" (importing pysplishsplash is known to segfault unless {GL_PRELOAD} is "
                    "preloaded, and that file does not exist here: install libglvnd0 / libgl1)")
    return False, why


def ensure_venv() -> str:
    """Create benchmarks/.peer-venv with pysplishsplash if needed; return its version."""
    py = _venv_python()
    if os.path.exists(py):
        ok, info = _probe_import()
        if ok:
            return info
        _log(f"existing venv at {VENV_DIR} cannot import {PEER_PACKAGE}: {info}")
        _log("reinstalling into it")
    else:
        base_py = os.environ.get("PEER_PYTHON") or getattr(sys, "_base_executable", None) or sys.executable
        _log(f"creating venv {VENV_DIR} (with {base_py})")
        p = subprocess.run([base_py, "-m", "venv", VENV_DIR], capture_output=True, text=True)
        if p.returncode != 0:
            shutil.rmtree(VENV_DIR, ignore_errors=True)
            raise PeerError(
                f"'{base_py} -m venv {VENV_DIR}' failed (rc {p.returncode}):\n"
                f"{(p.stderr or p.stdout).strip()[-2000:]}\n"
                "On Debian/Ubuntu the venv module needs the python3-venv package.")
    spec = f"{PEER_PACKAGE}=={PEER_VERSION}"
    _log(f"pip install {spec} (about 130 MB, may take a minute)")
    p = subprocess.run([py, "-m", "pip", "install", "--disable-pip-version-check", spec],
                       capture_output=True, text=True)
    if p.returncode != 0:
        tail = (p.stdout + "\n" + p.stderr).strip()[-3000:]
        raise PeerError(
            f"pip install {spec} into {VENV_DIR} failed (rc {p.returncode}).\n{tail}\n"
            f"Needs PyPI access and a Python for which {PEER_PACKAGE} {PEER_VERSION} ships a "
            f"wheel (Linux x86_64, CPython 3.11 works). Delete {VENV_DIR} to start over, or "
            "set PEER_PYTHON to another interpreter.")
    ok, info = _probe_import()
    if not ok:
        raise PeerError(f"{PEER_PACKAGE} installed but importing it fails: {info}")
    _log(f"{PEER_PACKAGE} {info} ready")
    return info


# ---------------------------------------------------------------------------
# scene
# ---------------------------------------------------------------------------

def _grid_dims(n: int) -> tuple[int, int, int]:
    """Near-cubic (nx, ny, nz), ny the largest, with nx*ny*nz close to n."""
    if n < 27:
        raise PeerError("--particles must be at least 27")
    c = n ** (1.0 / 3.0)
    lo, hi = max(3, int(c / 1.5)), int(c * 1.5) + 2
    best, tol = None, max(1, int(0.0025 * n))
    for a in range(lo, hi):
        for b in range(a, hi):
            k = max(b, round(n / (a * b)))
            if k / a > 1.5:
                continue
            err = abs(a * b * k - n)
            key = (err > tol, k / a if err <= tol else err, err)
            if best is None or key < best[0]:
                best = (key, (a, k, b))
    if best is None:
        k = round(c)
        return k, k, k
    return best[1]


def build_scene(particles: int, work_dir: str = WORK_DIR, *,
                cfl_factor: float = DEFAULT_CFL_FACTOR,
                max_error_pct: float = DEFAULT_MAX_ERROR_PCT,
                max_error_v_pct: float = DEFAULT_MAX_ERROR_V_PCT) -> dict:
    """Write the dam-break scene; returns its path and the expected particle count."""
    nx, ny, nz = _grid_dims(particles)
    expected = nx * ny * nz
    # Fluid block of about 1 m^3, particle spacing = 2 r.
    diam = 1.0 / (expected ** (1.0 / 3.0) + 1.0)
    radius = round(diam / 2.0, 6)
    diam = 2.0 * radius
    # A regular FluidBlock (denseMode 0) of extent (n + 1) * diam holds n particles per axis.
    ex, ey, ez = ((k + 1) * diam for k in (nx, ny, nz))
    # DamBreakModel.json: 1 m cube at [-1.95, 0.05, -0.5], tank 4 x 3 x 1.5 m centred at (0, 1.5, 0).
    tank = [4.0 * ex, 3.0 * ey, 1.5 * ez]
    x0, y0, z0 = -2.0 * ex + 0.05 * ex, 0.05 * ey, -0.5 * ez
    scene = {
        "Configuration": {
            "particleRadius": radius,
            "numberOfStepsPerRenderUpdate": 1,
            "simulationMethod": 4,  # DFSPH
            "gravitation": [0, -9.81, 0],
            "timeStepSize": 0.001,
            "cflMethod": 1,
            "cflFactor": cfl_factor,
            "cflMinTimeStepSize": 0.0001,
            "cflMaxTimeStepSize": 0.005,
            "boundaryHandlingMethod": 2,  # Bender et al. 2019 volume maps
            "enablePartioExport": False,
            "enableVTKExport": False,
            "enableRigidBodyExport": False,
            "enableRigidBodyVTKExport": False,
            "enableStateExport": False,
            "enableAsyncExport": False,
            "dataExportFPS": 25,
            "DFSPH": {
                "minIterations": 2,
                "maxIterations": 100,
                "maxError": max_error_pct,
                "maxIterationsV": 100,
                "maxErrorV": max_error_v_pct,
                "enableDivergenceSolver": True,
            },
        },
        "Materials": [{
            "id": "Fluid",
            "density0": 1000,
            "viscosityMethod": 1,
            "Standard viscosity": {"viscosity": 0.01},
        }],
        "RigidBodies": [{
            "geometryFile": "UnitBox.obj",
            "translation": [0, 1.5 * ey, 0],
            "rotationAxis": [1, 0, 0],
            "rotationAngle": 0,
            "scale": tank,
            "isDynamic": False,
            "isWall": True,
            "mapInvert": True,
            "mapThickness": 0.0,
            "mapResolution": [40, 30, 15],
        }],
        "FluidBlocks": [{
            "denseMode": 0,
            "start": [x0, y0, z0],
            "end": [x0 + ex, y0 + ey, z0 + ez],
        }],
    }
    os.makedirs(work_dir, exist_ok=True)
    box = os.path.join(work_dir, "UnitBox.obj")
    if not os.path.exists(box):
        src = os.path.join(VENV_DIR, "bin", "data", "models", "UnitBox.obj")
        if not os.path.exists(src):
            raise PeerError(f"bundled model {src} missing (broken {PEER_PACKAGE} install?)")
        shutil.copyfile(src, box)
    path = os.path.abspath(os.path.join(work_dir, f"dambreak_n{particles}.json"))
    text = json.dumps(scene, indent=1)
    old = None
    if os.path.exists(path):
        with open(path) as f:
            old = f.read()
    if old != text:  # keep the file (and its md5-keyed cache) untouched when unchanged
        with open(path, "w") as f:
            f.write(text)
    return {"scene_file": path, "expected_particles": expected, "grid": [nx, ny, nz],
            "particle_radius": radius, "tank_m": tank, "fluid_block_m": [ex, ey, ez],
            "cfl_factor": cfl_factor, "max_density_error_pct": max_error_pct,
            "max_divergence_error_pct": max_error_v_pct}


# ---------------------------------------------------------------------------
# child (runs inside the peer venv)
# ---------------------------------------------------------------------------

def _child_main(scene_file: str, out_dir: str, steps: int, result_path: str) -> None:
    import importlib.metadata as md

    import pysplishsplash as sph
    from pysplishsplash.Exec import SimulatorBase

    t_start = time.perf_counter()
    total = steps + 1  # step 1 is untimed (first neighbourhood search, z-sort)
    st = {"n": 0, "t1": None, "t_end": None, "iters": [], "iters_v": [], "dts": [],
          "particles": None, "t_first_cb": None, "sim_time_start": None, "sim_time_end": None}
    base = SimulatorBase()
    base.init(sceneFile=scene_file, useGui=False, initialPause=False, outputDir=out_dir,
              stopAt=1.0e6)

    def cb():
        now = time.perf_counter()
        st["n"] += 1
        n = st["n"]
        sim = sph.Simulation.getCurrent()
        ts = sim.getTimeStep()
        tm = sph.TimeManager.getCurrent()
        if n == 1:
            st["t_first_cb"] = now
            st["particles"] = sum(sim.getFluidModel(i).numActiveParticles()
                                  for i in range(sim.numberOfFluidModels()))
            st["method"] = type(ts).__name__
            st["sim_time_start"] = tm.getTime()
            st["t1"] = time.perf_counter()
            return
        st["dts"].append(tm.getTimeStepSize())
        try:
            st["iters"].append(ts.getValueUInt(sph.TimeStepDFSPH.SOLVER_ITERATIONS))
            st["iters_v"].append(ts.getValueUInt(sph.TimeStepDFSPH.SOLVER_ITERATIONS_V))
        except Exception:  # not DFSPH or binding mismatch: just omit
            pass
        if n >= total:
            st["sim_time_end"] = tm.getTime()
            st["t_end"] = time.perf_counter()
            base.setValueFloat(base.STOP_AT, 1.0e-9)  # timeStepNoGUI returns False next call

    base.setTimeStepCB(cb)
    base.run()
    t_done = time.perf_counter()

    timed = max(0, st["n"] - 1)
    res = {"version": md.version("pySPlisHSPlasH"), "steps_run": st["n"], "steps_timed": timed,
           "particles": st["particles"], "time_step_class": st.get("method")}
    if st["t_end"] is not None:
        res["wall_s"] = st["t_end"] - st["t1"]
    if st["t_first_cb"] is not None:
        res["init_and_first_step_s"] = st["t_first_cb"] - t_start
    res["process_run_s"] = t_done - t_start
    if st["iters"]:
        res["avg_pressure_iterations"] = sum(st["iters"]) / len(st["iters"])
    if st["iters_v"]:
        res["avg_divergence_iterations"] = sum(st["iters_v"]) / len(st["iters_v"])
    if st["dts"]:
        res["avg_dt_s"] = sum(st["dts"]) / len(st["dts"])
    if st["sim_time_end"] is not None:
        res["simulated_s"] = st["sim_time_end"] - st["sim_time_start"]
    with open(result_path + ".tmp", "w") as f:
        json.dump(res, f)
    os.replace(result_path + ".tmp", result_path)
    sys.stdout.flush()
    sys.stderr.flush()


# ---------------------------------------------------------------------------
# parent
# ---------------------------------------------------------------------------

def _run_child(scene_file: str, steps: int, threads: int, tag: str, timeout_s: float) -> dict:
    out_dir = os.path.join(WORK_DIR, "out")
    os.makedirs(out_dir, exist_ok=True)
    result_path = os.path.join(WORK_DIR, f"result_{tag}.json")
    log_path = os.path.join(WORK_DIR, f"log_{tag}.txt")
    if os.path.exists(result_path):
        os.remove(result_path)
    cmd = [_venv_python(), os.path.abspath(__file__), "--_child", "--scene-file", scene_file,
           "--out-dir", out_dir, "--steps", str(steps), "--result", result_path]
    with open(log_path, "w") as log:
        try:
            p = subprocess.run(cmd, env=_peer_env(threads), stdout=log, stderr=subprocess.STDOUT,
                               timeout=timeout_s, cwd=WORK_DIR)
            rc = p.returncode
        except subprocess.TimeoutExpired:
            raise PeerError(f"SPlisHSPlasH {tag} run exceeded {timeout_s:.0f} s; log: {log_path}")
    res = None
    if os.path.exists(result_path):
        with open(result_path) as f:
            res = json.load(f)
    if res is None or (rc != 0 and "wall_s" not in res):
        with open(log_path, errors="replace") as f:
            tail = f.read()[-3000:]
        sig = f" (signal {-rc})" if rc < 0 else ""
        raise PeerError(f"SPlisHSPlasH {tag} run failed, rc {rc}{sig}; log {log_path}:\n{tail}")
    if rc != 0:
        _log(f"warning: {tag} run exited with rc {rc} after writing its result (log {log_path})")
    # Cross-check: SPlisHSPlasH's own timer average (printed at exit; includes step 1).
    try:
        with open(log_path, errors="replace") as f:
            m = re.search(r"Average time: SimStep: ([0-9.eE+-]+) ms", f.read())
        if m:
            res["peer_timer_ms_per_step"] = float(m.group(1))
    except OSError:
        pass
    return res


def _loadavg():
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def run_peer(particles: int = 16401, steps: int = 300, threads: int = 2, *,
             warmup: bool = True, cfl_factor: float = DEFAULT_CFL_FACTOR,
             max_error_pct: float = DEFAULT_MAX_ERROR_PCT,
             timeout_s: float = 1800.0) -> dict:
    """Time SPlisHSPlasH DFSPH on a ~`particles` dam break for `steps` solver steps."""
    if steps < 1:
        raise PeerError("steps must be >= 1")
    if threads < 1:
        raise PeerError("threads must be >= 1")
    version = ensure_venv()
    scene = build_scene(particles, cfl_factor=cfl_factor, max_error_pct=max_error_pct)
    warm_s = None
    if warmup:
        _log(f"warm-up run ({scene['expected_particles']} particles; the first one builds the "
             "boundary volume map into .peer-work/Cache)")
        t0 = time.perf_counter()
        _run_child(scene["scene_file"], 2, threads, "warmup", timeout_s)
        warm_s = time.perf_counter() - t0
    _log(f"timed run: {steps} steps, OMP_NUM_THREADS={threads}")
    load_before = _loadavg()
    r = _run_child(scene["scene_file"], steps, threads, "timed", timeout_s)
    load_after = _loadavg()
    if r.get("steps_timed") != steps or "wall_s" not in r:
        raise PeerError(f"timed run did {r.get('steps_timed')} timed steps, expected {steps}: {r}")
    n = int(r["particles"])
    out = {
        "peer": "SPlisHSPlasH",
        "version": r.get("version") or version,
        "method": "DFSPH",
        "particles": n,
        "steps": steps,
        "wall_s": r["wall_s"],
        "particle_steps_per_s": n * steps / r["wall_s"],
        "threads": threads,
    }
    for k in ("avg_pressure_iterations", "avg_divergence_iterations", "avg_dt_s", "simulated_s",
              "peer_timer_ms_per_step"):
        if k in r:
            out[k] = r[k]
    out.update({
        "ms_per_step": 1000.0 * r["wall_s"] / steps,
        "particles_requested": particles,
        "scene": "DamBreakModel scaled (fluid column in box tank), volume-map boundary (Bender 2019)",
        "particle_radius_m": scene["particle_radius"],
        "fluid_grid": scene["grid"],
        "cfl_factor": scene["cfl_factor"],
        "max_density_error_pct": scene["max_density_error_pct"],
        "max_divergence_error_pct": scene["max_divergence_error_pct"],
        "timed_excludes": "scene load, boundary data, step 1",
        "init_and_first_step_s": r.get("init_and_first_step_s"),
        "warmup_s": warm_s,
        "cpu_count": os.cpu_count(),
        "loadavg_1min_before_after": [load_before, load_after],
    })
    if r.get("time_step_class") not in (None, "TimeStepDFSPH"):
        raise PeerError(f"scene did not run DFSPH but {r.get('time_step_class')}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--particles", type=int, default=16401)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-warmup", action="store_true", help="skip the warm-up run")
    ap.add_argument("--cfl-factor", type=float, default=DEFAULT_CFL_FACTOR)
    ap.add_argument("--max-error", type=float, default=DEFAULT_MAX_ERROR_PCT,
                    help="DFSPH max density error in percent (SPlisHSPlasH default 0.01)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="per-run limit, seconds")
    # internal: the child side, run by the venv interpreter
    ap.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--scene-file", help=argparse.SUPPRESS)
    ap.add_argument("--out-dir", help=argparse.SUPPRESS)
    ap.add_argument("--result", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._child:
        _child_main(a.scene_file, a.out_dir, a.steps, a.result)
        return 0
    try:
        res = run_peer(a.particles, a.steps, a.threads, warmup=not a.no_warmup,
                       cfl_factor=a.cfl_factor, max_error_pct=a.max_error, timeout_s=a.timeout)
    except PeerError as e:
        print(f"splishsplash_peer: error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
