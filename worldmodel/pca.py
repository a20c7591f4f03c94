"""Principal axes of data rows, with deterministic signs: a spectrum's basis (the readings, the anchored design's
coordinates, the dreamer design's decoder basis) and the monitor's mean-shift directions."""

from __future__ import annotations

import numpy as np


def principal_axes(x):
    """Principal axes of rows x (N, n) numpy: (mean (n,), variances (n,) descending and >= 0, eigenvectors (n, n)
    as columns in the same order, each signed so that its largest entry is positive: the same data, the same
    axes). The covariance is the sample one (ddof 1); a single row gives zero variances and the unit axes."""
    x = np.asarray(x, np.float64)
    center = x.mean(0)
    if len(x) < 2:
        return center, np.zeros(x.shape[1]), np.eye(x.shape[1])
    w, v = np.linalg.eigh(np.cov((x - center).T).reshape(x.shape[1], x.shape[1]))
    w, v = np.clip(w[::-1], 0, None), v[:, ::-1]
    return center, w, v * np.sign(v[np.abs(v).argmax(0), np.arange(v.shape[1])])
