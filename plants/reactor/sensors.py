"""The reactor's instruments: temperatures, headspace pressure, coolant flow and an absorbance spectrum.

=======================  ===========  ==========================================================================
reading                  unit         model (noise: Gaussian, standard deviation from :class:`SensorConfig`)
=======================  ===========  ==========================================================================
T_K                      K            reactor temperature (thermocouple)
Tj_K                     K            jacket temperature
P_kPa                    kPa          headspace: inert gas at constant volume P0 T/T0 plus the solvent's (water)
                                      vapour pressure by Antoine's equation
coolant_flow_L_per_min   L/min        coolant flow actually delivered, over the interval before the sample
coolant_inlet_K          K            coolant temperature at the jacket inlet, over the interval before the sample
absorbance               AU           Beer-Lambert: l (eps_A(lambda) Ca + eps_B(lambda) Cb) + baseline + noise,
                                      on ``n_wavelengths`` wavelengths; A and B have distinct Gaussian bands; the
                                      baseline offset and slope drift as random walks
=======================  ===========  ==========================================================================
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SCALARS = ("T_K", "Tj_K", "P_kPa", "coolant_flow_L_per_min", "coolant_inlet_K")
"""Names (and units, in the suffix) of the scalar readings, in channel order."""

# Antoine coefficients for water, log10(P / mmHg) = A - B / (C + T / degC), two ranges joined at 100 degC.
_ANTOINE_LOW = (8.07131, 1730.63, 233.426)   # 1-100 degC
_ANTOINE_HIGH = (8.14019, 1810.94, 244.485)  # 99-374 degC
_KPA_PER_MMHG = 0.133322


@dataclass(frozen=True)
class SensorConfig:
    """Noise levels and the spectrometer's layout."""

    T_sigma_K: float = 0.1
    """Reactor temperature noise, K."""
    Tj_sigma_K: float = 0.1
    """Jacket temperature noise, K."""
    P_sigma_kPa: float = 0.2
    """Pressure noise, kPa."""
    flow_sigma_L_per_min: float = 0.5
    """Coolant flow noise, L/min."""
    coolant_inlet_sigma_K: float = 0.1
    """Coolant inlet temperature noise, K."""
    inert_pressure_kPa: float = 101.325
    """Inert gas pressure in the headspace at the reference temperature, kPa."""
    inert_reference_K: float = 298.15
    """Reference temperature of the inert gas charge, K."""
    n_wavelengths: int = 128
    """Number of spectral channels (64-256)."""
    wavelength_min_nm: float = 200.0
    """Shortest wavelength, nm."""
    wavelength_max_nm: float = 450.0
    """Longest wavelength, nm."""
    path_length_cm: float = 1.0
    """Optical path length l, cm."""
    spectrum_sigma_AU: float = 0.002
    """Absorbance noise per wavelength, AU."""
    baseline_drift_AU_per_sqrt_min: float = 0.002
    """Random-walk intensity of the baseline offset, AU/sqrt(min); the slope drifts at half of it."""

    def __post_init__(self) -> None:
        if not 64 <= self.n_wavelengths <= 256:
            raise ValueError(f"n_wavelengths must be within 64-256, got {self.n_wavelengths}")
        for name, value in vars(self).items():
            if "sigma" in name and not value >= 0:
                raise ValueError(f"sensor noise {name} must be >= 0, got {value}")
        if not self.wavelength_min_nm < self.wavelength_max_nm:
            raise ValueError("wavelength_min_nm must be below wavelength_max_nm")

    @property
    def wavelengths_nm(self) -> np.ndarray:
        return np.linspace(self.wavelength_min_nm, self.wavelength_max_nm, self.n_wavelengths)

    def sigma(self, name: str) -> float:
        """Noise standard deviation of the reading ``name``: a scalar, or 'absorbance' (per wavelength)."""
        return {"T_K": self.T_sigma_K, "Tj_K": self.Tj_sigma_K, "P_kPa": self.P_sigma_kPa,
                "coolant_flow_L_per_min": self.flow_sigma_L_per_min,
                "coolant_inlet_K": self.coolant_inlet_sigma_K, "absorbance": self.spectrum_sigma_AU}[name]


def _band(wl, centre_nm, width_nm, peak):
    return peak * np.exp(-0.5 * ((wl - centre_nm) / width_nm) ** 2)


