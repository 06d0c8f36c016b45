"""``render``: a cloud-water grid, a camera and the lights in, a linear HDR image out.

Two shadings share one integrator (emission-absorption along each camera ray, accumulated front to back):

``"physical"`` (default)
    Extinction ``sigma_t = extinction_per_qc * q_c``; scattering ``sigma_s = albedo * sigma_t``. The sunlight
    reaching every voxel is precomputed by one plane-by-plane sweep away from the sun (optical depth ``tau_sun``).
    Along a camera ray, each segment of length ``dt`` (sampled trilinearly at its midpoint) adds
    ``T * albedo * J * (1 - exp(-sigma_t dt))`` and multiplies the transmittance ``T`` by ``exp(-sigma_t dt)``, with
    the source::

        J = E_sun * sum_{o < N} a^o p(cos; c^o g) exp(-b^o tau_sun)                  (sun, octaves)
            + 1/2 L_sky exp(-k tau_up) + 1/2 L_below exp(-k tau_down)                  (ambient)

    ``p`` is the two-lobe Henyey-Greenstein phase function. By default (``ms_model="path"``) the march keeps
    ``N = 1``, exact single scattering of the sun, and the sun's multiply scattered light is path-traced on cells
    of at most ``ms_pixels`` and added per pixel in proportion to its opacity (``cumuliform.render.scatter``;
    docs/rendering.md section 4.1). ``ms_model="octaves"``: the octave sum (Wrenninge et al., "Oz: The Great and
    Volumetric", SIGGRAPH 2013 talk) approximates multiple scattering in the march instead.
    ``tau_up``/``tau_down``: optical depth straight up/down to the grid's boundary; ``L_below``: the lit ground's
    radiance under the column (or the sky without a ground).
``"paper"``
    Abdukadir et al. section 6.3: emission-absorption volume rendering with primary (single) scattering of light
    from one direction (the sun), voxels blended back to front. Implemented as the same integrator with: one
    sample per voxel slice (step = 1 voxel, no jitter), single scattering (``N = 1``), an isotropic phase
    function and an unoccluded ambient term ``1/2 (L_sky + L_below)`` (``k = 0``). Front-to-back accumulation of
    ``alpha_i = 1 - exp(-sigma_t h)``, ``colour_i = albedo J_i`` is algebraically the same image as back-to-front
    "over" blending of the same slices (``tests/test_render.py`` checks it against a NumPy back-to-front loop).

After the cloud, a ray adds ``T`` times the ground's radiance where it meets the plane z = 0, else the sky's.

The sky is a ``lights.Sky`` (one radiance from every direction: the uniform model) or a ``sky.SkyView`` (the
physical clear sky of ``cumuliform.render.sky``): then the background is the sky's radiance per direction with
the sun disk, the sun's irradiance and the upper hemisphere's skylight follow the grid's levels (red at sunset),
the ground is lit by the transmitted sun and the sky's irradiance (``Ground.texture`` optional), the path tracer's
paths that leave the cloud bring back the sky's light, and the haze between the camera and the cloud or the
ground (aerial perspective) is composited once per ray at the cloud's opacity-weighted depth.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal, NamedTuple

import numba
import numpy as np

from cumuliform.grid import GridSpec
from cumuliform.render import kernels, scatter, sky_kernels
from cumuliform.render.camera import Camera
from cumuliform.render.lights import Ground, Sky, Sun
from cumuliform.render.sky import SkyView
from cumuliform.validation import as_int, as_real, as_seed

__all__ = ["RenderSettings", "render", "sun_optical_depth", "grid_frame", "view_fits", "SHADINGS", "MS_MODELS",
           "EXTINCTION_PER_QC"]

SHADINGS = ("physical", "paper")
MS_MODELS = ("path", "octaves")
MS_FILTER_RANGE = 2.0
"""Range (natural log of the march's radiance per unit opacity) of the multiple-scattering filter's guide."""
MS_FILTER_KAPPA = 2.0
"""How many standard deviations of their noise two cells' estimates may differ by and still mix, in the second
order's filter (measured on the whole multiple scattering, before it was split: 1 gave 10 % error on the
validation side view against 7 % with 2; 3 and 4 blurred the rims toward the sun again)."""
MS_FILTER_RIDGE = 0.1
"""Ridge added to the variance of the guide in the filter's slope (squared natural log): a window whose march
radiance barely varies fits a mean, not a line through its noise (0.01 and 0.1 measured the same)."""
MS_FILTER_SECOND = 2.0 / 3.0
"""The second order's spatial sigma, as a share of ``ms_filter``. The second order and the higher orders are
filtered apart. The second carries the rims' sharp light and little noise (1-7 % of the image's mean on the nine
accuracy views, unfiltered); the orders from the third on carry nearly all of it (13-24 %), in smooth light.
Filtered together, one noise term served both: the bodies' diffuse light mixed too little, and its noise blurred
the rims (docs/rendering.md section 4.1: four seeds, nine views, 9.78 -> 8.56 % against the exact path tracer,
with the rest's own guide)."""
MS_FILTER_REST_RANGE = 0.15
"""Range of the rest's range term, on the weight window's importance at the second vertex itself (0..1: how
deep the paths' second vertices lie toward the sun, which the diffuse light follows), whose log is the rest's
guide. On the importance, not its log, so that the deep shadowed cells (all near 0) mix freely and the lit ones
do not (0.05: 9.06 %, 0.25: 8.66 %, 0.4: 8.70 %, with the noise term 2.5; on the log, range 0.5: 8.72 %, 1:
8.81 %, 2: 8.84 %)."""
MS_FILTER_REST_RIDGE = 0.02
"""Ridge on the rest's guide slope (measured with the range term on the log: 0.1 8.77 %, 0.005 8.74 %, 0.02
8.72 %)."""
MS_FILTER_REST_KAPPA = 3.0
"""The noise term's scale for the rest, whose noise is larger and whose light smoother than the second order's
(with today's range term, 2: 8.92 %, 2.5: 8.64 %, 3: 8.56 %, every view at least as good as with 2.5; with the
range on the log, 3 had made fig6 toward the sun worse, 17.8 %)."""
MS_FILTER_OWN_NOISE_PATHS = 16
"""A cell with at least this many paths has its own noise in the filter's range term; one with fewer, the mean
of its 3 x 3 neighbours' (a few paths say little about their spread). Pooled everywhere, a silver lining's cells
(hundreds of paths each) took their noisier neighbours' noise and mixed with them: four seeds, the nine accuracy
views, 6.92 -> 6.87 % (fig6 toward the sun 13.01 -> 12.78 %)."""

MS_FILTER_REST_SIGMAS = (1.0, 2.0 / 3.0)
"""The rest's spatial sigmas, as shares of ``ms_filter``: each cell takes the fit whose estimated error is least
(``_sure_choice``). Toward the sun the light is all rims one to four cells thick, where the light per unit
opacity doubles from one cell to the next; there the one wide fit took away about as much noise as it added
blur (fig6 toward the sun over eight seeds: the mean image 8.0 % from the exact path tracer's filtered, 4.4 %
unfiltered, each seed 10.8 % and 11.4 %). Eight seeds, the nine accuracy views: 6.19 % with the wide one alone,
6.09 % choosing between 1.5 and 1 cells (every view as good or better; fig6 toward the sun 10.83 -> 10.55 %), 6.14
% among 1.5, 1 and 0.75; the narrow one alone (1 cell) 6.13 % (docs/rendering.md section 4.1)."""

MS_SECOND_NOISE_SCALE = 0.67
"""The second order's noise, as its paths' sample variance says, times this in its Stein choice between the fit
and the cell's own estimate (``_sure_choice``). Its directions out of the first vertex come from a quasi-random
sequence (``scatter.SEQUENCE_STEPS``), so the paths of a cell are not independent and spread less than their
sample variance says: over eight seeds the cells' actual variance (weighted by their opacity squared, as the
image shows them) was 0.74 of the estimate on fig6 toward the sun, 0.73 on the primitive toward the sun, 0.80 on
fig6 from below and 0.90 on the validation cloud from the side (the rest's, whose walks are pseudo-random and
whose tails are pooled, 1.47, 1.21, 1.37 and 0.95 times it). With the estimate as it is the choice kept the fit
on the rims, where it blurs: eight seeds of the sixteenth session's kernel, offline, fig6 toward the sun 10.55 %
with the fit alone, 10.38 % with the choice, 10.33 % with 0.67, 10.27 % with 0.5 (the validation views 0.1
points worse), 10.20 % with the second order unfiltered everywhere (but fig6 from below 8.98 % against 8.29 %)."""

MS_FILTER_SURE_RADIUS = 3
"""Radius (cells) of the neighbourhood over which ``_sure_choice`` sums each fit's error terms (eight seeds, the
nine views: 6.11 % over 5 x 5, 6.09 % over 7 x 7; with 0.75 cells for the narrow fit, 6.23 % over 3 x 3 and
6.17 % over 5 x 5)."""

MS_FILTER_IMPORTANCE_FLOOR = 1e-4
"""Least importance in the rest's guide (cells no path's second vertex reached, 0 there)."""
MS_FILTER_OPACITY_RIDGE = 0.005
"""Ridge added to the variance of the opacity, the filter's second regressor: inside a cloud the opacity is 1
everywhere and the term drops out; at a silhouette the fit follows how the light per unit opacity changes with
it, where a fit against the guide alone blurred the rims by about a pixel (averaged over four seeds, the nine
accuracy views 10.48 -> 9.78 % against the exact path tracer, every one lower; ridge 0 was better on six views
but 0.3 points worse on fig6's side view; the log of the opacity instead was 9.95 %; docs/rendering.md
section 4.1)."""
ANTIALIAS_FINE = 4
"""Rays per axis of the anti-aliasing's second level, where the first level's 2 x 2 rays changed a pixel most."""
ANTIALIAS_SUPERSAMPLE = 2
"""Rays per axis of the anti-aliasing's first level: with one level, 2 x 2 reached 4.3 % of 4 x 4 supersampling on
fig5 at 160 x 90 for half a ray more per pixel, where 3 x 3 reached 5.5 % and 4 x 4 6.2 % (fewer pixels fit the
budget)."""

EXTINCTION_PER_QC = 100.0
"""Default extinction (1/m) per unit cloud-water mixing ratio (kg/kg): sigma_t = 100 q_c, so q_c = 0.5 g/kg gives
0.05 /m (a 20 m mean free path). From sigma_t = 3 LWC / (2 rho_w r_e) with LWC = rho_air q_c, rho_air = 1.0 kg/m^3,
rho_w = 1000 kg/m^3 and an effective droplet radius r_e = 15 micrometres (geometric-optics extinction efficiency
2)."""


@dataclass(frozen=True)
class RenderSettings:
    """Every knob of ``render`` (docs/rendering.md has the table and the reasons for the defaults).

    ``"paper"`` shading uses only ``extinction_per_qc``, ``albedo``, ``supersample``, ``min_transmittance`` and
    ``threads``.
    """

    extinction_per_qc: float = EXTINCTION_PER_QC
    """sigma_t (1/m) per q_c (kg/kg)."""
    albedo: float = 0.99
    """Single-scattering albedo sigma_s / sigma_t, in [0, 1]."""
    g_forward: float = 0.8
    """Henyey-Greenstein asymmetry of the forward lobe (the silver lining), in (-1, 1)."""
    g_back: float = -0.3
    """Asymmetry of the backward lobe, in (-1, 1)."""
    back_weight: float = 0.2
    """Weight w of the back lobe: p = (1 - w) HG(g_forward) + w HG(g_back); in [0, 1]."""
    multiple_scattering: bool = True
    """Add the sun's multiply scattered light (``ms_model``); False: single scattering only."""
    ms_model: Literal["path", "octaves"] = "path"
    """``"path"``: path-traced (``cumuliform.render.scatter``: within a few per cent of Mitsuba's multiple
    scattering, docs/rendering.md); ``"octaves"``: the octave approximation (fast, about half as bright as a path
    tracer on thick clouds)."""
    ms_samples: int = 128
    """``"path"``: paths per multiple-scattering cell on average (1..65536; a quarter evenly, the rest where the
    first quarter's paths disagree most), fewer where ``ms_paths`` runs out; the noise falls as
    1/sqrt(samples)."""
    ms_paths: int = 400_000
    """``"path"``: the most paths per image (>= 1): a time budget (about 1.5 s here for fig8's frame of thick
    clouds at 1280 x 720). Cells with cloud share it: min(ms_samples, ms_paths // cells with cloud) each on
    average, at least one."""
    ms_pixels: int = 20000
    """``"path"``: the most multiple-scattering cells per image (>= 1): larger images trace one cell per block of
    n x n pixels, n the smallest that fits, and interpolate (multiply scattered light is smooth)."""
    ms_delta_m: bool = True
    """``"path"``: walk the delta-M-scaled medium from the third scattering on (2-3x less variance, within 1 % on
    the validation views); False: the exact estimator (a reference)."""
    ms_pool: bool = True
    """``"path"``: the paths whose third vertices lie in one small cell of space share the light they find beyond
    it (path-space filtering: 15 % less error over the nine accuracy views); False: each path keeps its own (a
    reference)."""
    ms_filter: float = 1.5
    """``"path"``: standard deviation (cells) of the spatial weight of the filter that smooths the multiple
    scattering per unit opacity from the third order on (where it is wide: ``MS_FILTER_REST_SIGMAS``); the second
    order's is ``MS_FILTER_SECOND`` of it (local planes against a guide and the opacity, ``_local_fits``; 0: none;
    0..8)."""
    octaves: int = 8
    """N of the octave sum (1..16); 1 is single scattering. With a = b = 1/2 the sum falls off like 1/tau_sun up to
    tau_sun ~ 2^(N-1), as diffuse light does in a thick cloud: 8 octaves light cloud interiors and bases down to
    optical depths of about 100."""
    octave_scattering: float = 0.5
    """a: octave o scatters a^o sigma_s (0 < a <= 1)."""
    octave_extinction: float = 0.5
    """b: octave o sees the sun through b^o tau_sun (0 < b <= 1). Wrenninge: keep a <= b."""
    octave_phase: float = 0.5
    """c: octave o uses the asymmetries c^o g (0 <= c <= 1): deeper light is more diffuse."""
    ambient_attenuation: float = 0.5
    """k: ambient light reaches a point through exp(-k tau) of the column above (sky) and below (ground);
    0 leaves it unoccluded. Also dims the sky light on the ground under the cloud. >= 0."""
    step_voxels: float = 0.5
    """Camera-ray step, in voxels (0.05..4)."""
    supersample: int = 1
    """Each pixel averages supersample^2 rays on a regular sub-pixel grid (a box filter, like Mitsuba's ``box``
    pixel filter); 1: one ray through the pixel centre, plus ``antialias``. 1..8."""
    antialias: bool = True
    """With supersample 1: march the pixels that differ most from a neighbour again with 2 x 2 rays, and those the
    2 x 2 rays changed most with 4 x 4 (adaptive supersampling of silhouettes, thin rims and shadow edges)."""
    antialias_budget: float = 2.0
    """Extra rays of ``antialias`` at most, per pixel (0..8), half of them the first level's. fig5 at 160 x 90
    takes 1.0 (its first level's whole share; 1.5 % from 4 x 4 supersampling, 1.9 % with a budget of 1.0), at
    1280 x 720 0.03; the small, high-contrast views toward the sun take it all (fig6's: 12.98 -> 12.33 % against
    the exact path tracer, four seeds; docs/rendering.md section 4)."""
    antialias_tolerance: float = 0.02
    """Each level of ``antialias`` stops once the pixels it leaves have an error estimate (their contrast; the
    change the first level made) whose RMS is at most this fraction of the image's mean radiance (0..1; 0: the
    whole budget). fig5 at 160 x 90 takes the whole budget, at 1280 x 720 0.8 % of its pixels get 2 x 2 rays and
    none 4 x 4 (docs/rendering.md section 4)."""
    jitter: bool = True
    """Offset each pixel's step lattice by a hashed random fraction of a step (no banding; deterministic)."""
    seed: int = 0
    """Seed of the jitter."""
    min_transmittance: float = 1e-3
    """A ray stops once its transmittance falls below this (0 disables; < 0.1)."""
    threads: int | None = None
    """Numba threads for the kernels; None keeps ``numba.get_num_threads()``."""

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "extinction_per_qc", as_real("settings.extinction_per_qc", self.extinction_per_qc, 0.0, 1e9))
        s(self, "albedo", as_real("settings.albedo", self.albedo, 0.0, 1.0))
        s(self, "g_forward", as_real("settings.g_forward", self.g_forward, -0.99, 0.99))
        s(self, "g_back", as_real("settings.g_back", self.g_back, -0.99, 0.99))
        s(self, "back_weight", as_real("settings.back_weight", self.back_weight, 0.0, 1.0))
        s(self, "multiple_scattering", _as_bool("multiple_scattering", self.multiple_scattering))
        if self.ms_model not in MS_MODELS:
            raise ValueError(f"settings.ms_model must be one of {MS_MODELS}, got {self.ms_model!r}")
        s(self, "ms_samples", as_int("settings.ms_samples", self.ms_samples, 1, 65536))
        s(self, "ms_pixels", as_int("settings.ms_pixels", self.ms_pixels, 1))
        s(self, "ms_paths", as_int("settings.ms_paths", self.ms_paths, 1))
        s(self, "ms_filter", as_real("settings.ms_filter", self.ms_filter, 0.0, 8.0))
        s(self, "ms_delta_m", _as_bool("ms_delta_m", self.ms_delta_m))
        s(self, "ms_pool", _as_bool("ms_pool", self.ms_pool))
        s(self, "octaves", as_int("settings.octaves", self.octaves, 1, 16))
        s(self, "octave_scattering", as_real("settings.octave_scattering", self.octave_scattering, 1e-6, 1.0))
        s(self, "octave_extinction", as_real("settings.octave_extinction", self.octave_extinction, 1e-6, 1.0))
        s(self, "octave_phase", as_real("settings.octave_phase", self.octave_phase, 0.0, 1.0))
        s(self, "ambient_attenuation", as_real("settings.ambient_attenuation", self.ambient_attenuation, 0.0, 1e3))
        s(self, "step_voxels", as_real("settings.step_voxels", self.step_voxels, 0.05, 4.0))
        s(self, "supersample", as_int("settings.supersample", self.supersample, 1, 8))
        s(self, "antialias", _as_bool("antialias", self.antialias))
        s(self, "antialias_budget", as_real("settings.antialias_budget", self.antialias_budget, 0.0, 8.0))
        s(self, "antialias_tolerance", as_real("settings.antialias_tolerance", self.antialias_tolerance, 0.0, 1.0))
        s(self, "jitter", _as_bool("jitter", self.jitter))
        try:
            s(self, "seed", as_seed(self.seed))
        except ValueError as err:
            raise ValueError(f"settings.{err}") from None
        s(self, "min_transmittance", as_real("settings.min_transmittance", self.min_transmittance, 0.0, 0.1))
        if self.threads is not None:
            s(self, "threads", as_int("settings.threads", self.threads, 1, numba.config.NUMBA_NUM_THREADS))

    def replace(self, **changes: object) -> RenderSettings:
        return replace(self, **changes)


