"""Water-vapour particles (SPEC section 3, paper section 5.1): generation (3)-(5), rise (6)-(9), condensation.

Conventions:

* Ground cell ``(ix, iy)`` of a density map ``map[iy, ix]`` (see ``noise``) covers
  ``[ix * cell, (ix + 1) * cell) x [iy * cell, (iy + 1) * cell)`` metres; z is height above ground in metres.
* Steps: step ``n`` is time ``t0 + n * dt``; step 0 is the generated state. A particle's *condensation step* is
  the first step at which ``Tv < Tdp`` (step 0 if it is generated below the dew point), as in the paper's
  pseudocode, which turns ``Tv < Tdp`` particles into condensation particles before moving them.
* Particles are numbered cell by cell (row-major over ``(iy, ix)``); *condensation order* sorts the particles that
  condense by (condensation step, number), so the condensation particles existing at step t are always the first
  ``Nv(t)`` of that order: a level-1 source drawn uniformly among them is an index below ``Nv(t)``.

Frame independence: ``simulate`` runs the forward pass once and keeps, every ``checkpoint_every`` steps, the
vertical state ``(z, Uz, Tv)`` of the particles that have condensed by the end of that block (float64, 24 bytes
per particle per checkpoint, i.e. 24 / checkpoint_every bytes per condensation particle per step: 1.5 bytes at
the default 16). ``VapourRecord.positions(t)`` replays at most ``checkpoint_every - 1`` Euler steps from the
nearest checkpoint with the very same float64 operations, so it returns bit for bit what the sequential run had
at step t, in any order, in any process. Particles that have not condensed replay from their initial state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from cumuliform.declare import Declared, key, rule
from cumuliform.validation import as_int, as_seed
from cumuliform.wind import WindProfile

MAX_PARTICLES = 2**24
"""Largest number of vapour particles a generation may create (about 1 GB of forward-pass state), so a typo in
Wp_max or the map size fails fast instead of exhausting memory."""

MAX_HEIGHT_M = 100_000.0
"""Highest initial height, and the ceiling a scene's vapour particles may rise to: 100 km, the edge of space."""

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class AtmosphereParams(Declared, table="atmosphere"):
    """Every constant of equations (3)-(9); the paper leaves all but Ce and the lapse rates open.

    How the defaults were chosen (a hot, humid summer afternoon with cloud base at 1 km):

    * Flat base. On the dry branch Tv falls by the dry lapse Gd per metre, so a particle generated at
      (Pvz(t0), Tv(t0)) condenses at ``z_c = Pvz(t0) + (Tv(t0) - Tdp) / Gd``. With eq. (4)-(5) z_c is the same for
      every map value, and for every height inside [Pvz_min, Pvz_max], exactly when the initial profile is the
      dry adiabat: ``Tv_max - Tv_min = Gd (Pvz_max - Pvz_min)``. Heights 100-500 m with Tv 30-26 C satisfy it,
      and Tdp = 21 C (a tropical-summer surface dew point) puts the base at
      ``z_c = 100 + (30 - 21) / 0.010 = 1000 m`` (Espy's rule 125 m/C x (30 - 21) C gives a similar 1.1 km).
    * Buoyancy. Every dry particle has the same excess over the environment at a given height,
      ``Tv - Te = D - (Gd - Ce) z`` with ``D = Tv_max + Gd Pvz_min - Tsl_max`` = 30 + 1 - 25 = 6 C. Eq. (6) gives
      upward acceleration ``(Cb/m)(Tv - Te) - g``, zero at the neutral excess ``m g / Cb`` = 1 C, i.e. at
      z_eq = (6 - 1) / 0.0036 = 1389 m. z_eq above z_c keeps every particle rising up to the cloud base
      (otherwise only particles from low, sparse cells would get there), and makes particles of dense cells,
      which start higher, condense first.
    * Timing. Dry ascent is then a harmonic oscillation about z_eq with angular frequency
      ``w = sqrt(Cb/m (Gd - Ce))``; a particle at rest at z0 reaches z_c after
      ``arccos((z_eq - z_c) / (z_eq - z0)) / w``. Cb/m = 2.8e-5 m/s^2/C gives w = 3.2e-4 /s: the first
      particles (from Pvz_max) condense at step 353 and the last (from Pvz_min) at step 399 with dt = 10 s,
      matching the paper's "condensation begins around step 350" (figures 6-7). w dt = 0.003, so explicit Euler
      is accurate. Particles arrive at the base at 0.25-0.39 m/s, hence the recorded condensation heights lie
      in [1000, 1004] m (one step's rise above z_c) in both height modes.
    * Gravity is an *effective* value. The model has no pressure-gradient or drag force, so the weight m g must be
      balanced by Cb (Tv - Te) at an excess of a few degrees: with the real g = 9.81 m/s^2, Cb/m would be about
      10 m/s^2/C, the dry oscillation period about 30 s (w dt about 2, where explicit Euler is unstable) and
      condensed particles would e-fold their speed every 16 s. The paper's slow, hour-long development needs
      g = (Cb/m) x 1 C = 2.8e-5 m/s^2: it stands for gravity net of the support of the surrounding air, and m
      (which only enters as Cb/m and m g) is 1 kg.
    """

    cell_size_m: float = key(50.0, "Side of a ground cell; 300 cells then span 15 km, a field of 1-2 km clouds.",
                             unit="m", low=1.0, high=10_000.0)
    Wp_min: float = key(0.0, "Vapour particles generated in a cell of density 0 (eq. 3); real values give a "
                             "fractional expectation.", unit="particles per cell", low=0.0)
    Wp_max: float = key(4.0, "Vapour particles generated in a cell of density 1 (eq. 3).", unit="particles per cell",
                        low=0.0, low_open=True)
    Pvz_min_m: float = key(100.0, "Lowest initial height, given to density 0 (eq. 4).", unit="m",
                           low=0.0, high=MAX_HEIGHT_M)
    Pvz_max_m: float = key(500.0, "Highest initial height, given to density 1 (eq. 4).", unit="m",
                           low=0.0, high=MAX_HEIGHT_M)
    Tv_min_C: float = key(26.0, "Initial temperature at Pvz_max (eq. 5); Tv_max - Gd (Pvz_max - Pvz_min) keeps the "
                                "base flat.", unit="C", low=-100.0, high=100.0)
    Tv_max_C: float = key(30.0, "Initial temperature at Pvz_min (eq. 5).", unit="C", low=-100.0, high=100.0)
    Tsl_max_C: float = key(25.0, "Environment temperature at the ground (eq. 9).", unit="C", low=-100.0, high=100.0)
    Ce_C_per_km: float = key(6.4, "Environment lapse rate (eq. 9; the paper's value).", unit="C/km",
                             low=0.0, high=100.0)
    dry_lapse_C_per_km: float = key(10.0, "Particle lapse rate while Tv >= Tdp (eq. 8; the paper's value).",
                                    unit="C/km", low=0.0, high=100.0)
    moist_lapse_C_per_km: float = key(6.0, "Particle lapse rate once Tv < Tdp (eq. 8; the paper's value).",
                                      unit="C/km", low=0.0, high=100.0)
    Tdp_C: float = key(21.0, "Dew point threshold: a particle with Tv < Tdp is a condensation particle.", unit="C",
                       low=-100.0, high=100.0)
    Cb_N_per_C: float = key(2.8e-5, "Buoyancy coefficient (eq. 6); sets the ascent's time scale (see the class "
                                    "docstring).", unit="N/C", low=0.0, low_open=True)
    m_kg: float = key(1.0, "Particle mass (eq. 6-7); only Cb/m and m g matter.", unit="kg", low=0.0, low_open=True)
    g_m_s2: float = key(2.8e-5, "Effective gravity (eq. 6); m g / Cb = 1 C is the excess at which a particle is "
                                "neutral.", unit="m/s^2", low=0.0)
    dt_s: float = key(10.0, "Time step (eq. 7); equals the primitive's frame dt.", unit="s", low=0.0, low_open=True)
    height_spread: Literal["jitter", "paper"] = key(
        "jitter", '"paper": eq. (4) literally, one height per cell, so a cell\'s particles move in lockstep as one '
                  'sheet; "jitter" (default): eq. (4) plus a uniform offset of +-Pvz_jitter_m, truncated to '
                  "[Pvz_min, Pvz_max], for the spread of heights of the paper's Figure 3b. Tv(t0) follows eq. (5) "
                  "from the actual height either way, so the base stays flat.")
    Pvz_jitter_m: float = key(100.0, 'Half-width of the initial-height spread of the "jitter" mode.', unit="m",
                              low=0.0, high=MAX_HEIGHT_M)

    @rule("Wp_max", "Wp_max >= Wp_min.")
    def _wp_order(self) -> str | None:
        return None if self.Wp_max >= self.Wp_min else f">= Wp_min = {self.Wp_min!r}"

    @rule("Pvz_max_m", "Pvz_max_m > Pvz_min_m (eq. 5 divides by the difference).")
    def _height_order(self) -> str | None:
        return None if self.Pvz_max_m > self.Pvz_min_m else (
            f"> Pvz_min_m = {self.Pvz_min_m!r} (eq. 5 divides by the difference)")

    @rule("Tv_max_C", "Tv_max_C >= Tv_min_C.")
    def _temperature_order(self) -> str | None:
        return None if self.Tv_max_C >= self.Tv_min_C else f">= Tv_min_C = {self.Tv_min_C!r}"

    @property
    def Ce_per_m(self) -> float:
        return self.Ce_C_per_km / 1000.0

    @property
    def dry_lapse_per_m(self) -> float:
        return self.dry_lapse_C_per_km / 1000.0

    @property
    def moist_lapse_per_m(self) -> float:
        return self.moist_lapse_C_per_km / 1000.0

    @property
    def neutral_excess_C(self) -> float:
        """Tv - Te at which eq. (6) gives zero force: m g / Cb."""
        return self.m_kg * self.g_m_s2 / self.Cb_N_per_C


