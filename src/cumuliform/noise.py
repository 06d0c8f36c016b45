"""2D density maps for the cloud layout (SPEC section 2): 1/f^beta noise, a centre-high map, painted maps.

Conventions, shared by every function here:

* A map is a float64 array of shape ``(ny, nx)`` indexed ``map[iy, ix]``: ``ix`` runs along x (columns) and
  ``iy`` along y (rows); the ground is the x-y plane. ``shape`` arguments are NumPy shapes ``(ny, nx)``, so a
  scene resolution written "300x125" (nx=300, ny=125) is ``shape=(125, 300)``.
* ``map[0, 0]`` is the (min x, min y) corner. Shown with ``origin="lower"`` (see ``save_map_png``), y points up.
* Map values lie in [0, 1], with min exactly 0 and max exactly 1 (higher means more vapour).
* Map cells are square, so frequencies in cycles per sample are physical on both axes, and the noise is
  isotropic on non-square maps too.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cumuliform.atomic import save_figure
from cumuliform.validation import as_int, as_real, as_seed

MIN_SIDE = 8
"""Smallest map side accepted by ``shape`` arguments: smaller maps have almost no frequency content."""

MAX_CELLS = 2**26
"""Largest ``ny * nx`` accepted (8192 x 8192), so that a typo fails fast instead of exhausting memory."""

BETA_RANGE = (0.0, 5.0)
"""Accepted spectral exponents: 0 is white noise; 5 is already very smooth (the paper uses 2.7 to 3.3)."""


def _check_shape(shape: Sequence[int]) -> tuple[int, int]:
    """Validate a ``(ny, nx)`` shape and return it as plain ints."""
    not_a_pair = ValueError(f"shape must be a (ny, nx) pair of ints, got {shape!r}")
    if isinstance(shape, (str, bytes)) or not isinstance(shape, Sequence) or len(shape) != 2:
        raise not_a_pair
    try:
        ny, nx = (as_int("shape", side) for side in shape)
    except ValueError:
        raise not_a_pair from None
    if ny < MIN_SIDE or nx < MIN_SIDE:
        raise ValueError(f"shape sides must be at least {MIN_SIDE}, got (ny, nx) = ({ny}, {nx})")
    if ny * nx > MAX_CELLS:
        raise ValueError(f"shape (ny, nx) = ({ny}, {nx}) has more than {MAX_CELLS} cells")
    return ny, nx


def _rescale_unit(field: np.ndarray) -> np.ndarray:
    """Affinely map ``field`` onto [0, 1] with min exactly 0 and max exactly 1 (the caller rules out constants)."""
    low = field.min()
    span = field.max() - low
    return np.clip((field - low) / span, 0.0, 1.0)


def fbm_noise(shape: tuple[int, int], beta: float, seed: int) -> np.ndarray:
    """2D 1/f^beta noise by the FFT method, rescaled to [0, 1]; float64 of shape ``(ny, nx)`` = ``shape``.

    Random phases with amplitude f^(-beta/2), so the power spectrum falls exactly as f^-beta (the paper's
    method). The phases are those of the FFT of real white Gaussian noise: they are uniform and already
    Hermitian-symmetric, so the self-conjugate bins (DC, Nyquist rows/columns of even sides) come out right on
    any shape. f = sqrt(fx^2 + fy^2) in cycles per sample on each axis; the DC bin is zero. The field is
    periodic (it tiles seamlessly). Deterministic for a seed via ``numpy.random.default_rng(seed)``.
    """
    ny, nx = _check_shape(shape)
    beta = as_real("beta", beta, *BETA_RANGE)
    seed = as_seed(seed)

    rng = np.random.default_rng(seed)
    spectrum = np.fft.rfft2(rng.standard_normal((ny, nx)))
    modulus = np.abs(spectrum)
    phases = np.divide(spectrum, modulus, out=np.ones_like(spectrum), where=modulus > 0)

    f = np.hypot(np.fft.fftfreq(ny)[:, None], np.fft.rfftfreq(nx)[None, :])
    amplitude = np.zeros_like(f)
    np.power(f, -0.5 * beta, out=amplitude, where=f > 0)  # DC stays zero

    field = np.fft.irfft2(phases * amplitude, s=(ny, nx))
    return _rescale_unit(field)


def centre_high_map(
    shape: tuple[int, int],
    *,
    sigma: float = 0.2,
    noise_amplitude: float = 0.0,
    beta: float = 3.0,
    seed: int = 0,
) -> np.ndarray:
    """A smooth map high at the centre and low at the edges (the paper's "towering cumulus", Figure 6).

    A Gaussian bump exp(-(u^2 + v^2) / (2 sigma^2)) in coordinates u, v that run from -0.5 to 0.5 across the
    map on each axis (so it is elliptical on non-square maps and always low on every edge), multiplied by
    ``(1 - noise_amplitude) + noise_amplitude * fbm_noise(shape, beta, seed)`` to break the symmetry a little,
    then rescaled to [0, 1]. With the default ``noise_amplitude=0`` the map is exactly symmetric and ``beta``
    and ``seed`` are unused (but still validated).
    """
    ny, nx = _check_shape(shape)
    sigma = as_real("sigma", sigma, 1e-3, 1e3)
    noise_amplitude = as_real("noise_amplitude", noise_amplitude, 0.0, 1.0)
    beta = as_real("beta", beta, *BETA_RANGE)
    seed = as_seed(seed)

    v = (np.arange(ny) + 0.5) / ny - 0.5
    u = (np.arange(nx) + 0.5) / nx - 0.5
    bump = np.exp(-(v[:, None] ** 2 + u[None, :] ** 2) / (2.0 * sigma**2))
    if noise_amplitude > 0.0:
        bump = bump * ((1.0 - noise_amplitude) + noise_amplitude * fbm_noise((ny, nx), beta, seed))
    if not bump.max() > bump.min():  # a huge sigma flattens the bump beyond float precision
        raise ValueError(f"sigma={sigma!r} is too large: the bump is flat on a {ny}x{nx} map")
    return _rescale_unit(bump)


def map_from_image(path: str | os.PathLike[str], shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a painted density map: brighter means denser; float64 ``(ny, nx)`` in [0, 1].

    The picture is read as seen from above with y up: image row 0 (the top of the picture) becomes the far,
    max-y edge ``map[ny - 1, :]`` and image column 0 becomes ``map[:, 0]`` (min x). Colour images are reduced
    to ITU-R 601-2 luma (0.299 R + 0.587 G + 0.114 B); alpha is ignored; 16-bit and float greyscale keep their
    precision; multi-frame images use the first frame. With ``shape=(ny, nx)`` the picture is resampled
    (bilinear, antialiased when shrinking) before rescaling. A constant picture raises ValueError, since it
    cannot be rescaled to [0, 1] and no single answer (all zeros or all ones) is right for both black and white.
    """
    from PIL import Image, UnidentifiedImageError

    target = None if shape is None else _check_shape(shape)
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"density map image not found: {path}")
    try:
        with Image.open(path) as image:
            image.seek(0)
            if image.mode not in ("1", "L", "I", "F") and not image.mode.startswith("I;16"):
                image = image.convert("RGB")  # palette, alpha, CMYK, ...: luma from RGB below
            grey = image.convert("F")  # luma for RGB, exact values for greyscale
            if target is not None:
                grey = grey.resize((target[1], target[0]), Image.Resampling.BILINEAR)
            pixels = np.asarray(grey, dtype=np.float64)
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise ValueError(f"not a readable image: {path} ({exc})") from None

    density = np.flipud(pixels)
    if not np.all(np.isfinite(density)):
        raise ValueError(f"image has non-finite pixel values: {path}")
    if not density.max() > density.min():
        raise ValueError(f"image is constant (value {density.flat[0]:g}), cannot rescale to [0, 1]: {path}")
    return _rescale_unit(np.ascontiguousarray(density))


