"""The continuous stirred-tank reactor: exothermic, irreversible, first-order A -> B with a cooling jacket.

Mass and energy balances (time in minutes, Seborg / Henson-Seborg notation)::

    dCa/dt = q/V (Caf - Ca) - k(T) Ca
    dCb/dt = -q/V Cb + k(T) Ca
    dT/dt  = q/V (Tf - T) + (-dH)/(rho Cp) k(T) Ca - UA/(V rho Cp) (T - Tj)
    dTj/dt = qc/Vj (Tc_in - Tj) + UA/(Vj rho_c Cp_c) (T - Tj)          (jacket dynamics)
    k(T)   = k0 exp(-E/R / T)

With ``jacket_dynamics=False`` the jacket is ideal, Tj equals the coolant temperature Tc given as the input, and
(Ca, T) is exactly the classic two-state benchmark whose steady states and oscillations are tabulated in the
literature. ``integrate`` and ``steady_states`` expose that classic model; the campaign simulator in
``plants.reactor.simulate`` integrates the full four-state model for many runs at once.

Integration of single runs uses ``scipy.integrate.solve_ivp`` with the Radau IIA method (implicit, order 5,
L-stable), the analytic Jacobian, rtol = 1e-8 and atol = 1e-10: ignition and runaway transients have eigenvalues
up to ~1e3 per minute, which explicit methods can follow only with tiny steps.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

RTOL = 1e-8
"""Relative tolerance of :func:`integrate` (Radau)."""
ATOL = 1e-10
"""Absolute tolerance of :func:`integrate` (Radau), in the state's units (mol/L, K)."""


@dataclass(frozen=True)
class CSTRParams:
    """Physical parameters of the reactor. Defaults: the classic Seborg / Henson-Seborg values."""

    q_L_per_min: float = 100.0
    """Feed (and outlet) volumetric flow rate q, L/min."""
    V_L: float = 100.0
    """Reactor liquid volume V, L."""
    rho_g_per_L: float = 1000.0
    """Density of the reacting mixture rho, g/L."""
    Cp_J_per_g_K: float = 0.239
    """Heat capacity of the reacting mixture Cp, J/(g K)."""
    minus_dH_J_per_mol: float = 5.0e4
    """Heat of reaction -dH, J/mol (positive: exothermic)."""
    E_over_R_K: float = 8750.0
    """Activation energy over the gas constant E/R, K."""
    k0_per_min: float = 7.2e10
    """Arrhenius pre-exponential factor k0, 1/min."""
    UA_J_per_min_K: float = 5.0e4
    """Overall heat-transfer coefficient times area between reactor and jacket UA, J/(min K)."""
    Tf_K: float = 350.0
    """Nominal feed temperature Tf, K."""
    Caf_mol_per_L: float = 1.0
    """Nominal feed concentration of A Caf, mol/L."""
    jacket_dynamics: bool = True
    """Model the jacket temperature Tj with its own energy balance; False gives the classic two-state model."""
    Vj_L: float = 20.0
    """Jacket (coolant) volume Vj, L."""
    rho_c_g_per_L: float = 1000.0
    """Coolant density rho_c, g/L (water)."""
    Cp_c_J_per_g_K: float = 4.184
    """Coolant heat capacity Cp_c, J/(g K) (water)."""
    qc_L_per_min: float = 100.0
    """Nominal coolant flow qc, L/min (the input when ``manipulated == 'coolant_flow'``)."""
    Tc_in_K: float = 295.0
    """Nominal coolant inlet temperature Tc_in, K (the input when ``manipulated == 'coolant_inlet'``)."""
    manipulated: str = "coolant_inlet"
    """Which coolant variable the controller moves: 'coolant_inlet' (temperature, K) or 'coolant_flow' (L/min)."""

    def __post_init__(self) -> None:
        if self.manipulated not in ("coolant_inlet", "coolant_flow"):
            raise ValueError(f"manipulated must be 'coolant_inlet' or 'coolant_flow', got {self.manipulated!r}")
        if not self.jacket_dynamics and self.manipulated == "coolant_flow":
            raise ValueError("an ideal jacket (jacket_dynamics=False) sits at the coolant temperature: "
                             "coolant flow has no effect, manipulate 'coolant_inlet'")
        for name, value in asdict(self).items():
            if isinstance(value, float) and not value > 0:
                raise ValueError(f"CSTR parameter {name} must be positive, got {value}")

    @property
    def dilution_per_min(self) -> float:
        """q/V, 1/min."""
        return self.q_L_per_min / self.V_L

    @property
    def adiabatic_rise_K_L_per_mol(self) -> float:
        """(-dH)/(rho Cp), K L/mol: temperature rise per mol/L of A converted."""
        return self.minus_dH_J_per_mol / (self.rho_g_per_L * self.Cp_J_per_g_K)

    @property
    def cooling_per_min(self) -> float:
        """UA/(V rho Cp), 1/min."""
        return self.UA_J_per_min_K / (self.V_L * self.rho_g_per_L * self.Cp_J_per_g_K)


