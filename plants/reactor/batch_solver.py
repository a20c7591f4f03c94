"""Vectorised ODE integration of many independent runs, each with its own adaptive step size and its own clock.

A campaign integrates hundreds of reactors at once. Stacking them into one system for ``solve_ivp`` would give all
of them one step size, so a single igniting run (eigenvalues ~1e3 per minute) would drag every quiet run down to
its tiny steps; even synchronising the runs at every sample instant costs (intervals x the worst run's steps per
interval) iterations. Here every run carries its own step size, error control and position in time: each
iteration advances every unfinished run by one Dormand-Prince 5(4) step within its current sample interval, and a
run that lands on the end of its interval hands over to ``on_sample`` (record the state, measure, let the policy
set the next inputs) and goes on without waiting for the others. The number of iterations is the largest step
count of any single run, and a run's trajectory does not depend on which other runs share its batch.

Accuracy is checked in the tests against a tight-tolerance ``solve_ivp`` reference (Radau, rtol = 1e-12).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

# Dormand-Prince 5(4) tableau (Hairer, Norsett & Wanner; the pair behind scipy's RK45).
_C = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0)
_A = (
    (),
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
)
_B = (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84)
_E = (71 / 57600, 0.0, -71 / 16695, 71 / 1920, -17253 / 339200, 22 / 525, -1 / 40)  # b5 - b4, 7 stages (FSAL)

Rhs = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""f(t, x, idx) -> dx/dt: t (m,) times, x (n_state, m) states of the runs ``idx`` (m,) of the batch."""
OnSample = Callable[[np.ndarray, np.ndarray, np.ndarray], None]
"""on_sample(idx, k, x): runs ``idx`` (m,) have reached sample instant k (m,) with states x (n_state, m)."""


def _combine(coeffs, k):
    out = None
    for c, kj in zip(coeffs, k):
        if c != 0.0:
            out = c * kj if out is None else out + c * kj
    return out


def dp45_step(f: Rhs, t: np.ndarray, x: np.ndarray, h: np.ndarray, idx: np.ndarray):
    """One Dormand-Prince 5(4) step for runs idx: returns (x_new (n_state, m), error estimate (n_state, m))."""
    k = [f(t, x, idx)]
    for s in range(1, 6):
        k.append(f(t + _C[s] * h, x + h * _combine(_A[s], k), idx))
    x_new = x + h * _combine(_B, k)
    k.append(f(t + h, x_new, idx))
    return x_new, h * _combine(_E, k)


def integrate_sampled(f: Rhs, x0: np.ndarray, dt: float, steps: int, rtol: float, atol, on_sample: OnSample,
                      max_iter: int = 10_000_000) -> np.ndarray:
    """Integrate runs over ``steps`` sample intervals of length ``dt``, each run at its own pace.

    x0: (n_state, n_runs) states at t = 0. ``on_sample`` is called for sample k = 0 .. steps (the last one after
    the final interval) before the runs start interval k; it may change what ``f`` returns for those runs (inputs
    held over the interval). atol: (n_state,). Returns the accepted step count per run (n_runs,).
    """
    n_state, n = x0.shape
    x = np.array(x0, dtype=float)
    atol = np.asarray(atol, dtype=float)[:, None]
    k = np.zeros(n, dtype=np.int64)
    t = np.zeros(n)
    h = np.full(n, float(dt))
    taken = np.zeros(n, dtype=np.int64)
    on_sample(np.arange(n), k.copy(), x.copy())
    idx = np.arange(n) if steps > 0 else np.arange(0)
    for _ in range(max_iter):
        if idx.size == 0:
            return taken
        ti, xi = t[idx], x[:, idx]
        t_end = (k[idx] + 1) * dt
        remaining = t_end - ti
        hi = np.minimum(h[idx], remaining)
        land = remaining - hi <= 1e-9 * dt  # the last step of an interval lands exactly on its end
        hi = np.where(land, remaining, hi)
        x_new, err_vec = dp45_step(f, ti, xi, hi, idx)
        scale = atol + rtol * np.maximum(np.abs(xi), np.abs(x_new))
        err = np.sqrt(np.mean((err_vec / scale) ** 2, axis=0))
        ok = np.isfinite(err) & (err <= 1.0)
        err = np.where(np.isfinite(err), err, 1e10)
        # elementary controller, exponent 1/5 for the 4th-order estimate; no growth right after a rejection
        factor = np.clip(0.9 * np.maximum(err, 1e-10) ** -0.2, 0.2, 5.0)
        h[idx] = hi * np.where(ok, factor, np.minimum(factor, 0.5))
        acc = idx[ok]
        x[:, acc] = x_new[:, ok]
        t[acc] = ti[ok] + hi[ok]
        taken[acc] += 1
        done = acc[land[ok]]
        if done.size:
            k[done] += 1
            t[done] = k[done] * dt
            # a step cut short to land on the boundary says little about the next interval
            h[done] = np.maximum(h[done], hi[ok][land[ok]])
            on_sample(done, k[done], x[:, done])
        idx = np.nonzero(k < steps)[0]
    raise RuntimeError(f"batch integration did not finish within {max_iter} iterations")
