"""Tests for the 2D density maps: spectra, shapes, ranges, orientation, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cumuliform.noise import (
    centre_high_map,
    fbm_noise,
    map_from_image,
    radial_power_spectrum,
    save_map_png,
)

FIT_BAND = (0.02, 0.25)  # cycles per sample: above the few noisy low rings, below the corner-starved top
SEEDS = (0, 1, 2)


def spectral_slope(beta: float, shape: tuple[int, int] = (256, 256)) -> float:
    """Log-log slope of the seed-averaged radial power spectrum over FIT_BAND."""
    spectra = [radial_power_spectrum(fbm_noise(shape, beta, seed)) for seed in SEEDS]
    freqs = spectra[0][0]
    power = np.mean([p for _, p in spectra], axis=0)
    band = (freqs >= FIT_BAND[0]) & (freqs <= FIT_BAND[1])
    assert band.sum() >= 10
    return float(np.polyfit(np.log(freqs[band]), np.log(power[band]), 1)[0])


# --- fbm_noise: spectrum ------------------------------------------------------------------------------------


@pytest.mark.parametrize("beta", [2.7, 3.0, 3.3])
def test_power_spectrum_slope_is_minus_beta(beta: float) -> None:
    assert spectral_slope(beta) == pytest.approx(-beta, abs=0.15)


def test_slope_test_discriminates_wrong_beta() -> None:
    slope = spectral_slope(2.0)
    assert abs(slope - (-3.0)) > 0.15
    assert slope == pytest.approx(-2.0, abs=0.15)


def test_slope_on_non_square_map() -> None:
    assert spectral_slope(3.0, shape=(125, 300)) == pytest.approx(-3.0, abs=0.15)


def test_non_square_noise_is_isotropic() -> None:
    """Power at the same physical frequency must match along y and x (frequencies in cycles per sample).

    With ny=128, nx=512 the bin (ky, 0) and the bin (0, 4 ky) are both f = ky / 128; frequencies counted in
    bin indices instead would make them differ by a factor 4^beta = 64.
    """
    ny, nx, beta = 128, 512, 3.0
    log_ratios = []
    for seed in SEEDS:
        power = np.abs(np.fft.fft2(fbm_noise((ny, nx), beta, seed))) ** 2
        ky = np.arange(1, 17)
        log_ratios.append(np.log(power[ky, 0] / power[0, 4 * ky]))
    assert abs(np.mean(log_ratios)) < np.log(1.5)


def test_radial_power_spectrum_locates_a_cosine() -> None:
    """The helper itself: a cosine of 0.125 cycles per sample peaks at f = 0.125, along either axis."""
    ny, nx = 32, 64
    iy, ix = np.mgrid[0:ny, 0:nx]
    for field in (np.cos(2 * np.pi * 4 * iy / ny), np.cos(2 * np.pi * 8 * ix / nx)):
        freqs, power = radial_power_spectrum(field)
        assert freqs[np.argmax(power)] == pytest.approx(0.125, abs=0.01)
        assert np.all(np.diff(freqs) > 0) and freqs[0] > 0 and freqs[-1] <= 0.5 + 1e-12


def test_radial_power_spectrum_rejects_bad_fields() -> None:
    with pytest.raises(ValueError, match="field"):
        radial_power_spectrum(np.zeros(16))
    with pytest.raises(ValueError, match="field"):
        radial_power_spectrum(np.full((8, 8), np.nan))


# --- fbm_noise: shapes, range, determinism ------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(125, 300), (64, 64), (8, 8), (9, 13), (1000, 1000)])
def test_shape_dtype_and_exact_unit_range(shape: tuple[int, int]) -> None:
    field = fbm_noise(shape, 3.0, 7)
    assert field.shape == shape
    assert field.dtype == np.float64
    assert field.min() == 0.0 and field.max() == 1.0
    assert np.all(np.isfinite(field))


@pytest.mark.parametrize("beta", [0.0, 5.0])
def test_extreme_betas_still_give_unit_range(beta: float) -> None:
    field = fbm_noise((64, 48), beta, 3)
    assert field.min() == 0.0 and field.max() == 1.0


def test_deterministic_for_a_seed_and_seeds_differ() -> None:
    a = fbm_noise((125, 300), 3.0, 42)
    np.testing.assert_array_equal(a, fbm_noise((125, 300), 3.0, 42))
    assert not np.allclose(a, fbm_noise((125, 300), 3.0, 43))


def test_higher_beta_is_smoother() -> None:
    """Sanity of the sign: neighbouring cells differ less as beta grows."""
    roughness = [np.abs(np.diff(fbm_noise((128, 128), b, 5), axis=1)).mean() for b in (1.0, 2.0, 3.0)]
    assert roughness[0] > roughness[1] > roughness[2]


@pytest.mark.parametrize(
    "shape",
    [(64,), (8, 8, 8), "64x64", 64, (7, 64), (64, 0), (-8, 8), (8.0, 8), (True, 8), (100_000, 100_000)],
)
def test_bad_shape_is_rejected(shape: object) -> None:
    with pytest.raises(ValueError, match="shape"):
        fbm_noise(shape, 3.0, 0)  # type: ignore[arg-type]


@pytest.mark.parametrize("beta", [-0.1, 5.1, float("nan"), float("inf"), "3", None, True])
def test_bad_beta_is_rejected(beta: object) -> None:
    with pytest.raises(ValueError, match="beta"):
        fbm_noise((16, 16), beta, 0)  # type: ignore[arg-type]


@pytest.mark.parametrize("seed", [-1, 1.5, "0", None, False])
def test_bad_seed_is_rejected(seed: object) -> None:
    with pytest.raises(ValueError, match="seed"):
        fbm_noise((16, 16), 3.0, seed)  # type: ignore[arg-type]


def test_numpy_ints_are_accepted() -> None:
    field = fbm_noise((np.int64(16), np.int32(24)), np.float32(3.0), np.uint8(4))  # type: ignore[arg-type]
    assert field.shape == (16, 24)


# --- centre_high_map ----------------------------------------------------------------------------------------


def edge_values(field: np.ndarray) -> np.ndarray:
    return np.concatenate([field[0], field[-1], field[:, 0], field[:, -1]])


@pytest.mark.parametrize("shape", [(64, 64), (125, 300)])
@pytest.mark.parametrize("noise_amplitude", [0.0, 0.3])
def test_centre_high_map_is_high_at_centre(shape: tuple[int, int], noise_amplitude: float) -> None:
    field = centre_high_map(shape, noise_amplitude=noise_amplitude, seed=1)
    ny, nx = shape
    assert field.shape == shape
    assert field.min() == 0.0 and field.max() == 1.0
    assert field[ny // 2, nx // 2] > 0.5 > edge_values(field).max()


def test_centre_high_map_is_symmetric_without_noise_and_not_with_it() -> None:
    smooth = centre_high_map((64, 64))
    np.testing.assert_allclose(smooth, smooth[::-1, :], atol=1e-12)
    np.testing.assert_allclose(smooth, smooth[:, ::-1], atol=1e-12)
    noisy = centre_high_map((64, 64), noise_amplitude=0.3, seed=2)
    assert not np.allclose(noisy, noisy[:, ::-1], atol=1e-3)
    np.testing.assert_array_equal(noisy, centre_high_map((64, 64), noise_amplitude=0.3, seed=2))


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"sigma": 0.0}, "sigma"),
        ({"sigma": float("nan")}, "sigma"),
        ({"noise_amplitude": 1.5}, "noise_amplitude"),
        ({"noise_amplitude": -0.1}, "noise_amplitude"),
        ({"beta": 9.0}, "beta"),
        ({"seed": -3}, "seed"),
    ],
)
def test_centre_high_map_rejects_bad_arguments(kwargs: dict[str, float], name: str) -> None:
    with pytest.raises(ValueError, match=name):
        centre_high_map((64, 64), **kwargs)  # type: ignore[arg-type]


def test_centre_high_map_rejects_bad_shape() -> None:
    with pytest.raises(ValueError, match="shape"):
        centre_high_map((4, 64))


# --- map_from_image -----------------------------------------------------------------------------------------


def write_png(path: Path, pixels: np.ndarray) -> Path:
    Image.fromarray(pixels.astype(np.uint8)).save(path)
    return path


def test_vertical_gradient_top_of_picture_is_max_y(tmp_path: Path) -> None:
    """Bright top row, dark bottom row: the map rises with iy, exactly iy / (ny - 1)."""
    ny, nx = 8, 12
    rows = 10 * (ny - 1 - np.arange(ny))  # picture row 0 (top) is brightest
    path = write_png(tmp_path / "vertical.png", np.repeat(rows[:, None], nx, axis=1))
    density = map_from_image(path)
    assert density.shape == (ny, nx)
    expected = np.repeat((np.arange(ny) / (ny - 1))[:, None], nx, axis=1)
    np.testing.assert_allclose(density, expected, atol=1e-12)
    assert density.min() == 0.0 and density.max() == 1.0


def test_horizontal_gradient_left_of_picture_is_min_x(tmp_path: Path) -> None:
    ny, nx = 8, 16
    path = write_png(tmp_path / "horizontal.png", np.repeat((15 * np.arange(nx))[None, :], ny, axis=0))
    density = map_from_image(path)
    np.testing.assert_allclose(density, np.repeat((np.arange(nx) / (nx - 1))[None, :], ny, axis=0))


def test_resampling_keeps_orientation(tmp_path: Path) -> None:
    rows = np.linspace(255, 0, 8)  # bright top
    path = write_png(tmp_path / "small.png", np.repeat(rows[:, None], 16, axis=1))
    density = map_from_image(path, shape=(32, 48))
    assert density.shape == (32, 48)
    assert density.min() == 0.0 and density.max() == 1.0
    column = density[:, 20]
    assert np.all(np.diff(column) >= 0) and column[-1] > column[0]


def test_rgb_is_converted_by_luminance(tmp_path: Path) -> None:
    """Pure red, green, blue at full intensity differ in luma (a plain channel mean would call them equal)."""
    pixels = np.zeros((8, 8, 3))
    pixels[:, 0:2, 0] = 255  # red
    pixels[:, 2:4, 1] = 255  # green
    pixels[:, 4:6, 2] = 255  # blue; columns 6-7 black
    density = map_from_image(write_png(tmp_path / "rgb.png", pixels))
    red, green, blue, black = density[0, 0], density[0, 2], density[0, 4], density[0, 6]
    assert green == 1.0 and black == 0.0
    assert red == pytest.approx(0.299 / 0.587, rel=1e-5)
    assert blue == pytest.approx(0.114 / 0.587, rel=1e-5)


def test_sixteen_bit_greyscale_keeps_precision(tmp_path: Path) -> None:
    pixels = np.repeat(np.arange(16, dtype=np.uint16)[None, :] * 4000, 8, axis=0)
    path = tmp_path / "deep.png"
    Image.fromarray(pixels).save(path)
    np.testing.assert_allclose(map_from_image(path)[0], np.arange(16) / 15, atol=1e-6)


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.png"
    with pytest.raises(FileNotFoundError, match="nope.png"):
        map_from_image(path)


def test_not_an_image(tmp_path: Path) -> None:
    path = tmp_path / "fake.png"
    path.write_text("this is not a picture\n")
    with pytest.raises(ValueError, match="fake.png"):
        map_from_image(path)


def test_constant_image_is_rejected(tmp_path: Path) -> None:
    path = write_png(tmp_path / "flat.png", np.full((8, 8), 128))
    with pytest.raises(ValueError, match=r"constant.*flat\.png"):
        map_from_image(path)


def test_map_from_image_rejects_bad_shape(tmp_path: Path) -> None:
    path = write_png(tmp_path / "ok.png", np.arange(64).reshape(8, 8))
    with pytest.raises(ValueError, match="shape"):
        map_from_image(path, shape=(3, 3))


# --- save_map_png -------------------------------------------------------------------------------------------


def test_save_map_png_writes_picture_with_y_up(tmp_path: Path) -> None:
    """High iy half set to 1: in the picture (origin lower) its colour must sit above the 0 colour."""
    density = np.zeros((32, 32))
    density[16:, :] = 1.0
    path = save_map_png(density, tmp_path / "map.png")
    assert path == tmp_path / "map.png"
    assert [p.name for p in tmp_path.iterdir()] == ["map.png"]  # no temporary left behind

    with Image.open(path) as image:
        assert image.format == "PNG"
        rgb = np.asarray(image.convert("RGB"), dtype=np.int64)
    left = rgb[:, : rgb.shape[1] // 2]  # the map's axes, away from the colour bar on the right
    high = np.all(np.abs(left - [253, 231, 37]) <= 3, axis=-1)  # viridis(1)
    low = np.all(np.abs(left - [68, 1, 84]) <= 3, axis=-1)  # viridis(0)
    assert high.sum() > 100 and low.sum() > 100
    assert np.nonzero(high)[0].mean() < np.nonzero(low)[0].mean()  # smaller picture row = higher up


def test_save_map_png_replaces_existing_file(tmp_path: Path) -> None:
    path = tmp_path / "map.png"
    path.write_bytes(b"old")
    save_map_png(fbm_noise((16, 24), 3.0, 0), path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_save_map_png_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="missing"):
        save_map_png(np.zeros((8, 8)), tmp_path / "missing" / "map.png")
    with pytest.raises(ValueError, match="2D"):
        save_map_png(np.zeros(8), tmp_path / "map.png")
    assert list(tmp_path.iterdir()) == []
