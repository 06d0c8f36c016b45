"""What the tests and the benchmarks measure with, kept out of the production modules: synthetic clouds, the
Mitsuba validation scene, and image error measures against Monte Carlo references."""

from __future__ import annotations

import math

import numpy as np

from cumuliform.grid import GridSpec
from cumuliform.render.camera import Camera
from cumuliform.render.lights import Sun

__all__ = ["ValidationScene", "cloud_error", "error_vs_reference", "relative_rmse", "synthetic_cumulus_field"]


def relative_rmse(image, reference) -> float:
    """RMSE of ``image`` against ``reference`` divided by the mean of ``reference`` (any equal-shape arrays)."""
    a = np.asarray(image, dtype=np.float64)
    b = np.asarray(reference, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"image shape {a.shape} does not match reference shape {b.shape}")
    mean = float(b.mean())
    if mean <= 0.0:
        raise ValueError("reference must have a positive mean")
    return float(np.sqrt(np.mean((a - b) ** 2)) / mean)


def synthetic_cumulus_field(shape: tuple[int, int, int] = (128, 256, 256), voxel_size: float = 50.0,
                            clouds: int = 28, seed: int = 0) -> tuple[np.ndarray, GridSpec]:
    """(density (nz, ny, nx) float32 in kg/kg, grid) of a cumulus field: each cloud is a union of 3-6 spheres
    above a flat base at 1.0-1.2 km, q_c up to about 2 g/kg growing with height above the base, eroded by 1/f
    noise at its edges."""
    rng = np.random.default_rng(seed)
    nz, ny, nx = shape
    h = voxel_size
    # 1/f noise, periodic, unit variance
    k = [np.fft.fftfreq(n) for n in shape]
    kz, ky, kx = np.meshgrid(*k, indexing="ij", sparse=True)
    kk = np.sqrt(kz**2 + ky**2 + kx**2)
    kk[0, 0, 0] = 1.0
    spectrum = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) / kk**1.4
    spectrum[0, 0, 0] = 0.0
    noise = np.fft.ifftn(spectrum).real.astype(np.float32)
    noise /= noise.std()
    z = (np.arange(nz, dtype=np.float32) + 0.5) * h
    y = (np.arange(ny, dtype=np.float32) + 0.5) * h
    x = (np.arange(nx, dtype=np.float32) + 0.5) * h
    shape_field = np.full(shape, -1.0, dtype=np.float32)  # 1 - (r / R)^2 of the nearest sphere; < 0 outside
    base = np.full(shape[1:], np.inf, dtype=np.float32)
    for _ in range(clouds):
        cx, cy = rng.uniform(0.1, 0.9) * nx * h, rng.uniform(0.1, 0.9) * ny * h
        zb = rng.uniform(1000.0, 1200.0)
        width = rng.uniform(400.0, 1300.0)
        tall = rng.uniform(0.6, 2.5) * width
        for _ in range(int(rng.integers(3, 7))):
            r = width * rng.uniform(0.45, 0.8)
            sx = cx + rng.uniform(-0.6, 0.6) * width
            sy = cy + rng.uniform(-0.6, 0.6) * width
            sz = zb + rng.uniform(0.3, 1.0) * tall - 0.3 * r
            i0, i1 = max(int((sx - r) / h), 0), min(int((sx + r) / h) + 1, nx)
            j0, j1 = max(int((sy - r) / h), 0), min(int((sy + r) / h) + 1, ny)
            k0, k1 = max(int((zb - h) / h), 0), min(int((sz + r) / h) + 1, nz)
            if i0 >= i1 or j0 >= j1 or k0 >= k1:
                continue
            dz = (z[k0:k1, None, None] - sz) / r
            dy = (y[None, j0:j1, None] - sy) / r
            dx = (x[None, None, i0:i1] - sx) / r
            f = 1.0 - (dx * dx + dy * dy + dz * dz)
            np.maximum(shape_field[k0:k1, j0:j1, i0:i1], f, out=shape_field[k0:k1, j0:j1, i0:i1])
            base[j0:j1, i0:i1] = np.minimum(base[j0:j1, i0:i1], zb)
    above = np.clip((z[:, None, None] - base[None]) / 1500.0, 0.0, 1.0)
    density = 2.0e-3 * np.clip(shape_field + 0.15 * noise, 0.0, 0.3) / 0.3 * (0.3 + 0.7 * above)
    density[z[:, None, None] < base[None]] = 0.0
    density = density.astype(np.float32)
    return density, GridSpec(np.zeros(3), h, shape)


