"""Robust centre and scale: normal runs hold rare, huge surprises (fast transients) that must not set a scale."""

from __future__ import annotations

import numpy as np


def robust_center_scale(x: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Median and 1.4826 x median absolute deviation (the standard deviation for Gaussian data) along ``axis``,
    NaN left out: normal runs hold rare, huge surprises (fast transients) that must not set the scale."""
    center = np.nanmedian(x, axis)
    scale = 1.4826 * np.nanmedian(np.abs(x - np.expand_dims(center, axis)), axis)
    return center, np.where(np.isfinite(scale) & (scale > 1e-9), scale, 1.0)