def absorptivities(wavelengths_nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Molar absorptivities (eps_A, eps_B), each (n_wavelengths,), L/(mol cm).

    A: strong band at 260 nm and a weak one at 380 nm. B: band at 320 nm with a shoulder at 230 nm.
    """
    wl = np.asarray(wavelengths_nm, dtype=float)
    eps_A = _band(wl, 260.0, 18.0, 0.9) + _band(wl, 380.0, 25.0, 0.15)
    eps_B = _band(wl, 320.0, 22.0, 0.7) + _band(wl, 230.0, 12.0, 0.35)
    return eps_A, eps_B


def absorbance_coefficients(cfg: SensorConfig) -> np.ndarray:
    """Beer-Lambert's l eps_A(lambda), l eps_B(lambda) on the spectrometer's wavelengths: (2, n_wavelengths)
    float32, the absorbance in AU per mol/L of A and of B."""
    return (cfg.path_length_cm * np.stack(absorptivities(cfg.wavelengths_nm))).astype(np.float32)


def baseline(walk_AU: np.ndarray, wavelengths_nm: np.ndarray) -> np.ndarray:
    """The spectrum's baseline (..., n_wavelengths) float32, AU, from its random walk (..., 2): the offset
    walk[..., 0] at every wavelength plus the slope walk[..., 1] / 2 across the range, zero at the mean wavelength."""
    wl = np.asarray(wavelengths_nm)
    x = (wl - wl.mean()) / (wl.max() - wl.min())
    return (walk_AU[..., :1] + 0.5 * walk_AU[..., 1:] * x).astype(np.float32)


def vapour_pressure_kPa(T_K):
    """Vapour pressure of water by Antoine's equation, kPa (two coefficient sets, joined at 100 degC)."""
    T_C = np.asarray(T_K, dtype=float) - 273.15
    lo = 10 ** (_ANTOINE_LOW[0] - _ANTOINE_LOW[1] / (_ANTOINE_LOW[2] + T_C))
    hi = 10 ** (_ANTOINE_HIGH[0] - _ANTOINE_HIGH[1] / (_ANTOINE_HIGH[2] + T_C))
    return np.where(T_C < 100.0, lo, hi) * _KPA_PER_MMHG


def headspace_pressure_kPa(T_K, cfg: SensorConfig):
    """Total headspace pressure: inert gas P0 T/T0 plus water vapour, kPa."""
    T = np.asarray(T_K, dtype=float)
    return cfg.inert_pressure_kPa * T / cfg.inert_reference_K + vapour_pressure_kPa(T)


def held_before(u: np.ndarray) -> np.ndarray:
    """What an instrument at sample k sees of a zero-order-held input u (steps,), u[k] applied over [t_k, t_k+1):
    the value of the interval before, u[k - 1]; at k = 0, u[0] (the input the run starts with)."""
    u = np.asarray(u)
    return np.concatenate([u[:1], u[:-1]]) if u.size else u


def true_scalars(state: dict[str, np.ndarray], cfg: SensorConfig) -> dict[str, np.ndarray]:
    """Noise-free scalar readings of one run from its true state: keys of ``SCALARS``, arrays (steps,).

    state needs T_K, Tj_K (at the sample instants) and coolant_flow_L_per_min, coolant_inlet_K (actually applied,
    after actuator faults, over the interval from each sample). The coolant readings are causal: at sample k they
    show the coolant of the interval before (``held_before``), not the one the policy chooses at k.
    """
    return {
        "T_K": state["T_K"],
        "Tj_K": state["Tj_K"],
        "P_kPa": headspace_pressure_kPa(state["T_K"], cfg),
        "coolant_flow_L_per_min": held_before(state["coolant_flow_L_per_min"]),
        "coolant_inlet_K": held_before(state["coolant_inlet_K"]),
    }


def spectrum(Ca_mol_per_L: np.ndarray, Cb_mol_per_L: np.ndarray, cfg: SensorConfig, dt_min: float,
             rng: np.random.Generator) -> np.ndarray:
    """Measured absorbance (steps, n_wavelengths) in AU for one run's concentration traces (steps,)."""
    wl = cfg.wavelengths_nm
    steps = len(Ca_mol_per_L)
    C = np.stack([Ca_mol_per_L, Cb_mol_per_L], axis=1).astype(np.float32)
    walk = np.cumsum(rng.standard_normal((steps, 2)), axis=0) * cfg.baseline_drift_AU_per_sqrt_min * np.sqrt(dt_min)
    out = rng.standard_normal((steps, len(wl)), dtype=np.float32)
    out *= np.float32(cfg.spectrum_sigma_AU)
    out += C @ absorbance_coefficients(cfg)
    out += baseline(walk, wl)
    return out