CLASSIC = CSTRParams(jacket_dynamics=False)
"""The classic two-state benchmark: ideal jacket, coolant temperature Tc as the input."""


def rate_constant(T_K, p: CSTRParams, k_factor=1.0):
    """k(T) = k0 * k_factor * exp(-E/R / T), 1/min. Broadcasts over arrays."""
    return p.k0_per_min * k_factor * np.exp(-p.E_over_R_K / T_K)


def rhs(x, p: CSTRParams, Tc_in_K, qc_L_per_min, Tf_K=None, Caf_mol_per_L=None, k_factor=1.0, UA_factor=1.0):
    """Time derivative of the four-state model.

    x: (4, ...) rows Ca mol/L, Cb mol/L, T K, Tj K; every other argument broadcasts against x[0].
    Returns (4, ...) in units per minute. ``k_factor`` and ``UA_factor`` scale k0 and UA (disturbances, faults).
    With ``p.jacket_dynamics`` False, Tj is held at Tc_in (its derivative is forced towards it exactly: dTj = 0 and
    the caller keeps Tj = Tc_in).
    """
    Ca, Cb, T, Tj = x
    Tf = p.Tf_K if Tf_K is None else Tf_K
    Caf = p.Caf_mol_per_L if Caf_mol_per_L is None else Caf_mol_per_L
    D = p.dilution_per_min
    r = rate_constant(T, p, k_factor) * Ca
    UA = p.UA_J_per_min_K * UA_factor
    Tw = Tj if p.jacket_dynamics else Tc_in_K
    heat = UA * (T - Tw)
    dCa = D * (Caf - Ca) - r
    dCb = -D * Cb + r
    dT = D * (Tf - T) + p.adiabatic_rise_K_L_per_mol * r - heat / (p.V_L * p.rho_g_per_L * p.Cp_J_per_g_K)
    if p.jacket_dynamics:
        dTj = qc_L_per_min / p.Vj_L * (Tc_in_K - Tj) + heat / (p.Vj_L * p.rho_c_g_per_L * p.Cp_c_J_per_g_K)
    else:
        dTj = np.zeros_like(dT)
    return np.stack([dCa, dCb, dT, dTj])


class FoldedRhs:
    """:func:`rhs` for runs whose inputs hold over a sample interval, the inputs folded into per-run coefficients.

    The same equations, rearranged so that each evaluation (seven per Dormand-Prince step) costs fewer operations::

        r = g exp(-E/R / T) Ca                 g   = k0 k_factor
        dCa = D Caf - D Ca - r                 c_r = UA UA_factor / (V rho Cp)
        dCb = r - D Cb                         c_j = UA UA_factor / (Vj rho_c Cp_c)
        dT  = D Tf - D T + J r - c_r (T - Tw)  e   = qc / Vj,  J = (-dH) / (rho Cp)
        dTj = e (Tc_in - Tj) + c_j (T - Tj)    Tw  = Tj, or Tc_in for an ideal jacket (then dTj = 0)

    Inputs are (m,) arrays for the m runs evaluated; x is (4, m).
    """

    def __init__(self, p: CSTRParams, Tc_in_K, qc_L_per_min, Tf_K, Caf_mol_per_L, k_factor, UA_factor):
        self.p = p
        D = p.dilution_per_min
        self.D, self.J = D, p.adiabatic_rise_K_L_per_mol
        self.DCaf, self.DTf = D * Caf_mol_per_L, D * Tf_K
        self.g = p.k0_per_min * k_factor
        UA = p.UA_J_per_min_K * UA_factor
        self.c_r = UA / (p.V_L * p.rho_g_per_L * p.Cp_J_per_g_K)
        self.c_j = UA / (p.Vj_L * p.rho_c_g_per_L * p.Cp_c_J_per_g_K)
        self.e = qc_L_per_min / p.Vj_L
        self.Tc = Tc_in_K

    def __call__(self, x, k_scale=None, UA_scale=None):
        """dx/dt (4, m); k_scale, UA_scale (m,) multiply k0 and UA further (continuous-time faults)."""
        Ca, Cb, T, Tj = x
        g = self.g if k_scale is None else self.g * k_scale
        c_r, c_j = (self.c_r, self.c_j) if UA_scale is None else (self.c_r * UA_scale, self.c_j * UA_scale)
        r = g * np.exp(-self.p.E_over_R_K / T) * Ca
        out = np.empty_like(x)
        out[0] = self.DCaf - self.D * Ca - r
        out[1] = r - self.D * Cb
        if self.p.jacket_dynamics:
            dTw = T - Tj
            out[2] = self.DTf - self.D * T + self.J * r - c_r * dTw
            out[3] = self.e * (self.Tc - Tj) + c_j * dTw
        else:
            out[2] = self.DTf - self.D * T + self.J * r - c_r * (T - self.Tc)
            out[3] = 0.0
        return out


