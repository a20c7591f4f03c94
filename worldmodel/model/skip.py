"""The anchored design's linear skip, fitted once on the training runs (:mod:`.anchored`).

    lin_t = Theta^T [y_{t-1}, y_{t-2}, a_{t-1}, a_{t-2}, 1]        Theta (d, M), d = 2M + 2A + 1

Ridge regression over every step t >= 2 of every training run, every coefficient but the intercept penalised;
with ``ModelConfig.anchor_skip_fit`` 'huber' (the default), reweighted by Huber weights so that the runaway and
fault steps that dominate the squared error weigh less and the skip fits normal operation. s, the scale of its
residuals (``anchor_scale``), is the unit of the forecast's correction and of the innovation the encoder reads.
"""

from __future__ import annotations

import numpy as np

from worldmodel.config import ModelConfig


def fit(X: np.ndarray, Y: np.ndarray, cfg: ModelConfig) -> tuple[np.ndarray, np.ndarray]:
    """Theta (d, M) of Y (n, M) on the regressors X (n, d) (the intercept's column last), and s (M,): the
    standard deviation of the residuals, or with ``anchor_scale`` 'mad' 1.4826 times their median absolute
    deviation, at least 1e-3 (a coordinate the skip predicts exactly still gets a correction scale)."""
    d = X.shape[1]
    penalty = np.sqrt(cfg.anchor_ridge * len(X)) * np.eye(d)[:-1]  # every coefficient but the intercept
    theta = np.linalg.lstsq(np.concatenate([X, penalty]), np.concatenate([Y, np.zeros((d - 1, Y.shape[1]))]),
                            rcond=None)[0]
    if cfg.anchor_skip_fit == "huber":
        theta = huber_fit(X, Y, penalty, theta)
    R = Y - X @ theta
    s = R.std(0) if cfg.anchor_scale == "std" else robust_std(R)
    return theta, np.maximum(s, 1e-3)


HUBER_C, HUBER_ITERATIONS = 1.345, 8
"""The robust fit's Huber threshold (in MADs scaled to a normal's standard deviation) and its iterations."""


def robust_std(R: np.ndarray) -> np.ndarray:
    """(M,) 1.4826 times the median absolute deviation of each column of R (n, M): a normal's standard deviation,
    which a few hundredfold residuals do not move."""
    return 1.4826 * np.median(np.abs(R - np.median(R, 0)), 0)


def huber_fit(X: np.ndarray, Y: np.ndarray, penalty: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Ridge regression of each column of Y (n, M) on X (n, d) with Huber weights, by iteratively reweighted least
    squares from ``theta`` (d, M): a residual beyond HUBER_C robust standard deviations (1.4826 MAD) weighs
    HUBER_C sigma / |r| of one within them."""
    theta = theta.copy()
    zeros = np.zeros((len(penalty), 1))
    for _ in range(HUBER_ITERATIONS):
        R = Y - X @ theta
        sigma = robust_std(R) + 1e-12
        for j in range(Y.shape[1]):
            root_w = np.sqrt(np.minimum(1.0, HUBER_C * sigma[j] / np.maximum(np.abs(R[:, j]), 1e-300)))[:, None]
            theta[:, j] = np.linalg.lstsq(np.concatenate([X * root_w, penalty]),
                                          np.concatenate([Y[:, j:j + 1] * root_w, zeros]), rcond=None)[0][:, 0]
    return theta