def _check_density(density: np.ndarray) -> FloatArray:
    density = np.asarray(density, dtype=np.float64)
    if density.ndim != 2 or density.size == 0:
        raise ValueError(f"density map must be a non-empty 2D array map[iy, ix], got shape {density.shape}")
    if not np.all(np.isfinite(density)) or density.min() < 0.0 or density.max() > 1.0:
        raise ValueError("density map values must be finite and in [0, 1]")
    return density


# --- equations (3)-(5): generation -------------------------------------------------------------------------


class VapourParticles(NamedTuple):
    """Initial state of the vapour particles (velocity starts at zero vertically, at the wind horizontally)."""

    x: FloatArray
    y: FloatArray
    z: FloatArray
    tv: FloatArray
    cell_ix: NDArray[np.int32]
    cell_iy: NDArray[np.int32]


def expected_counts(params: AtmosphereParams, density: np.ndarray) -> FloatArray:
    """Eq. (3): Wp(ix, iy) = Wp_min + (Wp_max - Wp_min) fNoise(ix, iy), as a real number per cell."""
    density = _check_density(density)
    return params.Wp_min + (params.Wp_max - params.Wp_min) * density


def initial_height(params: AtmosphereParams, density: FloatArray) -> FloatArray:
    """Eq. (4): Pvz(t0) = Pvz_min + (Pvz_max - Pvz_min) fNoise."""
    return params.Pvz_min_m + (params.Pvz_max_m - params.Pvz_min_m) * density