def classic_rhs(x, Tc_K, p: CSTRParams = CLASSIC):
    """Classic two-state model: x = (Ca mol/L, T K), coolant temperature Tc K. Returns (dCa, dT) per minute."""
    Ca, T = x
    D = p.dilution_per_min
    r = rate_constant(T, p) * Ca
    return np.array([
        D * (p.Caf_mol_per_L - Ca) - r,
        D * (p.Tf_K - T) + p.adiabatic_rise_K_L_per_mol * r - p.cooling_per_min * (T - Tc_K),
    ])


def classic_jacobian(x, Tc_K, p: CSTRParams = CLASSIC):
    """Jacobian d(dCa, dT)/d(Ca, T) of the classic model, (2, 2), 1/min."""
    Ca, T = x
    D = p.dilution_per_min
    k = rate_constant(T, p)
    dk_dT = k * p.E_over_R_K / T**2
    J = p.adiabatic_rise_K_L_per_mol
    return np.array([
        [-D - k, -dk_dT * Ca],
        [J * k, -D + J * dk_dT * Ca - p.cooling_per_min],
    ])


def _classic_params(params: CSTRParams | None) -> CSTRParams:
    p = CLASSIC if params is None else params
    if p.jacket_dynamics:
        raise ValueError("integrate/steady_states use the classic model: pass params with jacket_dynamics=False")
    return p


def integrate(x0, Tc, dt_min: float, params: CSTRParams | None = None, rtol: float = RTOL, atol: float = ATOL,
              method: str = "Radau") -> np.ndarray:
    """Integrate the classic two-state model with a zero-order hold on the coolant temperature.

    x0: (Ca mol/L, T K). Tc: (n,) coolant temperature K held over each interval of ``dt_min`` minutes.
    Returns (n + 1, 2): (Ca, T) at t = 0, dt, ..., n dt.
    """
    p = _classic_params(params)
    Tc = np.atleast_1d(np.asarray(Tc, dtype=float))
    if Tc.ndim != 1 or not np.all(np.isfinite(Tc)):
        raise ValueError("Tc must be a 1-D array of finite temperatures in K")
    if not dt_min > 0:
        raise ValueError(f"dt_min must be positive, got {dt_min}")
    out = np.empty((len(Tc) + 1, 2))
    out[0] = x = np.asarray(x0, dtype=float)
    for i, tc in enumerate(Tc):
        sol = solve_ivp(lambda t, y: classic_rhs(y, tc, p), (0.0, dt_min), x, method=method, rtol=rtol, atol=atol,
                        jac=(lambda t, y: classic_jacobian(y, tc, p)) if method in ("Radau", "BDF", "LSODA") else None)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed on interval {i}: {sol.message}")
        out[i + 1] = x = sol.y[:, -1]
    return out


def steady_states(Tc_K: float, params: CSTRParams | None = None) -> list[tuple[float, float, bool]]:
    """All steady states of the classic model at coolant temperature Tc, sorted by temperature.

    Returns a list of (Ca mol/L, T K, stable), stability from the eigenvalues of the Jacobian. At steady state
    Ca = D Caf / (D + k(T)), which leaves one scalar energy balance in T; its roots are bracketed on a fine grid
    between the coolant temperature and the adiabatic limit and refined with Brent's method.
    """
    p = _classic_params(params)
    D = p.dilution_per_min

    def ca_of(T):
        return D * p.Caf_mol_per_L / (D + rate_constant(T, p))

    def energy(T):
        return D * (p.Tf_K - T) + p.adiabatic_rise_K_L_per_mol * rate_constant(T, p) * ca_of(T) \
            - p.cooling_per_min * (T - Tc_K)

    lo = min(Tc_K, p.Tf_K) - 1.0
    hi = max(Tc_K, p.Tf_K) + p.adiabatic_rise_K_L_per_mol * p.Caf_mol_per_L + 1.0
    grid = np.linspace(lo, hi, 20001)
    g = energy(grid)
    out = []
    for i in np.nonzero(np.sign(g[:-1]) != np.sign(g[1:]))[0]:
        T = brentq(energy, grid[i], grid[i + 1], xtol=1e-12, rtol=1e-14)
        Ca = float(ca_of(T))
        stable = bool(np.all(np.linalg.eigvals(classic_jacobian((Ca, T), Tc_K, p)).real < 0))
        out.append((Ca, float(T), stable))
    return out