class ValidationScene:
    """The synthetic cloud of the Mitsuba comparison (tests/test_render_mitsuba.py, docs/rendering.md).

    A 64^3 grid of 10 m voxels (origin (0, 0, 600) m) holding four smooth blobs of different sizes and peak q_c
    (0.6 .. 1.2 g/kg) joined by their maximum: a body, a tower toward +x and +z, a lobe toward -y and +z and a
    small dense lobe toward +y and -z, so that a flipped or swapped axis shows. Profile q0 (1 - r^4)^2 inside a
    blob's radius: flat-topped, so that the medium's majorant (what Mitsuba's delta tracking pays for) stays
    close to its typical extinction. The sun is oblique, from -x, -y, above.
    """

    BLOBS = ((28, 32, 24, 17, 1.0e-3), (44, 30, 36, 12, 0.8e-3), (24, 22, 42, 9, 0.6e-3), (40, 44, 20, 8, 1.2e-3))
    """(x, y, z) centre and radius in voxels, peak q_c in kg/kg."""

    def __init__(self, n: int = 64, voxel_size: float = 10.0) -> None:
        z, y, x = np.meshgrid(*(np.arange(n) + 0.5 for _ in range(3)), indexing="ij")
        density = np.zeros((n, n, n), dtype=np.float32)
        f = n / 64.0
        for cx, cy, cz, r, q in self.BLOBS:
            rr = np.sqrt((x - f * cx) ** 2 + (y - f * cy) ** 2 + (z - f * cz) ** 2) / (f * r)
            density = np.maximum(density, (q * np.clip(1.0 - rr**4, 0.0, None) ** 2).astype(np.float32))
        self.density = density
        self.origin = np.array([0.0, 0.0, 600.0])
        self.voxel_size = float(voxel_size * 64.0 / n)
        self.shape = density.shape
        self.grid = GridSpec(self.origin, self.voxel_size, self.shape)
        self.sun = Sun(direction=(-0.5, -0.4, 0.75), colour=(1.0, 1.0, 1.0), strength=np.pi)

    def camera(self, view: str, width: int = 128, height: int = 128) -> Camera:
        """Close framings of the cloud: ``"side"`` (from -y), ``"above"`` (looking down), ``"below"`` (from the
        ground, looking up)."""
        extent = self.voxel_size * np.array(self.shape[::-1], dtype=np.float64)
        centre = self.origin + np.array([0.5, 0.5, 0.47]) * extent
        if view == "side":
            return Camera(centre + (0.0, -1000.0, 0.0), centre, (0.0, 0.0, 1.0), 30.0, width, height)
        if view == "above":
            return Camera(centre + (0.0, 0.0, 1000.0), centre, (0.0, 1.0, 0.0), 30.0, width, height)
        if view == "below":
            eye = np.array([centre[0], centre[1], 2.0])
            return Camera(eye, eye + (0.0, 0.0, 1.0), (0.0, 1.0, 0.0), 50.0, width, height)
        raise ValueError(f"view must be 'side', 'above' or 'below', got {view!r}")