def initial_temperature(params: AtmosphereParams, z0: FloatArray) -> FloatArray:
    """Eq. (5): Tv(t0) = Tv_max - (Tv_max - Tv_min) (Pvz(t0) - Pvz_min) / (Pvz_max - Pvz_min)."""
    span = params.Pvz_max_m - params.Pvz_min_m
    return params.Tv_max_C - (params.Tv_max_C - params.Tv_min_C) * (z0 - params.Pvz_min_m) / span


def generate(params: AtmosphereParams, density: np.ndarray, rng: np.random.Generator) -> VapourParticles:
    """Place the vapour particles by eq. (3)-(5).

    Counts: floor(Wp) plus one more with probability frac(Wp), so every cell gets floor or ceil and the expected
    count is eq. (3) exactly (plain rounding would band a smooth map into plateaus). Positions are uniform in the
    cell. Draws, in this order: one uniform per cell (counts), two per particle (x, y), and in "jitter" mode one
    more per particle (height), so both height modes place the same particles at the same x, y for a seed.
    """
    density = _check_density(density)
    ny, nx = density.shape
    wp = expected_counts(params, density).ravel()
    if math.ceil(params.Wp_max) * wp.size > MAX_PARTICLES:
        raise ValueError(
            f"Wp_max = {params.Wp_max!r} on a {nx}x{ny} map may create more than {MAX_PARTICLES} vapour particles")
    whole = np.floor(wp)
    counts = whole.astype(np.int64) + (rng.random(wp.size) < wp - whole)

    cells = np.repeat(np.arange(wp.size), counts)
    iy, ix = np.divmod(cells, nx)
    cell = params.cell_size_m
    offsets = rng.random((cells.size, 2))
    x = _inside(ix * cell + offsets[:, 0] * cell, (ix + 1) * cell)
    y = _inside(iy * cell + offsets[:, 1] * cell, (iy + 1) * cell)

    f = density.ravel()[cells]
    z = initial_height(params, f)
    if params.height_spread == "jitter":
        low = np.maximum(z - params.Pvz_jitter_m, params.Pvz_min_m)
        high = np.minimum(z + params.Pvz_jitter_m, params.Pvz_max_m)
        z = np.minimum(low + rng.random(cells.size) * (high - low), high)
    tv = initial_temperature(params, z)
    return VapourParticles(x, y, z, tv, ix.astype(np.int32), iy.astype(np.int32))