def radial_power_spectrum(field: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Radially averaged power spectrum of a 2D field: ``(freqs, power)``, ascending, DC excluded.

    The periodogram |FFT(field - mean)|^2 / (ny nx), with no window (fields from ``fbm_noise`` are periodic),
    averaged over rings of width 1 / min(ny, nx) in f = sqrt(fx^2 + fy^2), cycles per sample. Rings reach out
    to f = 0.5 (beyond that only the corners are sampled); empty rings are dropped. ``freqs`` is the mean f of
    each ring, which is what a log-log fit wants.
    """
    field = np.asarray(field, dtype=np.float64)
    if field.ndim != 2 or min(field.shape) < 2:
        raise ValueError(f"field must be a 2D array with sides of at least 2, got shape {field.shape}")
    if not np.all(np.isfinite(field)):
        raise ValueError("field must be finite")

    ny, nx = field.shape
    power = np.abs(np.fft.fft2(field - field.mean())) ** 2 / (ny * nx)
    f = np.hypot(np.fft.fftfreq(ny)[:, None], np.fft.fftfreq(nx)[None, :])
    ring_width = 1.0 / min(ny, nx)
    ring = np.rint(f / ring_width).astype(np.int64).ravel()
    n_rings = int(np.floor(0.5 / ring_width)) + 1
    keep = (ring >= 1) & (ring < n_rings)

    counts = np.bincount(ring[keep], minlength=n_rings)
    f_sum = np.bincount(ring[keep], weights=f.ravel()[keep], minlength=n_rings)
    p_sum = np.bincount(ring[keep], weights=power.ravel()[keep], minlength=n_rings)
    full = counts > 0
    return f_sum[full] / counts[full], p_sum[full] / counts[full]


def save_map_png(
    density: np.ndarray, path: str | os.PathLike[str], *, title: str | None = None, cmap: str = "viridis"
) -> Path:
    """Save a map as a PNG picture (colour bar, ix/iy axes, origin lower so y is up); returns the path.

    Written atomically (a temporary file in the same directory, then ``os.replace``) so a reader never sees a
    half-written picture. The colour scale is fixed to [0, 1] when the map lies in it, so maps compare by eye.
    Uses a bare matplotlib ``Figure`` (no pyplot), so it neither needs a display nor touches global state.
    """
    from matplotlib.figure import Figure

    density = np.asarray(density, dtype=np.float64)
    if density.ndim != 2 or density.size == 0:
        raise ValueError(f"density map must be a non-empty 2D array, got shape {density.shape}")
    if not np.all(np.isfinite(density)):
        raise ValueError("density map must be finite")
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"directory for map picture does not exist: {path.parent}")

    in_unit = density.min() >= 0.0 and density.max() <= 1.0
    vmin, vmax = (0.0, 1.0) if in_unit else (float(density.min()), float(density.max()))
    ny, nx = density.shape
    fig = Figure(figsize=(6.4, float(np.clip(6.4 * ny / nx, 2.0, 9.0)) + 0.6))
    ax = fig.add_subplot()
    image = ax.imshow(density, origin="lower", cmap=cmap, vmin=vmin, vmax=vmax)
    fig.colorbar(image, ax=ax, label="density")
    ax.set_xlabel("ix")
    ax.set_ylabel("iy")
    ax.set_title(title if title is not None else f"density map {nx}x{ny} (nx x ny)")

    save_figure(fig, path)
    return path
