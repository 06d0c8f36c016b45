"""From linear HDR radiance to 8-bit sRGB: the one tone map every picture and the Mitsuba comparison use.

``tonemap_float(hdr, exposure)``, per channel (default exposure ``DEFAULT_EXPOSURE = 2``: with the default lights,
the sunlit side of a thick cloud rendered with ``"physical"`` shading comes out white, not grey):

1. ``x = exposure * hdr`` (negative values and NaN become 0);
2. the ACES filmic curve as fitted by Narkowicz (2015):
   ``f(x) = x (2.51 x + 0.03) / (x (2.43 x + 0.59) + 0.14)``, clipped to [0, 1]
   (``f(0) = 0``, ``f(1) = 0.80``, ``f(x) = 1`` from ``x = 7.24`` up; strictly increasing below that);
3. the sRGB transfer function (IEC 61966-2-1): ``12.92 y`` for ``y <= 0.0031308``, else
   ``1.055 y^(1/2.4) - 0.055``.

``tonemap(hdr, exposure)`` is ``round(255 * tonemap_float(hdr, exposure))`` as uint8.
"""

from __future__ import annotations

import math

import numpy as np

from cumuliform.validation import as_real

__all__ = ["tonemap", "tonemap_float", "aces_filmic", "srgb_encode", "DEFAULT_EXPOSURE"]

DEFAULT_EXPOSURE = 2.0


def aces_filmic(x: np.ndarray) -> np.ndarray:
    """Narkowicz's ACES fit, clipped to [0, 1]."""
    y = (x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14)
    return np.clip(y, 0.0, 1.0)


def srgb_encode(y: np.ndarray) -> np.ndarray:
    """The sRGB opto-electronic transfer function on [0, 1]."""
    y = np.clip(y, 0.0, 1.0)
    return np.where(y <= 0.0031308, 12.92 * y, 1.055 * np.power(y, 1.0 / 2.4) - 0.055)


def tonemap_float(hdr: np.ndarray, exposure: float = DEFAULT_EXPOSURE) -> np.ndarray:
    """sRGB-encoded values in [0, 1], float32, same shape as ``hdr``."""
    exposure = as_real("exposure", exposure, 0.0, math.inf)
    x = np.asarray(hdr, dtype=np.float64) * exposure
    x = np.where(np.isfinite(x) & (x > 0), x, np.where(np.isposinf(x), 1e30, 0.0))
    return srgb_encode(aces_filmic(x)).astype(np.float32)


def tonemap(hdr: np.ndarray, exposure: float = DEFAULT_EXPOSURE) -> np.ndarray:
    """8-bit sRGB: ``round(255 * tonemap_float(hdr, exposure))``."""
    return np.rint(tonemap_float(hdr, exposure) * 255.0).astype(np.uint8)