def _inside(value: FloatArray, upper: FloatArray) -> FloatArray:
    """Keep a cell coordinate below the cell's upper edge, which rounding can reach: cells are half-open."""
    return np.where(value < upper, value, np.nextafter(upper, -np.inf))


# --- equations (6)-(9): the rise ---------------------------------------------------------------------------


def environment_temperature(params: AtmosphereParams, z: FloatArray) -> FloatArray:
    """Eq. (9): Te = Tsl_max - Ce Pvz."""
    return params.Tsl_max_C - params.Ce_per_m * z


def condensation_height(params: AtmosphereParams, z0: FloatArray, tv0: FloatArray) -> FloatArray:
    """Height at which a dry particle from (z0, Tv0) reaches Tdp: z0 + (Tv0 - Tdp) / Gd (1000 m by default)."""
    return z0 + (tv0 - params.Tdp_C) / params.dry_lapse_per_m


def euler_step(
    params: AtmosphereParams, z: FloatArray, uz: FloatArray, tv: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One explicit Euler step of eq. (6)-(9) for the vertical state; returns new (z, Uz, Tv) arrays.

    Exactly as printed: the force uses the state at t, the new position uses the OLD velocity, and the lapse
    rate is chosen by Tv(t). Every replay goes through this function, so a subset of particles advanced on its
    own gets the same bits as in the full run (elementwise float64 arithmetic does not depend on the batch).
    """
    te = params.Tsl_max_C - params.Ce_per_m * z  # eq. (9)
    force = params.Cb_N_per_C * (tv - te) - params.m_kg * params.g_m_s2  # eq. (6)
    uz_next = uz + params.dt_s * force / params.m_kg  # eq. (7)
    z_next = z + params.dt_s * uz  # eq. (7), old velocity
    lapse = np.where(tv >= params.Tdp_C, params.dry_lapse_per_m, params.moist_lapse_per_m)  # eq. (8)
    tv_next = tv - lapse * (z_next - z)
    return z_next, uz_next, tv_next


def advance(params: AtmosphereParams, wind: WindProfile, state: FloatArray) -> FloatArray:
    """One step of a state (k, 5): x, y moved by the wind at the particle's height (the old height, as eq. 7 moves
    z with the old velocity), then z, Uz, Tv by ``euler_step``. The forward pass and every replay go through here,
    so a subset advanced on its own gets the bits of the full run (elementwise float64 arithmetic)."""
    x, y, z, uz, tv = state.T
    if not wind.calm:
        drift = wind.velocity(z)
        x = x + params.dt_s * drift[:, 0]
        y = y + params.dt_s * drift[:, 1]
    z, uz, tv = euler_step(params, z, uz, tv)
    return np.stack([x, y, z, uz, tv], axis=1)


def _replay(params: AtmosphereParams, wind: WindProfile, state: FloatArray, n: int) -> FloatArray:
    for _ in range(n):
        state = advance(params, wind, state)
    return state


class VapourState(NamedTuple):
    """Particles at one step: positions (k, 3) in metres, vertical velocity (m/s), temperature (C)."""

    positions: FloatArray
    uz: FloatArray
    tv: FloatArray


@dataclass(frozen=True, eq=False)
class VapourRecord:
    """The forward pass: initial state, condensation steps, per-step counts and checkpoints; arrays read-only.

    Memory: 76 bytes per vapour particle (initial state, cell, condensation step, place and height), 8 more per
    condensation particle (its place in the order), and 40 bytes per condensation particle per checkpoint
    (40 / checkpoint_every bytes per step: 2.5 at the default 16, against 12 for a float32 path).
    """

    params: AtmosphereParams
    wind: WindProfile
    n_steps: int
    checkpoint_every: int
    x0: FloatArray
    y0: FloatArray
    z0: FloatArray
    tv0: FloatArray
    cell_ix: NDArray[np.int32]
    cell_iy: NDArray[np.int32]
    condensed_step: NDArray[np.int32]
    """Step at which each particle became a condensation particle, -1 if it had not by n_steps."""
    condensation_height: FloatArray
    """Pvz at the condensation step (NaN if none): the height of the cloud base this particle marks."""
    condensation_xy: FloatArray
    """(n, 2) x, y at the condensation step (NaN if none): where the cloud base this particle marks began."""
    condensation_order: NDArray[np.int64]
    """Particle numbers of the condensation particles sorted by (condensation step, number)."""
    condensation_rank: NDArray[np.int64]
    """Each particle's index in condensation_order, -1 if it never condensed."""
    n_condensed: NDArray[np.int64]
    """Nv(t): condensation particles existing at each step 0..n_steps (condensed at or before t)."""
    checkpoints: tuple[FloatArray, ...]
    """checkpoints[k]: (x, y, z, Uz, Tv) at step k * checkpoint_every of condensation_order[:len(checkpoints[k])],
    the particles condensed by the end of block k."""

    @property
    def n_particles(self) -> int:
        return int(self.z0.size)

    @property
    def n_vapour(self) -> NDArray[np.int64]:
        """Vapour particles not (yet) condensed at each step 0..n_steps."""
        return self.n_particles - self.n_condensed

    @property
    def first_condensation_step(self) -> int:
        """The step at which condensation begins (ts[1] of the mapping), -1 if it never does."""
        hits = np.flatnonzero(self.n_condensed)
        return int(hits[0]) if hits.size else -1

    @property
    def nbytes(self) -> int:
        arrays = (self.x0, self.y0, self.z0, self.tv0, self.cell_ix, self.cell_iy, self.condensed_step,
                  self.condensation_height, self.condensation_xy, self.condensation_order, self.condensation_rank,
                  self.n_condensed)
        return sum(a.nbytes for a in arrays) + self.checkpoint_nbytes

    @property
    def checkpoint_nbytes(self) -> int:
        return sum(c.nbytes for c in self.checkpoints)

    def condensation_ids(self, step: int) -> NDArray[np.int64]:
        """Particle numbers of the Nv(t) condensation particles existing at a step, in condensation order."""
        step = as_int("step", step, 0, self.n_steps)
        return self.condensation_order[: self.n_condensed[step]]

    def condensation_positions(self, step: int) -> FloatArray:
        """Positions (Nv(t), 3) at a step of the condensation particles existing then, in condensation order:
        the candidates for level-1 sources. At most checkpoint_every - 1 replayed steps."""
        step = as_int("step", step, 0, self.n_steps)
        count = int(self.n_condensed[step])
        return self._from_checkpoint(step, np.arange(count)).positions

    def positions(self, step: int, particles: NDArray[np.integer] | None = None) -> FloatArray:
        """Positions (k, 3) at a step of the given particle numbers (all by default), bit-identical to the run."""
        return self.state(step, particles).positions

    def state(self, step: int, particles: NDArray[np.integer] | None = None) -> VapourState:
        """Positions, Uz and Tv at a step; condensation particles replay from a checkpoint, the rest from t0."""
        step = as_int("step", step, 0, self.n_steps)
        if particles is None:
            ids = np.arange(self.n_particles)
        else:
            ids = np.asarray(particles)
            if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer):
                raise ValueError(f"particles must be a 1D array of particle numbers, got {ids.dtype} {ids.shape}")
            if ids.size and (ids.min() < 0 or ids.max() >= self.n_particles):
                raise ValueError(f"particle numbers must lie in [0, {self.n_particles}), got {ids.min()}..{ids.max()}")
        block = self.checkpoints[step // self.checkpoint_every]
        rank = self.condensation_rank[ids]
        near = (rank >= 0) & (rank < len(block))
        positions = np.empty((ids.size, 3))
        uz = np.empty(ids.size)
        tv = np.empty(ids.size)
        if near.any():
            part = self._from_checkpoint(step, rank[near])
            positions[near], uz[near], tv[near] = part
        far = ~near
        if far.any():
            sel = ids[far]
            start = np.stack([self.x0[sel], self.y0[sel], self.z0[sel], np.zeros(sel.size), self.tv0[sel]], axis=1)
            end = _replay(self.params, self.wind, start, step)
            positions[far], uz[far], tv[far] = end[:, :3], end[:, 3], end[:, 4]
        return VapourState(positions, uz, tv)

    def cloud_base_positions(self, step: int, particles: NDArray[np.integer]) -> FloatArray:
        """Where the cloud a condensation particle starts stands at a step: at the height where the particle
        condensed, carried only by the wind there (the particle itself keeps rising; a cloud's base stays on the
        condensation level). Particles not yet condensed: their own position."""
        ids = np.asarray(particles)
        done = (self.condensed_step[ids] >= 0) & (self.condensed_step[ids] <= step)
        positions = np.empty((ids.size, 3))
        if (~done).any():
            positions[~done] = self.positions(step, ids[~done])
        base = ids[done]
        height = self.condensation_height[base]
        elapsed = (step - self.condensed_step[base]) * self.params.dt_s
        positions[done, :2] = self.condensation_xy[base] + elapsed[:, None] * self.wind.velocity(height)
        positions[done, 2] = height
        return positions

    def _from_checkpoint(self, step: int, ranks: NDArray[np.int64]) -> VapourState:
        k = step // self.checkpoint_every
        end = _replay(self.params, self.wind, self.checkpoints[k][ranks], step - k * self.checkpoint_every)
        return VapourState(end[:, :3], end[:, 3], end[:, 4])


def simulate(
    params: AtmosphereParams,
    density: np.ndarray,
    n_steps: int,
    seed: int | np.random.SeedSequence,
    *,
    wind: WindProfile | None = None,
    checkpoint_every: int = 16,
) -> VapourRecord:
    """Generate the vapour particles and run the rise for n_steps; deterministic for a seed.

    Each step first marks the particles with Tv < Tdp as condensation particles (recording the step, height and
    place), then, in the next iteration, moves every particle, condensed or not, by eq. (6)-(9) and the ``wind``
    (none by default, as in the paper).
    """
    wind = wind or WindProfile()
    n_steps = as_int("n_steps", n_steps, 0)
    every = as_int("checkpoint_every", checkpoint_every, 1)
    rng = np.random.default_rng(as_seed(seed, allow_sequence=True))
    vapour = generate(params, density, rng)
    count = vapour.z.size

    condensed_step = np.full(count, -1, dtype=np.int32)
    height = np.full(count, np.nan)
    place = np.full((count, 2), np.nan)
    n_condensed = np.zeros(n_steps + 1, dtype=np.int64)
    chunks: list[NDArray[np.int64]] = []
    checkpoints: list[FloatArray] = []
    snapshot: FloatArray | None = None
    total = 0
    state = np.stack([vapour.x, vapour.y, vapour.z, np.zeros(count), vapour.tv], axis=1)
    for step in range(n_steps + 1):
        if step:
            state = advance(params, wind, state)
        if step % every == 0:
            snapshot = state
        new = np.flatnonzero((condensed_step < 0) & (state[:, 4] < params.Tdp_C))
        if new.size:
            condensed_step[new] = step
            height[new] = state[new, 2]
            place[new] = state[new, :2]
            chunks.append(new)
            total += new.size
        n_condensed[step] = total
        if step % every == every - 1 or step == n_steps:
            order = np.concatenate(chunks) if chunks else np.zeros(0, dtype=np.int64)
            checkpoints.append(snapshot[order])  # type: ignore[index]
            snapshot = None

    order = np.concatenate(chunks).astype(np.int64) if chunks else np.zeros(0, dtype=np.int64)
    rank = np.full(count, -1, dtype=np.int64)
    rank[order] = np.arange(order.size)
    arrays = (vapour.x, vapour.y, vapour.z, vapour.tv, vapour.cell_ix, vapour.cell_iy, condensed_step, height,
              place, order, rank, n_condensed, *checkpoints)
    for array in arrays:
        array.flags.writeable = False
    return VapourRecord(
        params=params,
        wind=wind,
        n_steps=n_steps,
        checkpoint_every=every,
        x0=vapour.x,
        y0=vapour.y,
        z0=vapour.z,
        tv0=vapour.tv,
        cell_ix=vapour.cell_ix,
        cell_iy=vapour.cell_iy,
        condensed_step=condensed_step,
        condensation_height=height,
        condensation_xy=place,
        condensation_order=order,
        condensation_rank=rank,
        n_condensed=n_condensed,
        checkpoints=tuple(checkpoints),
    )
