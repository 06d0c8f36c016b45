"""cumuliform's renderer against Mitsuba 3 (the ``test`` extra installs it): the same cloud, camera and sun.

Single scattering (asserted): Mitsuba ``volpath`` with ``max_depth = 2`` against ``render(..., shading="physical")``
with ``multiple_scattering=False``; the same extinction grid, albedo and two-lobe Henyey-Greenstein phase function
(Mitsuba's ``blendphase`` of two ``hg``), the sun as a ``directional`` emitter; no sky and no ground. Error measure:
relative RMSE (RMSE / mean of the reference) of the tone-mapped [0, 1] values, 128 x 128 pixels.

Mitsuba's CPU variant renders this cloud at about 0.15 s per sample per pixel (128 x 128) here, and a
single-scattering pixel has a relative standard deviation of about 1 per sample, so a reference clean to well
below 5 % per pixel would take minutes. The test renders the reference as two independent halves and asserts
both (see ``error_vs_reference``): the error against the noise-free reference, ``sqrt(raw^2 - noise^2)`` with the
noise measured from the halves, and the plain relative RMSE after averaging 4 x 4 pixel blocks, where the
reference's noise is below 2 %. docs/rendering.md has the same numbers against 2048-sample references.

Multiple scattering (asserted): the default shading against ``max_depth = 256`` without Russian roulette on a
small thick cloud, in linear radiance over the cloud's pixels (``cloud_error``).
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from cumuliform.render import RenderSettings, Sky, render
from cumuliform.render.mitsuba_reference import choose_variant, render_mitsuba
from cumuliform.testing import ValidationScene, cloud_error, error_vs_reference

try:
    import mitsuba  # noqa: F401  (the reference renderer; the test extra pins it)
except ImportError:  # pragma: no cover - a missing reference must not pass silently
    if os.environ.get("CUMULIFORM_SKIP_MITSUBA") != "1":
        raise ImportError(
            "tests/test_render_mitsuba.py needs Mitsuba 3: pip install -e .[test] "
            "(or set CUMULIFORM_SKIP_MITSUBA=1 to skip these tests knowingly)"
        ) from None
    pytest.skip("CUMULIFORM_SKIP_MITSUBA=1", allow_module_level=True)

EXPOSURE_SINGLE = 16.0
"""The single-scattering images are dim (no multiple scattering, no sky): this exposure puts the lit cloud near
tone-mapped white."""


@pytest.fixture(scope="module")
def scene():
    return ValidationScene()


@pytest.fixture(scope="module")
def variant():
    return choose_variant()


def test_the_fastest_variant_that_renders_is_chosen(monkeypatch, tmp_path):
    """CUDA where a driver is and a child renders with it, else LLVM 16+ named by DRJIT_LIBLLVM_PATH, else scalar;
    a probe that fails (a broken backend aborts the child) falls through to the next."""
    from cumuliform.render import mitsuba_reference as ref

    llvm19, llvm15 = tmp_path / "libLLVM.so.19.1", tmp_path / "libLLVM-15.so"
    llvm19.touch()
    llvm15.touch()
    renders = set()
    monkeypatch.setattr(ref, "_renders_with", lambda variant: variant in renders)

    def chosen(driver, llvm_path, works):
        monkeypatch.setattr(ref, "_has_nvidia_driver", lambda: driver)
        monkeypatch.setenv("DRJIT_LIBLLVM_PATH", str(llvm_path))
        renders.clear()
        renders.update(works)
        ref.choose_variant.cache_clear()
        return ref.choose_variant()

    both = {"cuda_ad_rgb", "llvm_ad_rgb"}
    try:
        assert chosen(True, llvm19, both) == "cuda_ad_rgb"
        assert chosen(False, llvm19, both) == "llvm_ad_rgb"
        assert chosen(True, llvm19, {"llvm_ad_rgb"}) == "llvm_ad_rgb"  # the CUDA probe failed
        assert chosen(False, llvm19, set()) == "scalar_rgb"  # the LLVM probe failed
        assert chosen(False, tmp_path / "missing" / "libLLVM.so.19.1", both) == "scalar_rgb"
        assert chosen(False, llvm15, both) == "scalar_rgb"  # LLVM 15 aborts inside Mitsuba
    finally:
        ref.choose_variant.cache_clear()  # the other tests probe this machine


def _halves(scene, camera, variant, max_depth, spp, settings):
    return tuple(
        render_mitsuba(scene.density, scene.grid, camera, scene.sun, settings, max_depth=max_depth, spp=spp, seed=seed,
                       variant=variant)
        for seed in (1, 2)
    )


@pytest.mark.parametrize("view, spp", [("side", 96), ("above", 48)])
def test_single_scattering_matches_mitsuba(scene, variant, view, spp):
    camera = scene.camera(view)
    settings = RenderSettings(multiple_scattering=False, min_transmittance=0.0, supersample=3, antialias=False)
    t = time.perf_counter()
    halves = _halves(scene, camera, variant, 2, spp, settings)
    t_mitsuba = time.perf_counter() - t
    image = render(scene.density, scene.grid, camera, scene.sun, None, None, settings=settings)
    ref = 0.5 * (halves[0] + halves[1])
    err = error_vs_reference(image, halves, EXPOSURE_SINGLE)
    print(f"\n{view}: Mitsuba {variant} 2 x {spp} spp in {t_mitsuba:.1f} s; relative RMSE after the tone map: "
          + ", ".join(f"{k} {100 * v:.2f} %" for k, v in err.items())
          + f"; mean radiance ratio {image.mean() / ref.mean():.4f}")
    # orientation: the cloud's image centroid is where Mitsuba puts it (a flipped axis moves it by many pixels)
    w_img, w_ref = image.sum(-1), ref.sum(-1)
    rows, cols = np.mgrid[0:camera.height, 0:camera.width]
    for grid_index in (rows, cols):
        assert abs((grid_index * w_img).sum() / w_img.sum() - (grid_index * w_ref).sum() / w_ref.sum()) < 0.5
    assert abs(image.mean() / ref.mean() - 1.0) < 0.03
    assert err["corrected"] < 0.05
    assert err["binned"] < 0.05 and err["binned_noise"] < 0.025


def thick_cloud():
    """A small thick cloud for CI: the validation blobs on a 32^3 grid of 20 m voxels (the same optical depths
    across, 2.4 per voxel at the peak instead of 1.2)."""
    return ValidationScene(n=32, voxel_size=20.0)


def test_multiple_scattering_matches_mitsuba(variant):
    """Default shading (path-traced multiple scattering) against Mitsuba volpath with max_depth 256 and no
    Russian roulette, albedo 0.99, linear radiance over the cloud's pixels, 48 x 48, 2 x 32 spp (about 30 s).

    Measured (docs/rendering.md section 7): mean ratio 0.99-1.01, corrected error 6-12 % at 81 x 79 against
    2 x 128 spp. Asserted: mean within 6 %, corrected error under 15 % (the reference's noise, about 30 % per
    pixel here, makes the corrected error itself uncertain by a few per cent), and under the octaves' error."""
    scene = thick_cloud()
    camera = scene.camera("side", 48, 48)
    halves = tuple(render_mitsuba(scene.density, scene.grid, camera, scene.sun, RenderSettings(), max_depth=256,
                                  spp=32, seed=seed, variant=variant) for seed in (1, 2))
    opacity = 1.0 - render(scene.density, scene.grid, camera, None, Sky(colour=(1, 1, 1), strength=1.0), None,
                           settings=RenderSettings(albedo=0.0, supersample=4, min_transmittance=0.0))[..., 0]
    mask = opacity > 0.05
    image = render(scene.density, scene.grid, camera, scene.sun, None, None)
    octaves = render(scene.density, scene.grid, camera, scene.sun, None, None, settings=RenderSettings(ms_model="octaves"))
    err = cloud_error(image, halves, mask)
    err_octaves = cloud_error(octaves, halves, mask)
    print(f"\nmultiple scattering, Mitsuba {variant} max_depth 256, 2 x 32 spp at 48 x 48: "
          + ", ".join(f"{k} {v:.3f}" for k, v in err.items())
          + f"; octaves: mean ratio {err_octaves['mean_ratio']:.3f}, corrected {err_octaves['corrected']:.3f}")
    assert abs(err["mean_ratio"] - 1.0) < 0.06
    assert err["corrected"] < 0.15
    assert err["corrected"] < err_octaves["corrected"]