def error_vs_reference(image: np.ndarray, halves: tuple[np.ndarray, np.ndarray], exposure: float,
                       block: int = 4) -> dict[str, float]:
    """Relative RMSE of ``image`` (linear HDR) against a Monte Carlo reference given as two independent renders
    (``halves``, same spp each), after the same ``tonemap_float(exposure)``.

    Relative RMSE = RMSE / mean of the reference, over all pixels and channels of the tone-mapped [0, 1] values.
    Returned (all relative):

    * ``raw``: against the mean of the halves, noise included;
    * ``noise``: the reference's own noise, sqrt(mean((A - B)^2) / 4) (the mean of two independent renders has
      a quarter of the variance of their difference);
    * ``corrected``: sqrt(raw^2 - noise^2): the error against the noise-free reference (noise and error add in
      quadrature because the reference's noise is independent of ``image``);
    * ``binned``, ``binned_noise``: raw error and noise after averaging ``block`` x ``block`` pixels in HDR (before
      the tone map): the plain relative RMSE at a resolution where the reference is clean.
    """
    from cumuliform.render.tonemap import tonemap_float

    a, b = (np.asarray(x, dtype=np.float64) for x in halves)
    ref = 0.5 * (a + b)
    tm = lambda x: tonemap_float(x, exposure).astype(np.float64)  # noqa: E731
    t_img, t_ref, t_a, t_b = tm(image), tm(ref), tm(a), tm(b)
    mean = float(t_ref.mean())
    raw2 = float(np.mean((t_img - t_ref) ** 2))
    noise2 = float(np.mean((t_a - t_b) ** 2)) / 4.0

    def binned(x: np.ndarray) -> np.ndarray:
        h, w = x.shape[0] // block, x.shape[1] // block
        return x[: h * block, : w * block].reshape(h, block, w, block, -1).mean(axis=(1, 3))

    b_img, b_ref, b_a, b_b = (tm(binned(np.asarray(x, dtype=np.float64))) for x in (image, ref, a, b))
    b_mean = float(b_ref.mean())
    return {
        "raw": math.sqrt(raw2) / mean,
        "noise": math.sqrt(noise2) / mean,
        "corrected": math.sqrt(max(raw2 - noise2, 0.0)) / mean,
        "binned": math.sqrt(float(np.mean((b_img - b_ref) ** 2))) / b_mean,
        "binned_noise": math.sqrt(float(np.mean((b_a - b_b) ** 2)) / 4.0) / b_mean,
    }


def cloud_error(image: np.ndarray, halves: tuple[np.ndarray, np.ndarray], mask: np.ndarray,
                block: int = 2) -> dict[str, float]:
    """Error of ``image`` against a two-half Monte Carlo reference in linear radiance over the pixels of ``mask``
    (the cloud's): the measure of the multiple-scattering goal (docs/rendering.md section 7).

    * ``mean_ratio``: mean of ``image`` over the mask / the reference's;
    * ``raw``, ``noise``, ``corrected``: relative RMSE (RMSE / the reference's mean, all channels), the
      reference's own noise sqrt(mean((A - B)^2) / 4), and sqrt(raw^2 - noise^2), the error against the
      noise-free reference;
    * ``binned``, ``binned_noise``, ``binned_corrected``: the same after averaging ``block`` x ``block`` pixels
      (a block counts when any of its pixels is in the mask).
    """
    def measure(img: np.ndarray, a: np.ndarray, b: np.ndarray, m: np.ndarray) -> tuple[float, float, float, float]:
        img, a, b = (np.asarray(x, dtype=np.float64)[m] for x in (img, a, b))
        ref = 0.5 * (a + b)
        mean = float(ref.mean())
        raw2 = float(np.mean((img - ref) ** 2))
        noise2 = float(np.mean((a - b) ** 2)) / 4.0
        return float(img.mean()) / mean, math.sqrt(raw2) / mean, math.sqrt(noise2) / mean, \
            math.sqrt(max(raw2 - noise2, 0.0)) / mean

    def binned(x: np.ndarray) -> np.ndarray:
        h, w = x.shape[0] // block, x.shape[1] // block
        return np.asarray(x, dtype=np.float64)[: h * block, : w * block].reshape(h, block, w, block, -1).mean(
            axis=(1, 3))

    mask = np.asarray(mask, dtype=bool)
    ratio, raw, noise, corrected = measure(image, halves[0], halves[1], mask)
    h, w = mask.shape[0] // block, mask.shape[1] // block
    bmask = mask[: h * block, : w * block].reshape(h, block, w, block).any(axis=(1, 3))
    _, braw, bnoise, bcorrected = measure(binned(image), binned(halves[0]), binned(halves[1]), bmask)
    return {"mean_ratio": ratio, "raw": raw, "noise": noise, "corrected": corrected, "binned": braw,
            "binned_noise": bnoise, "binned_corrected": bcorrected}