def _as_bool(name: str, value: object) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"settings.{name} must be a bool, got {value!r}")
    return bool(value)


def grid_frame(grid: GridSpec, shape: tuple[int, ...] | None = None) -> tuple[np.ndarray, float]:
    """``(origin (3,), voxel_size)`` of ``grid``, whose shape must be the density's."""
    if not isinstance(grid, GridSpec):
        raise ValueError(f"grid must be a cumuliform.grid.GridSpec, got {type(grid).__name__}")
    if shape is not None and grid.shape != tuple(shape):
        raise ValueError(f"grid shape {grid.shape} does not match density shape {tuple(shape)} (nz, ny, nx)")
    return grid.origin.copy(), grid.voxel_size


def _check_density(density: object) -> np.ndarray:
    if not isinstance(density, np.ndarray):
        raise ValueError(f"density must be a numpy array (nz, ny, nx), got {type(density).__name__}")
    if density.ndim != 3:
        raise ValueError(f"density must be a 3-D array (nz, ny, nx), got shape {density.shape}")
    if min(density.shape) < 1:
        raise ValueError(f"density must have at least one voxel on every axis, got shape {density.shape}")
    if not np.issubdtype(density.dtype, np.floating) and not np.issubdtype(density.dtype, np.integer):
        raise ValueError(f"density must hold real numbers, got dtype {density.dtype}")
    d = np.ascontiguousarray(density, dtype=np.float32)
    lo, hi = float(d.min()), float(d.max())
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError("density must be finite (found NaN or inf)")
    if lo < 0.0:
        raise ValueError(f"density must be non-negative (cloud-water mixing ratio, kg/kg), found {lo:g}")
    return d


