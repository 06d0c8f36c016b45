"""Phase functions (NumPy versions; the kernels inline the same formulas).

Convention: ``cos_theta`` is the cosine of the scattering angle between the light's direction of travel and the
scattered light's direction of travel, so ``cos_theta = 1`` is straight-through (forward) scattering and ``g > 0``
means forward-peaked. For a camera ray with unit direction ``d`` (camera to scene) and a sun with unit direction
``s`` (scene to sun), ``cos_theta = dot(s, d)``: looking toward the sun sees the forward lobe (the silver lining).
Normalised over the sphere: ``integral p dOmega = 1``.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["henyey_greenstein", "two_lobe_hg", "isotropic"]

INV_4PI = 1.0 / (4.0 * math.pi)


def henyey_greenstein(cos_theta: np.ndarray | float, g: float) -> np.ndarray:
    """Henyey-Greenstein (1941): ``(1 - g^2) / (4 pi (1 + g^2 - 2 g cos_theta)^1.5)``, mean cosine ``g``."""
    c = np.asarray(cos_theta, dtype=np.float64)
    denom = 1.0 + g * g - 2.0 * g * c
    return INV_4PI * (1.0 - g * g) / (denom * np.sqrt(denom))


def two_lobe_hg(cos_theta: np.ndarray | float, g_forward: float, g_back: float, back_weight: float) -> np.ndarray:
    """``(1 - w) HG(g_forward) + w HG(g_back)``: Mitsuba's ``blendphase`` with ``weight = w``, ``phase1 =
    hg(g_forward)``, ``phase2 = hg(g_back)``. Mean cosine ``(1 - w) g_forward + w g_back``."""
    return (1.0 - back_weight) * henyey_greenstein(cos_theta, g_forward) + back_weight * henyey_greenstein(
        cos_theta, g_back
    )


def isotropic(cos_theta: np.ndarray | float) -> np.ndarray:
    """``1 / (4 pi)`` everywhere."""
    return np.full_like(np.asarray(cos_theta, dtype=np.float64), INV_4PI)
