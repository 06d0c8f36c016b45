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

Multiple scattering (printed, loosely bounded): full ``physical`` shading (octaves on) against ``max_depth = 64``.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from cumuliform.render import RenderSettings, render
from cumuliform.render.mitsuba_reference import ValidationScene, choose_variant, error_vs_reference, render_mitsuba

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
EXPOSURE_MULTIPLE = 4.0


@pytest.fixture(scope="module")
def scene():
    return ValidationScene()


@pytest.fixture(scope="module")
def variant():
    return choose_variant()


def _halves(scene, camera, variant, max_depth, spp, settings):
    return tuple(
        render_mitsuba(scene.density, scene, camera, scene.sun, settings, max_depth=max_depth, spp=spp, seed=seed,
                       variant=variant)
        for seed in (1, 2)
    )


@pytest.mark.parametrize("view, spp", [("side", 96), ("above", 48)])
def test_single_scattering_matches_mitsuba(scene, variant, view, spp):
    camera = scene.camera(view)
    settings = RenderSettings(multiple_scattering=False, min_transmittance=0.0, supersample=3)
    t = time.perf_counter()
    halves = _halves(scene, camera, variant, 2, spp, settings)
    t_mitsuba = time.perf_counter() - t
    image = render(scene.density, scene, camera, scene.sun, None, None, settings=settings)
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


def test_multiple_scattering_approximation_against_mitsuba(scene, variant):
    camera = scene.camera("side", 64, 64)
    settings = RenderSettings(min_transmittance=0.0, supersample=3)
    t = time.perf_counter()
    halves = _halves(scene, camera, variant, 64, 64, settings)
    t_mitsuba = time.perf_counter() - t
    image = render(scene.density, scene, camera, scene.sun, None, None, settings=settings)
    single = render(scene.density, scene, camera, scene.sun, None, None,
                    settings=settings.replace(multiple_scattering=False))
    ref = 0.5 * (halves[0] + halves[1])
    err = error_vs_reference(image, halves, EXPOSURE_MULTIPLE)
    err_single = error_vs_reference(single, halves, EXPOSURE_MULTIPLE)
    print(f"\nmultiple scattering, Mitsuba {variant} max_depth 64, 2 x 64 spp at 64 x 64 in {t_mitsuba:.1f} s: "
          + ", ".join(f"{k} {100 * v:.1f} %" for k, v in err.items())
          + f"; mean radiance ratio {image.mean() / ref.mean():.3f}"
          + f"; single scattering alone: corrected {100 * err_single['corrected']:.1f} %,"
          + f" mean ratio {single.mean() / ref.mean():.3f}")
    assert err["corrected"] < 0.3  # measured 19 % (side) against a 2 x 256-spp 128 x 128 reference
    assert err["corrected"] < err_single["corrected"]  # the octaves bring it closer than single scattering