def _sweep_layout(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(perm, iperm, comps): the sweep's axis order for a world direction: its axis m is the density's axis
    ``perm[m]`` (0 = z, 1 = y, 2 = x), axis 0 the direction's dominant one; ``comps`` the direction in that order."""
    comps = np.array([direction[2], direction[1], direction[0]])  # array axis order (z, y, x)
    axis = int(np.argmax(np.abs(comps)))
    perm = np.array([axis] + [a for a in range(3) if a != axis], dtype=np.int64)
    return perm, np.argsort(perm).astype(np.int64), comps[perm].astype(np.float64)


def _sweep(density: np.ndarray, scale: float, h: float, direction: np.ndarray) -> tuple[np.ndarray, ...]:
    """(tau_p, perm, iperm, comps): optical depth toward ``direction`` (world, unit) of every voxel, in the
    sweep's layout (see ``_sweep_layout``)."""
    perm, iperm, comps = _sweep_layout(direction)
    moved = density if perm[0] == 0 else kernels.permuted(density, perm)
    tau = kernels.sweep_optical_depth(moved, scale, h, comps[0], comps[1], comps[2])
    return tau, perm, iperm, comps


def sun_optical_depth(density: np.ndarray, grid: object, direction: object,
                      extinction_per_qc: float = EXTINCTION_PER_QC) -> np.ndarray:
    """Optical depth (float32, (nz, ny, nx)) from every voxel centre toward ``direction`` (toward the sun) to the
    grid's boundary, by the plane-by-plane sweep."""
    d = _check_density(density)
    _, h = grid_frame(grid, d.shape)
    direction = Sun(direction=direction).direction
    k = as_real("extinction_per_qc", extinction_per_qc, 0.0, 1e9)
    tau, _, iperm, _ = _sweep(d, k, h, direction)
    return kernels.permuted(tau, iperm)


class _Threads:
    """Run with ``n`` Numba threads, then restore the previous count."""

    def __init__(self, n: int | None) -> None:
        self.n = n
        self.before = 0

    def __enter__(self) -> None:
        if self.n is not None:
            self.before = numba.get_num_threads()
            numba.set_num_threads(self.n)

    def __exit__(self, *exc: object) -> None:
        if self.n is not None:
            numba.set_num_threads(self.before)


VIEW_TOLERANCE_M = 2000.0
"""How far (m) a camera may be from where its ``SkyView`` was built: the aerial-perspective table starts there.
Horizontally the tables barely change (a 10 km move tilts the vertical by 0.09 degrees); the altitude may differ
by 1 % (at least 10 m)."""


def view_fits(view: SkyView, position: np.ndarray) -> bool:
    """Whether ``view``'s tables serve a camera at ``position`` (see ``VIEW_TOLERANCE_M``)."""
    offset = np.asarray(position, dtype=np.float64) - view.camera
    return (math.hypot(offset[0], offset[1]) <= VIEW_TOLERANCE_M
            and abs(offset[2]) <= max(10.0, 0.01 * abs(float(view.camera[2]))))


class _Environment(NamedTuple):
    """The lights as the kernels take them (``kernels`` module docstring): under the uniform model the physical
    fields are small placeholders."""

    physical: bool
    sun_z: np.ndarray
    sky_up_z: np.ndarray
    e_sky: np.ndarray
    tile: np.ndarray
    tile_scale: float
    has_texture: bool
    skyview: np.ndarray
    trans_rgb: np.ndarray
    geo: np.ndarray
    atm: np.ndarray
    ap: np.ndarray
    aerial: bool
    below_sun: np.ndarray
    below_sky: np.ndarray
    below_albedo: np.ndarray
    ground_far: np.ndarray


def _environment(sky: Sky | SkyView | None, sun_irr: np.ndarray, sky_rad: np.ndarray, ground: Ground | None,
                 ground_albedo: np.ndarray, origin: np.ndarray, h: float, nz: int, ny: int, nx: int,
                 sun_dir: np.ndarray) -> _Environment:
    """The kernels' view of the lights. Physical: the sun's irradiance and the upper sky's mean radiance at every
    grid level (at the grid's centre column), the sky's irradiance on the ground, and what the columns under the
    cloud receive (``kernels.below_radiance`` with the ground's mean albedo, or the lower sky without a ground)."""
    texture = ground.texture if ground is not None else None
    tile = np.ascontiguousarray(texture.tile if texture is not None else np.zeros((1, 1, 3), np.float32))
    tile_scale = float(texture.scale) if texture is not None else 1.0
    below_albedo = np.asarray(tile.reshape(-1, 3).mean(axis=0) if texture is not None else ground_albedo,
                              dtype=np.float64)
    if not isinstance(sky, SkyView):
        none = np.zeros((1, 3))
        return _Environment(False, none, none, np.zeros(3), tile, tile_scale, texture is not None,
                            np.zeros((2, 2, 3), np.float32), np.zeros((2, 2, 3), np.float32),
                            np.zeros(sky_kernels.N_GEO), np.zeros(sky_kernels.N_ATM),
                            np.zeros((2, 2, 2, 6), np.float32), False, sun_irr, sky_rad, below_albedo, np.zeros(3))
    t = sky.tables
    scale = sun_irr / t.geo[sky_kernels.G_E0]
    z = origin[2] + (np.arange(nz) + 0.5) * h
    centre = origin[:2] + 0.5 * h * np.array([nx, ny])
    levels = np.column_stack([np.full(nz, centre[0]), np.full(nz, centre[1]), z])
    sun_z = np.ascontiguousarray(sky.sun_irradiance(levels) * scale, dtype=np.float64)
    light = sky.skylight(np.append(z, 0.0))
    sky_up_z = np.ascontiguousarray(light.upper[:-1], dtype=np.float64)
    e_sky = np.asarray(light.irradiance[-1], dtype=np.float64)
    e_sun_ground = sky.sun_irradiance(np.array([centre[0], centre[1], 0.0])).astype(np.float64) * scale
    below_sky = e_sky / math.pi if ground is not None else np.asarray(light.lower[0], dtype=np.float64)
    # the unshadowed ground outside the grid's footprint, for paths that leave the grid downward
    ground_far = below_albedo / math.pi * (e_sun_ground * max(sun_dir[2], 0.0) + e_sky)
    return _Environment(True, sun_z, sky_up_z, e_sky, tile, tile_scale, texture is not None, t.skyview,
                        t.trans_rgb, t.geo, t.atm, t.ap, sky.atmosphere.settings.aerial_perspective, e_sun_ground,
                        below_sky, below_albedo, ground_far)


def render(
    density: np.ndarray,
    grid: object,
    camera: Camera,
    sun: Sun | None = None,
    sky: Sky | SkyView | None = None,
    ground: Ground | None = None,
    shading: Literal["physical", "paper"] = "physical",
    settings: RenderSettings | None = None,
) -> np.ndarray:
    """Linear HDR radiance, float32 (camera.height, camera.width, 3).

    density: (nz, ny, nx) cloud-water mixing ratio q_c in kg/kg, >= 0, indexed [z, y, x].
    grid:    the ``cumuliform.grid.GridSpec`` of the density.
    camera:  a ``Camera``.
    sun, sky, ground: the lights; None leaves one out (no sun: no direct light; no sky: black background and no
             ambient; no ground: rays and ambient from below see the sky). ``sky`` is a uniform ``Sky`` or the
             physical sky of ``cumuliform.render.sky`` (``Atmosphere(...).view(camera.position, sun.direction)``);
             with it, ``sun`` is the sun above the atmosphere (its direction must be the view's) and the
             atmosphere colours its light.
    shading: ``"physical"`` (default) or ``"paper"`` (see the module docstring).
    settings: ``RenderSettings`` (defaults if None).
    """
    d = _check_density(density)
    origin, h = grid_frame(grid, d.shape)
    if not isinstance(camera, Camera):
        raise ValueError(f"camera must be a cumuliform.render.Camera, got {type(camera).__name__}")
    for name, value, kinds, names in (
            ("sun", sun, Sun, "cumuliform.render.Sun"),
            ("sky", sky, (Sky, SkyView), "cumuliform.render.Sky or cumuliform.render.sky.SkyView"),
            ("ground", ground, Ground, "cumuliform.render.Ground")):
        if value is not None and not isinstance(value, kinds):
            raise ValueError(f"{name} must be a {names} or None, got {type(value).__name__}")
    if isinstance(sky, SkyView):
        if sun is not None and float(np.dot(sun.direction, sky.sun_direction)) < 1.0 - 1e-9:
            raise ValueError(f"sun direction {tuple(np.round(sun.direction, 4))} must be the physical sky's "
                             f"{tuple(np.round(sky.sun_direction, 4))} (build the view with this sun)")
        if not view_fits(sky, camera.position):
            raise ValueError(f"the physical sky's view was built for a camera at {tuple(sky.camera.round(1))}, too "
                             f"far from this camera at {tuple(camera.position.round(1))}: build it with "
                             "Atmosphere.view(camera.position, sun.direction)")
    if shading not in SHADINGS:
        raise ValueError(f"shading must be one of {SHADINGS}, got {shading!r}")
    if settings is None:
        settings = RenderSettings()
    if not isinstance(settings, RenderSettings):
        raise ValueError(f"settings must be a cumuliform.render.RenderSettings or None, got {type(settings).__name__}")

    k = settings.extinction_per_qc
    if shading == "paper":
        n_oct = 1
        g_f, g_b, w_b = 0.0, 0.0, 0.0
        amb_k = 0.0
        step = h
        jitter = False
    else:
        n_oct = settings.octaves if settings.multiple_scattering and settings.ms_model == "octaves" else 1
        g_f, g_b, w_b = settings.g_forward, settings.g_back, settings.back_weight
        amb_k = settings.ambient_attenuation
        step = settings.step_voxels * h
        jitter = settings.jitter
    o = np.arange(n_oct, dtype=np.float64)
    oct_a = settings.octave_scattering ** o
    oct_b = settings.octave_extinction ** o
    # sunlight on the ground under a cloud: the octave-summed transmittance whenever multiple scattering is on
    # (the path tracer does not follow light to the ground), so thick clouds' shadows are not black
    g_oct = np.arange(settings.octaves if shading == "physical" and settings.multiple_scattering else 1,
                      dtype=np.float64)
    ground_a = settings.octave_scattering ** g_oct
    ground_b = settings.octave_extinction ** g_oct
    oct_c = settings.octave_phase ** o

    sun_dir = np.array(sun.direction if sun is not None else (0.0, 0.0, 1.0), dtype=np.float64)
    sun_irr = np.array(sun.irradiance if sun is not None else np.zeros(3), dtype=np.float64)
    sky_rad = np.array(sky.radiance if isinstance(sky, Sky) else np.zeros(3), dtype=np.float64)
    ground_albedo = np.array(ground.albedo if ground is not None else np.zeros(3), dtype=np.float64)
    env = _environment(sky, sun_irr, sky_rad, ground, ground_albedo, origin, h, *d.shape, sun_dir)
    path_traced = (shading == "physical" and settings.multiple_scattering and settings.ms_model == "path" and k > 0.0
                   and (env.physical or (sun is not None and float(sun_irr.max()) > 0.0)))
    # under the physical sky the path tracer carries the sky's and the ground's light on the cloud (all orders);
    # the march's ambient term, an isotropic-phase approximation of their first scattering, would count it twice
    use_ambient = (sky is not None or ground is not None) and not (path_traced and env.physical)

    with _Threads(settings.threads):
        maxima = kernels.brick_maxima(d, (kernels.SUN_BRICK, kernels.BRICK))
        if sun is not None and float(sun_irr.max()) > 0.0 and k > 0.0:
            tau_p, perm, iperm, sp = _sweep(d, k, h, sun_dir)
            sun_occ = kernels.occupied(maxima[kernels.SUN_BRICK])
        else:
            perm, iperm, sp = _sweep_layout(sun_dir)
            tau_p = np.zeros(tuple(d.shape[a] for a in perm), dtype=np.float32)
            sun_occ = np.zeros((1, 1, 1), dtype=np.uint8)  # every brick empty: no march toward a missing sun
        tau_up = np.zeros((1, 1, 1), dtype=np.float32)  # read only by the march's ambient term
        if amb_k > 0.0 and use_ambient:
            tau_up, tau_col = kernels.column_optical_depth(d, k, h)
        elif amb_k > 0.0 and ground is not None:  # the ground's sky occlusion only: column_optical_depth's tau_col
            tau_col = (d.sum(axis=0, dtype=np.float64) * (k * h)).astype(np.float32)
        else:
            tau_col = np.zeros(d.shape[1:], dtype=np.float32)
        below = kernels.below_radiance(tau_p, perm, iperm, sp, sun_occ, d, k, tau_col, origin, h, sun_dir,
                                       env.below_sun, env.below_sky, env.below_albedo, ground is not None, amb_k,
                                       ground_a, ground_b)
        occ = kernels.occupied(maxima[kernels.BRICK])
        clear = kernels.brick_clearance(occ > 0)  # the path tracer's too: its bricks are these (scatter.MS_BRICK)
        forward, right, true_up = camera.basis()
        out = np.empty((camera.height, camera.width, 3), dtype=np.float32)
        alpha = np.empty((camera.height, camera.width), dtype=np.float32)
        tint = np.zeros((camera.height, camera.width, 6) if env.physical else (1, 1, 6), dtype=np.float32)

        def march(pixels: np.ndarray, supersample: int) -> None:
            kernels.render_kernel(
                d, k, tau_p, perm, iperm, sp, sun_occ, tau_up, tau_col, below, occ, clear, kernels.BRICK, origin, h,
                camera.position.astype(np.float64), forward, right, true_up,
                math.tan(math.radians(camera.fov_deg) / 2.0), camera.width, camera.height, supersample,
                sun_dir, sun_irr, sky_rad, sky is not None, ground is not None, ground_albedo,
                settings.albedo, g_f, g_b, w_b, oct_a, oct_b, oct_c, settings.octave_extinction == 0.5, amb_k,
                use_ambient, step, jitter, settings.seed, settings.min_transmittance, pixels, out, alpha,
                ground_a, ground_b, env.physical, env.sun_z, env.sky_up_z, env.e_sky, env.tile, env.tile_scale,
                env.has_texture, env.skyview, env.trans_rgb, env.geo, env.atm, env.ap, env.aerial, tint,
            )

        march(np.arange(camera.width * camera.height, dtype=np.int64), settings.supersample)
        if shading == "physical" and settings.antialias and settings.supersample == 1:
            _antialias(out, settings.antialias_budget, settings.antialias_tolerance, march)
        if path_traced:
            light = _path_traced(d, k, maxima[kernels.BRICK], clear, tau_p, perm, iperm, sp, sun_occ, origin, h,
                                 camera, sun_dir, float(sun_irr.mean()), settings, alpha, out, env, below,
                                 ground is not None)
            if env.physical:
                kernels.add_tinted(out, light, tint)
            else:
                out += light[..., :1] * sun_irr.astype(np.float32)[None, None, :]
        if env.physical and sky.atmosphere.settings.sun_disk:
            _add_sun_disk(out, alpha, camera, sky, ground is not None)
    return out


SUN_DISK_SUPERSAMPLE = 4
"""Rays per axis through the pixels the sun disk touches (its edge is a step from the sky to 10^4 times it)."""


def _add_sun_disk(out: np.ndarray, alpha: np.ndarray, camera: Camera, sky: SkyView, has_ground: bool) -> None:
    """Add the sun disk (``SkyView.radiance`` with the disk minus without) to the pixels it covers, seen through
    the cloud's transmittance and hidden by the ground plane, with n x n rays per pixel. After the march, so
    the anti-aliasing's choice of pixels sees the clouds' edges, not the disk's."""
    forward, right, true_up = camera.basis()
    s = sky.sun_direction
    ahead = float(np.dot(s, forward))
    if ahead <= 0.0:
        return
    tan_half = math.tan(math.radians(camera.fov_deg) / 2.0)
    aspect = camera.width / camera.height
    col = (float(np.dot(s, right)) / ahead / (tan_half * aspect) + 1.0) * 0.5 * camera.width - 0.5
    row = (1.0 - float(np.dot(s, true_up)) / ahead / tan_half) * 0.5 * camera.height - 0.5
    radius = sky.atmosphere.settings.sun_angular_diameter * 0.5
    reach = math.tan(math.radians(radius)) / (2.0 * tan_half / camera.height) / ahead**2 + 2.0
    r0, r1 = max(int(math.floor(row - reach)), 0), min(int(math.ceil(row + reach)) + 1, camera.height)
    c0, c1 = max(int(math.floor(col - reach)), 0), min(int(math.ceil(col + reach)) + 1, camera.width)
    if r0 >= r1 or c0 >= c1:
        return
    n = SUN_DISK_SUPERSAMPLE
    sub = (np.arange(n) + 0.5) / n
    rows = (np.arange(r0, r1)[:, None] + sub[None, :]).reshape(-1)
    cols = (np.arange(c0, c1)[:, None] + sub[None, :]).reshape(-1)
    x = (2.0 * cols / camera.width - 1.0) * tan_half * aspect
    y = (1.0 - 2.0 * rows / camera.height) * tan_half
    d = forward + x[None, :, None] * right + y[:, None, None] * true_up
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    disk = sky.radiance(d, sun_disk=True) - sky.radiance(d, sun_disk=False)
    if has_ground and camera.position[2] > 0.0:
        disk[d[..., 2] < 0.0] = 0.0
    disk = disk.reshape(r1 - r0, n, c1 - c0, n, 3).mean(axis=(1, 3))
    out[r0:r1, c0:c1] += (1.0 - alpha[r0:r1, c0:c1, None]) * disk


def _antialias(out: np.ndarray, budget: float, tolerance: float,
               march: Callable[[np.ndarray, int], None]) -> None:
    """Adaptive supersampling in two levels, at most ``budget`` extra rays per pixel in all: the pixels that
    differ most from a neighbour are marched again with 2 x 2 rays (``_edge_pixels``, half the budget at most),
    then those of them whose value the 2 x 2 rays changed most with 4 x 4 (a silver lining thinner than a pixel:
    on fig6 toward the sun the single scattering is 51 % from converged with one ray, 11 % after 2 x 2, 2 % with
    4 x 4). Each level stops once what it leaves is within ``tolerance`` (``_worst_first``). Neither runs where
    the pixels' differences from their neighbours' mean (what a pixel's one sample is off its box-filtered value
    by, to first order; zero on a smooth gradient, where the contrast is not) are within ``tolerance`` as a whole:
    where pixels are small against the clouds: fig5 at 1280 x 720 (0.39 of it; its one-ray image is 0.23 % from
    4 x 4 supersampling, anti-aliased 0.15 % for 0.13-0.22 s of edge rays) and at 640 x 360 (0.78; 0.53 % against
    0.24 %). A silver lining keeps it: fig6 and the primitive toward the sun at 2-8x the accuracy views' size read
    5.5-112 times the tolerance, and are anti-aliased as before."""
    rays = int(budget * out.shape[0] * out.shape[1])
    allowed = tolerance * out.shape[2] * float(np.mean(out, dtype=np.float64))  # of the channels' summed mean
    contrast, roughness = kernels.neighbour_differences(out)
    if float(np.mean(np.square(roughness))) <= allowed**2:
        return
    edges = _edge_pixels(contrast, 0.5 * budget, ANTIALIAS_SUPERSAMPLE, allowed)
    if not edges.size:
        return
    flat = out.reshape(-1, 3)
    before = flat[edges].sum(axis=1, dtype=np.float64)
    march(edges, ANTIALIAS_SUPERSAMPLE)
    change = np.abs(flat[edges].sum(axis=1, dtype=np.float64) - before)
    limit = (rays - edges.size * ANTIALIAS_SUPERSAMPLE**2) // ANTIALIAS_FINE**2
    fine = _worst_first(change, limit, allowed, flat.shape[0])
    if fine.size:
        march(np.sort(edges[fine]), ANTIALIAS_FINE)


def _edge_pixels(contrast: np.ndarray, budget: float, n: int, tolerance: float) -> np.ndarray:
    """Flat indices (sorted) of the pixels to march again with n x n rays: those whose radiance differs most from
    a neighbour's (``contrast``: the largest absolute difference over the 8 neighbours, summed over the channels,
    ``kernels.neighbour_differences``), at most ``budget * pixels / n^2`` of them, and no more than
    ``_worst_first`` takes with ``tolerance`` (radiance summed over the channels; aliasing scales with the
    contrast, so a smooth image costs little extra)."""
    flat = contrast.reshape(-1)
    return np.sort(_worst_first(flat, int(budget * flat.size / (n * n)), tolerance, flat.size)).astype(np.int64)


def _worst_first(error: np.ndarray, limit: int, tolerance: float, pixels: int) -> np.ndarray:
    """Indices into ``error`` (a per-pixel error estimate), largest first: at most ``limit``, and no more than it
    takes for the RMS over ``pixels`` pixels of the errors left to be at most ``tolerance``. Ties keep the lower
    index, so the choice depends on nothing but the values. Only errors above ``tolerance`` can be needed (once
    they are taken the rest is within it), so only they are sorted."""
    above = error > tolerance
    below = float(np.sum(np.square(error[~above], dtype=np.float64)))
    candidates = np.flatnonzero(above)
    order = candidates[np.argsort(-error[candidates], kind="stable")]
    # left[k]: the sum of squares the first k candidates leave
    left = np.concatenate([np.cumsum(np.square(error[order], dtype=np.float64)[::-1])[::-1], [0.0]]) + below
    fits = left <= tolerance**2 * pixels
    count = int(np.argmax(fits)) if fits.any() else order.size
    return order[:min(max(limit, 0), count)]


def _path_traced(d: np.ndarray, k: float, maxima: np.ndarray, clear: np.ndarray, tau_p: np.ndarray,
                 perm: np.ndarray, iperm: np.ndarray, sp: np.ndarray, sun_occ: np.ndarray, origin: np.ndarray,
                 h: float, camera: Camera, sun_dir: np.ndarray, sun_weight: float, settings: RenderSettings,
                 alpha: np.ndarray, march: np.ndarray, env: _Environment, below: np.ndarray,
                 has_ground: bool) -> np.ndarray:
    """Multiply scattered light (height, width, channels) float32, channel 0 the sun's radiance per unit
    irradiance: ``scatter.ms_kernel`` on cells of n x n pixels (the paths' light per unit opacity, their tails
    pooled by ``_pool_third_vertex``), smoothed by local planes against a guide and the opacity (``_local_fits``:
    the second order against the march's noise-free radiance per unit opacity, the rest against the weight
    window's importance at the paths' second vertices; by Stein's risk estimate, ``_sure_choice``, each cell
    takes the second order's fit or its own estimate, and the rest's wide or narrow fit), then per pixel its
    opacity times the bilinear interpolation of the cells' radiance per unit opacity (so the light keeps the
    silhouette of the full-resolution march, ``kernels.upsampled_by_opacity``). Under the physical sky channels 1-3
    hold the multiply scattered sky and ground light, filtered with the rest; else there is one channel.
    ``maxima`` and ``clear``: ``kernels.brick_max`` and ``kernels.brick_clearance`` of the bricks of
    ``scatter.MS_BRICK``, the march's."""
    height, width = alpha.shape
    block, rows, cols = _ms_cells(width, height, settings.ms_pixels)
    pad = np.zeros((rows * block, cols * block), dtype=np.float32)
    pad[:height, :width] = alpha
    cells = pad.reshape(rows, block, cols, block)
    occupied = (cells.max(axis=(1, 3)) > 0.0).astype(np.uint8)
    # cell opacity: the mean over the cell's pixels inside the image
    inside = np.zeros_like(pad)
    inside[:height, :width] = 1.0
    cell_alpha = cells.sum(axis=(1, 3)) / inside.reshape(rows, block, cols, block).sum(axis=(1, 3))
    if settings.ms_delta_m:
        f, albedo_s, g_forward_s, back_weight_s = scatter.delta_m(settings.albedo, settings.g_forward,
                                                                  settings.g_back, settings.back_weight)
    else:  # the unscaled medium: every vertex exact
        f, albedo_s, g_forward_s, back_weight_s = 1.0, settings.albedo, settings.g_forward, settings.back_weight
    maj = scatter.brick_majorant(maxima, k)
    forward, right, true_up = camera.basis()

    def trace(samples: np.ndarray, stream: int, paths: np.ndarray) -> None:
        first = np.concatenate([[0], np.cumsum(samples.ravel(), dtype=np.int64)])
        scatter.ms_kernel(d, k, maj, clear, scatter.MS_BRICK, origin, h, tau_p, perm, iperm, sp, sun_occ, sun_dir,
                          settings.albedo, settings.g_forward, settings.g_back, settings.back_weight, f, albedo_s,
                          g_forward_s, back_weight_s, camera.position.astype(np.float64), forward, right, true_up,
                          math.tan(math.radians(camera.fov_deg) / 2.0), width, height, block, samples, first,
                          scatter.FIRST_COLLISION_TRIES, settings.seed, stream, paths, env.physical, env.skyview,
                          env.geo, below, has_ground, env.ground_far)

    pilot_n, adaptive_n = _ms_allocation(occupied, settings)
    n_pilot = int(pilot_n.sum())
    pilot = np.empty((n_pilot, scatter.PATH_FIELDS), dtype=np.float32)
    trace(pilot_n, 0, pilot)
    cell_of = np.arange(rows * cols)
    pilot_cell = np.repeat(cell_of, pilot_n.ravel())
    pilot_sums = _cell_sums(pilot, pilot_cell, (rows, cols), sun_weight)
    extra_n = _adaptive_samples(pilot_sums, pilot_n, adaptive_n, sun_weight, cell_alpha)
    # one array for both passes' records (MS_BYTES_PER_PATH): the pilot's copied in, the second pass's traced in
    paths = np.empty((n_pilot + int(extra_n.sum()), scatter.PATH_FIELDS), dtype=np.float32)
    paths[:n_pilot] = pilot
    del pilot
    trace(extra_n, 1, paths[n_pilot:])
    if settings.ms_pool:
        _pool_third_vertex(paths, origin, h)
    total = _cell_sums(paths, np.concatenate([pilot_cell, np.repeat(cell_of, extra_n.ravel())]), (rows, cols),
                       sun_weight)
    # the paths that collided estimate the light per unit opacity
    n = np.maximum(total[..., 10], 1.0)[..., None]
    ms = (total[..., 0] / n[..., 0]).astype(np.float32)
    sky = (total[..., 1:4] / n).astype(np.float32)
    channels = [ms] + ([sky[..., c] for c in range(3)] if env.physical else [])
    if settings.ms_filter > 0.0:
        lum = np.zeros_like(pad)
        lum[:height, :width] = march[..., 0] + march[..., 1] + march[..., 2]  # numpy's sum over axis 2, 5x faster
        cell_lum = lum.reshape(rows, block, cols, block).sum(axis=(1, 3)) / inside.reshape(
            rows, block, cols, block).sum(axis=(1, 3))
        if env.physical:  # no ambient term in the march: floor the guide where the sun does not reach
            floor = float(env.sky_up_z.sum(axis=1).mean())
            guide = np.log(np.maximum(cell_lum / np.maximum(cell_alpha, 1e-6), floor))
        else:
            guide = np.log(np.maximum(cell_lum, 1e-12) / np.maximum(cell_alpha, 1e-6))
        # the second order and the rest apart, each with its value per unit opacity and the variance of its
        # estimate (its own, or over 3 x 3 cells where it has few paths: MS_FILTER_OWN_NOISE_PATHS)
        count = n[..., 0].astype(np.float64)
        occupied_cells = np.maximum(_box((pilot_n > 0).astype(np.float64)), 1.0)

        def moments(mean: np.ndarray, squares: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            noise = np.maximum(squares / count - mean**2, 0.0) / count
            return mean, np.where(count >= MS_FILTER_OWN_NOISE_PATHS, noise, _box(noise) / occupied_cells)

        mean = _path_moments(total, count, sun_weight)[0]
        second_mean = sun_weight * total[..., 5] / count
        second = (total[..., 5] / n[..., 0]).astype(np.float32)
        second_value, second_noise = moments(second_mean, total[..., 6])
        second_filtered = _sure_choice(
            [_local_fits([second], cell_alpha, guide, MS_FILTER_SECOND * settings.ms_filter, second_value,
                         second_noise), ([second], np.ones_like(second_value))],
            [sun_weight], second_value, MS_SECOND_NOISE_SCALE * second_noise)
        importance = total[..., 8] / np.maximum(total[..., 9], 1.0)
        rest_value, rest_noise = moments(mean - second_mean, total[..., 7])
        rest = _sure_choice([_local_fits([ms - second] + channels[1:], cell_alpha,
                                         np.log(np.maximum(importance, MS_FILTER_IMPORTANCE_FLOOR)),
                                         sigma * settings.ms_filter, rest_value, rest_noise,
                                         kappa=MS_FILTER_REST_KAPPA, guide_range=MS_FILTER_REST_RANGE,
                                         ridge=MS_FILTER_REST_RIDGE, ranged=importance)
                             for sigma in MS_FILTER_REST_SIGMAS],
                            [sun_weight] + [1.0 / 3.0] * (len(channels) - 1), rest_value, rest_noise)
        per_alpha = [second_filtered[0] + rest[0]] + rest[1:]
    else:
        per_alpha = channels
    return kernels.upsampled_by_opacity(np.stack(per_alpha), alpha, block)


MS_BYTES_PER_PATH = 130
"""Memory the path tracer holds per path at its peak: the records of both passes (64 bytes each), the pilot's
copy and the sums' and the pooling's temporaries (measured with tracemalloc: 129 bytes a path on fig6 at
320 x 180, 100,000 against 400,000 paths)."""


def _ms_cells(width: int, height: int, ms_pixels: int) -> tuple[int, int, int]:
    """(n, rows, cols): the path tracer's cells of n x n pixels, n the smallest with at most ``ms_pixels``."""
    block = max(1, math.ceil(math.sqrt(width * height / ms_pixels)))
    return block, -(-height // block), -(-width // block)


def ms_path_budget(width: int, height: int, settings: RenderSettings) -> int:
    """The most paths ``"path"`` multiple scattering traces for a width x height image (every cell with cloud;
    the adaptive pass rounds up by at most a path a cell)."""
    if not settings.multiple_scattering or settings.ms_model != "path":
        return 0
    _, rows, cols = _ms_cells(width, height, settings.ms_pixels)
    cells = rows * cols
    return cells * (_paths_per_cell(cells, settings) + 1)


POOL_PATHS = 12.0
"""Paths per pooling cell on average (``_pool_third_vertex``): the cells are one voxel, or larger where the paths'
third vertices are sparser than this. On the nine accuracy views at 200,000 paths (about 7 a voxel): cells of 1,
1.26 and 1.6 voxels, 9.38 / 9.28 / 9.28 %; at 400,000 (14 a voxel) cells of 0.5, 0.75, 1, 1.5 and 2 voxels,
7.62 / 7.41 / 7.35 / 7.42 / 8.72 % (four seeds; without pooling 11.03 % and 8.66 %)."""


def _pool_third_vertex(paths: np.ndarray, origin: np.ndarray, h: float) -> None:
    """Share the tails of ``paths`` (``scatter.ms_kernel``'s records, changed in place) among the paths whose
    third vertices lie in the same cube of space (path-space filtering, Keller et al. 2016): each path gets its
    cube's tails in proportion to its weight leaving the vertex times the importance there (the diffuse light a
    walk from there can still find), in place of its own. A ratio of sums, so that each cube's light is kept: the
    mean of each path's tail over its weight (a mean of ratios) made the side views 3-5 % too bright, where the
    weights and the tails of one cube are correlated through the directions the paths arrive from. Why the third
    vertex: beyond it the light is diffuse and the same for every path through a point, while the first three
    vertices make the sharp rims and shadows, and stay each path's own (pooling at the second vertex, tails from
    the third scattering on, measured 7.8 % against 7.35 %; pooling the third vertex's own sun estimate too,
    7.8-8.5 %)."""
    S = scatter
    has = np.flatnonzero(paths[:, S.PATH_WEIGHT3] > 0.0)
    if has.size == 0:
        return
    at = (paths[has, S.PATH_X3:S.PATH_X3 + 3].astype(np.float64) - origin) / h

    def cubes(edge: float) -> tuple[np.ndarray, int]:
        unique, index = np.unique(scatter.cube_keys(at, edge), return_inverse=True)
        return index, unique.size

    index, count = cubes(1.0)
    edge = max(1.0, (POOL_PATHS * count / has.size) ** (1.0 / 3.0))
    if edge > 1.0:
        index, count = cubes(edge)
    scatter.pool_tails(paths, has, index.reshape(-1), count)


def _cell_sums(paths: np.ndarray, cell: np.ndarray, shape: tuple[int, int], sun_weight: float) -> np.ndarray:
    """float64 (*shape, 11) over each cell's paths (``cell``: each record's flat cell index):
    0 the multiply scattered sun radiance per unit irradiance, 1-3 the sky and ground light r, g, b, 4 the
    squares of v = ``sun_weight`` x sun + the sky's mean (what the adaptive pass allocates by), 5 the sun's
    second order alone (s), 6 the squares of ``sun_weight`` x s, 7 the squares of v - ``sun_weight`` x s (the
    orders from the third on and the sky), 8 the weight window's importance at the second vertex, 9 the number
    of paths that had one, 10 the number of paths whose camera ray collided (compiled: ``scatter.cell_sums``)."""
    return scatter.cell_sums(paths, cell, shape[0] * shape[1], sun_weight).reshape(*shape, 11)


ADAPTIVE_PILOT = 0.15
"""Share of the path budget spent evenly (at least ``ADAPTIVE_PILOT_PATHS`` per cell) before the rest goes where
the paths disagree most (docs/rendering.md section 4.1; 0.25 until the seventeenth session: eight seeds of fig6
toward the sun 10.55 % with 0.25, 10.42 % with 0.15, 10.60 % with 0.1, 10.89 % with 0.35)."""

ADAPTIVE_PILOT_PATHS = 4
"""Fewest pilot paths per cell (all of them where the mean is less): two paths say little of how a cell's paths
spread. At 16 paths per cell on average a pilot of 2 (0.15 of 16) left the multiple scattering of a thick blob
12-25 % noisier than one of 4."""

ADAPTIVE_EXPONENT = 1.5
"""The second pass shares its paths in proportion to each cell's standard deviation per path to this power. 1
minimises the sum of the cells' variances before the filter; but the filter then takes most of the noise of
the smooth cells away and little of the rims' (a one-cell silver lining mixes with nothing), so the rims'
paths are worth more than that. Four seeds, the nine accuracy views against the exact path tracer: 6.65 %
(1), 6.58 % (1.25), 6.58 % (1.5: fig6 toward the sun 12.33 -> 12.07 %, the primitive toward the sun 7.75 ->
7.53 %), 6.59 % (1.75); 2 made fig6's views worse again (docs/rendering.md section 4.1)."""


def _ms_allocation(occupied: np.ndarray, settings: RenderSettings) -> tuple[np.ndarray, int]:
    """(pilot paths per cell (int32), paths left for the adaptive pass): ``ms_samples`` per occupied cell on
    average, ``ms_paths`` in all at most."""
    cells = int(occupied.sum())
    mean = _paths_per_cell(cells, settings)
    pilot = min(mean, max(ADAPTIVE_PILOT_PATHS, int(round(ADAPTIVE_PILOT * mean))))
    return (occupied.astype(np.int32) * pilot), (mean - pilot) * cells


def _paths_per_cell(cells: int, settings: RenderSettings) -> int:
    """Paths per cell with cloud on average: ``ms_samples``, fewer where ``ms_paths`` would run out."""
    return max(1, min(settings.ms_samples, settings.ms_paths // max(1, cells)))


def _adaptive_samples(pilot: np.ndarray, pilot_n: np.ndarray, budget: int, sun_weight: float,
                      cell_alpha: np.ndarray) -> np.ndarray:
    """Paths per cell (int32) for the second pass: ``budget`` shared in proportion to the standard deviation per
    path of each cell's light in the image, its opacity ``cell_alpha`` times that of its light per unit opacity
    (the pilot's, pooled over its 3 x 3 neighbours: a few paths per cell say little alone), to the power
    ``ADAPTIVE_EXPONENT``; every occupied cell keeps a floor of a tenth of the mean share, and none takes more
    than 16 times it. The opacity, because the paths estimate light per unit opacity and a pixel shows it times
    its opacity: a thin rim's outermost cells, bright per unit opacity, had taken paths for noise the image
    scales down (eight seeds of fig6 toward the sun 10.55 -> 10.38 %)."""
    if budget <= 0:
        return np.zeros_like(pilot_n)
    occupied = pilot_n > 0
    n = np.maximum(pilot_n, 1).astype(np.float64)
    var = _path_moments(pilot, n, sun_weight)[1] * cell_alpha.astype(np.float64) ** 2 * occupied
    pooled = _box(var * n) / np.maximum(_box(n * occupied), 1.0)
    weight = pooled ** (0.5 * ADAPTIVE_EXPONENT) * occupied  # the deviation to the power ADAPTIVE_EXPONENT
    if not weight.any():
        share = occupied.astype(np.float64)
    else:
        mean_weight = float(weight[occupied].mean())
        share = np.clip(weight, 0.1 * mean_weight, 16.0 * mean_weight) * occupied
    return np.rint(budget * share / share.sum()).astype(np.int32)


def _path_moments(sums: np.ndarray, count: np.ndarray, sun_weight: float) -> tuple[np.ndarray, np.ndarray]:
    """(mean, variance) per path of each cell's ``sun_weight`` x sun + sky mean, from ``_cell_sums``'s
    sums over ``count`` paths."""
    mean = (sun_weight * sums[..., 0] + sums[..., 1:4].sum(axis=2) / 3.0) / count
    return mean, np.maximum(sums[..., 4] / count - mean**2, 0.0)


def _box(a: np.ndarray, radius: int = 1) -> np.ndarray:
    """Sum over each cell's (2 radius + 1)^2 neighbourhood (zero outside)."""
    p = np.pad(a, radius)
    rows, cols = a.shape
    span = range(-radius, radius + 1)
    return sum(p[radius + dy:radius + dy + rows, radius + dx:radius + dx + cols] for dy in span for dx in span)


def _local_fits(channels: list[np.ndarray], alpha: np.ndarray, guide: np.ndarray, sigma: float,
                value: np.ndarray, noise: np.ndarray, kappa: float = MS_FILTER_KAPPA,
                guide_range: float = MS_FILTER_RANGE, ridge: float = MS_FILTER_RIDGE,
                ranged: np.ndarray | None = None) -> tuple[list[np.ndarray], np.ndarray]:
    """(channels, hat value). Each channel (multiple scattering per unit opacity), smoothed: per cell, the weighted
    least-squares plane of its window's values per unit opacity against the guide (a log: of the march's radiance
    per unit opacity for the second order, of the weight window's importance for the rest) and the opacity, read
    at the cell's own guide and opacity and kept within the values it combined (no extrapolation past them: at a
    silhouette the plane would reach beyond its data). Each slope has a ridge (``ridge``,
    MS_FILTER_OPACITY_RIDGE); the guide's is also shrunk by the cell's leverage, the squared offset of its own
    guide from the window's mean (the opacity's is not: a silhouette's outermost cell has neighbours on one side
    only, and the shrink left it 6 % dark on a linear ramp). The window has radius round(1.5 sigma) cells; a
    neighbour q of p weighs
    alpha_q exp(-d^2 / 2 sigma^2) exp(-(r_p - r_q)^2 / 2 guide_range^2) exp(-(value_p - value_q)^2 / 2 kappa^2
    (noise_p + noise_q)), r the guide or ``ranged`` where given: cells whose guides differ much (a sunlit rim
    next to a shadowed body) or whose estimates differ by more than their noise (a bright rim one cell wide)
    barely mix. Why a fit, not a weighted mean: inside the window the light follows the march's radiance, which a
    mean blurs, so the mean needed a narrow window (sigma 1); the fit takes a wider one (1.5) for less noise; the
    opacity regressor keeps the silhouettes' rims sharp (docs/rendering.md section 4.1). Clear cells next to the
    cloud get their neighbours' value (the bilinear upsampling reads them); 0 where no cell in the window has
    opacity. The hat value is each cell's fit's derivative by its own value (the hat matrix's diagonal, the same
    for every channel, the clipping left out), which Stein's unbiased risk estimate needs (``_sure_choice``)."""
    r = max(1, int(round(1.5 * sigma)))
    rows, cols = alpha.shape
    a = np.asarray(alpha, dtype=np.float64)
    x = np.asarray(guide, dtype=np.float64)
    z = x if ranged is None else np.asarray(ranged, dtype=np.float64)
    ys = [np.asarray(c, dtype=np.float64) for c in channels]
    pa, px, pz, pv, pn = (np.pad(q, r) for q in (a, x, z, np.asarray(value, dtype=np.float64),
                                                 np.asarray(noise, dtype=np.float64)))
    weights, offsets = [], []
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            window = (slice(r + dy, r + dy + rows), slice(r + dx, r + dx + cols))
            w = pa[window] * math.exp(-0.5 * (dy * dy + dx * dx) / sigma**2) * np.exp(
                -0.5 * ((pz[window] - z) / guide_range) ** 2)
            if dy or dx:
                w = w * np.exp(-0.5 * (pv[window] - value) ** 2
                               / (kappa**2 * (pn[window] + noise) + 1e-30))
            else:
                own = w
            weights.append(w)
            offsets.append((dy, dx))
    # weighted sums of 1, the offsets (guide: g, opacity: o) from the cell's own, their products, and the values;
    # the bounds of the values combined (weights over 1 % of the window's)
    (s_w, s_g, s_o, s_gg, s_oo, s_go), (s_y, s_gy, s_oy), lows, highs = kernels.window_sums(
        np.stack(weights), np.array(offsets, dtype=np.int64), pa, px, np.stack([np.pad(y, r) for y in ys]), r)
    total = np.maximum(s_w, 1e-30)
    mean_g, mean_o = s_g / total, s_o / total
    # the 2 x 2 normal equations of the slopes: covariances, each diagonal plus its ridge (the guide's also its
    # leverage)
    c_gg = np.maximum(s_gg / total - mean_g**2, 0.0) + ridge + mean_g**2
    c_oo = np.maximum(s_oo / total - mean_o**2, 0.0) + MS_FILTER_OPACITY_RIDGE
    c_go = s_go / total - mean_g * mean_o
    det = c_gg * c_oo - c_go**2
    # the hat value: the cell's own value enters the mean with weight q and the slopes' covariances through it
    q = own / total
    d_slope_g = q * (c_go * mean_o - c_oo * mean_g) / det
    d_slope_o = q * (c_go * mean_g - c_gg * mean_o) / det
    hat = np.where(s_w > 1e-9, q - d_slope_g * mean_g - d_slope_o * mean_o, 1.0)
    out = []
    for c in range(len(ys)):
        mean_y = s_y[c] / total
        b_g = s_gy[c] / total - mean_g * mean_y
        b_o = s_oy[c] / total - mean_o * mean_y
        slope_g = (c_oo * b_g - c_go * b_o) / det
        slope_o = (c_gg * b_o - c_go * b_g) / det
        lo, hi = lows[c], highs[c]
        fit = np.clip(mean_y - slope_g * mean_g - slope_o * mean_o, np.minimum(lo, hi), hi)
        out.append(np.where(s_w > 1e-9, fit, 0.0).astype(np.float32))
    return out, hat


def _sure_choice(candidates: list[tuple[list[np.ndarray], np.ndarray]], shares: list[float], value: np.ndarray,
                 noise: np.ndarray) -> list[np.ndarray]:
    """Per cell, the channels of the candidate fit (``_local_fits``' (channels, hat value), of the same cells'
    values) whose Stein's unbiased estimate of the squared error is least (SURE-based filter selection, Li, Wu
    and Chuang 2012): for the fit F of ``value`` (the channels' sum with weights ``shares``) with hat value h,
    (F - value)^2 + 2 noise h - noise, summed over the cell's ``MS_FILTER_SURE_RADIUS`` neighbourhood (one
    cell's estimate is as noisy as the cell)."""
    risks = []
    for channels, hat in candidates:
        fit = sum(share * c.astype(np.float64) for share, c in zip(shares, channels))
        risks.append(_box((fit - value) ** 2 + 2.0 * noise * hat - noise, MS_FILTER_SURE_RADIUS))
    best = np.argmin(np.stack(risks), axis=0)
    return [np.choose(best, [channels[c] for channels, _ in candidates]) for c in range(len(shares))]
