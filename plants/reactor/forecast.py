"""The reactor's own forecast of its readings: its equations, started from the true state, under the known inputs.

The ideal predictor that a learned model's open-loop forecast is measured against (examples/prediction_floor.py).
From the state recorded at sample s (``/cstr/state``: Ca, Cb, T, Tj), the four-state model is integrated over the
next H sample intervals with the coolant actually applied, and every state is turned into noise-free readings.
The unmeasured disturbances (feed temperature and concentration, the k0 and UA factors) are either

- ``"known"``: their recorded future values. What such a forecast still misses, no predictor can know: the
  instruments' white noise and the spectrometer's baseline random walk; or
- ``"held"``: held at their values at s, the forecast of a predictor that knows the present exactly.

The spectrum's baseline (an offset and a slope across the wavelengths, each a random walk, so that its best
forecast is its present value) is fitted to the spectrum recorded at s by least squares, and held. Sensor faults
(bias, drift) are not forecast: the readings are those of healthy instruments.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from . import cstr, sensors
from .recording import PLANT, config_from_dict
from plants.recording import Recording

DISTURBANCES = ("known", "held")
"""What the forecast knows of the unmeasured disturbances over the horizon."""
_DISTURBANCE_FIELDS = ("Tf_K", "Caf_mol_per_L", "k_factor", "UA_factor")


def forecast(rec: Recording, sample: int, horizon: int, disturbances: str = "known") -> dict[str, dict]:
    """Noise-free readings of a reactor recording at samples ``sample + 1 .. sample + horizon``.

    Returns {"/cstr/sensors": {name: (H,) for name in sensors.SCALARS}, "/cstr/spectrum": {"absorbance": (H, W)}},
    in the units of the recording. Raises ValueError for a recording of another plant, one without the state
    channel, a window past its end, or an unknown ``disturbances``.
    """
    if disturbances not in DISTURBANCES:
        raise ValueError(f"disturbances must be one of {', '.join(DISTURBANCES)}, got {disturbances!r}")
    if rec.metadata.get("plant") != PLANT:
        raise ValueError(f"{rec.path}: a reactor (cstr) recording is needed, this one is of "
                         f"{rec.metadata.get('plant')!r}")
    if "/cstr/state" not in rec.channels:
        raise ValueError(f"{rec.path}: no /cstr/state channel, so no true state to start from")
    cfg = config_from_dict(rec.metadata["config"])
    state = rec.channel("/cstr/state").data
    steps = len(state["T_K"])
    if not (0 <= sample and horizon >= 1 and sample + horizon < steps):
        raise ValueError(f"{rec.path}: samples {sample} + {horizon} are past its {steps} samples")
    p, dt = cfg.plant, cfg.sample_period_min
    x = np.array([state[k][sample] for k in ("Ca_mol_per_L", "Cb_mol_per_L", "T_K", "Tj_K")], dtype=float)
    X = np.empty((horizon, 4))
    for j in range(horizon):
        k = sample + j  # the interval k -> k + 1
        d = [state[name][k if disturbances == "known" else sample] for name in _DISTURBANCE_FIELDS]
        Tc, qc = state["coolant_inlet_K"][k], state["coolant_flow_L_per_min"][k]
        sol = solve_ivp(lambda t, y: cstr.rhs(y, p, Tc, qc, *d), (0.0, dt), x, method="LSODA", rtol=cfg.rtol,
                        atol=np.asarray(cfg.atol))
        if not sol.success:
            raise RuntimeError(f"{rec.path}: integration failed after sample {k}: {sol.message}")
        X[j] = x = sol.y[:, -1]
    # as sensors.true_scalars reads them; the coolant readings at sample k + 1 show the interval k -> k + 1
    readings = {"T_K": X[:, 2], "Tj_K": X[:, 3], "P_kPa": sensors.headspace_pressure_kPa(X[:, 2], cfg.sensors),
                "coolant_flow_L_per_min": np.array(state["coolant_flow_L_per_min"][sample:sample + horizon]),
                "coolant_inlet_K": np.array(state["coolant_inlet_K"][sample:sample + horizon])}
    E, basis = _spectrum_model(cfg.sensors)
    measured = rec.channel("/cstr/spectrum").data["absorbance"][sample].astype(float)
    now = np.array([state["Ca_mol_per_L"][sample], state["Cb_mol_per_L"][sample]]) @ E
    baseline = basis @ np.linalg.lstsq(basis, measured - now, rcond=None)[0]
    return {"/cstr/sensors": readings, "/cstr/spectrum": {"absorbance": X[:, :2] @ E + baseline}}


def _spectrum_model(cfg: sensors.SensorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Beer-Lambert's (2, W) path length times absorptivities of A and B, and the baseline's (W, 2) basis
    (offset, slope across the wavelengths), as ``sensors.spectrum`` draws them."""
    wl = cfg.wavelengths_nm
    eps_A, eps_B = sensors.absorptivities(wl)
    slope = (wl - wl.mean()) / (wl.max() - wl.min())
    return cfg.path_length_cm * np.stack([eps_A, eps_B]), np.stack([np.ones_like(slope), slope], 1)
