"""Free energy of the multicomponent vesicle, term by term (MODEL.md "Free energy").

    F = Re ∫ ½|u|² + (1/Ca) ∫ κ(c) ω²/(2ε_φ) + Cs ∫ σ(c) ζ_φ + Cn ∫ ζ_c ζ_φ
        + (M_s/2)(S − S₀)²/S₀

Every constitutive law (f, the composition's well f_c: f or f_log, κ(c), σ(c), μ(φ),
m(s), the area penalty) is defined here once. Its derivatives are never written by
hand: ``d(law, x)`` differentiates the law with UFL (``ufl.variable`` + ``ufl.diff``, as dolfinx's Cahn–Hilliard demo
does), or with a complex step for plain numbers. The split steps and the
diagnostics all read these definitions, so editing a law here (for example
``kappa`` to a nonlinear bending law) changes the solver, its derivatives and what
is plotted together, and nothing else needs editing.

``terms(...)`` is the one dict of energy integrands that the diagnostics and the
energy monitor evaluate.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import ufl

#: η = 3/(2√2) normalizes ∫ζ across one equilibrium interface tanh(r/(√2ε)) to 1.
ETA = 3.0 / (2.0 * math.sqrt(2.0))


# ------------------------------------------------------------ the laws
def f(s):
    """Double well f(s) = (1 − s²)²/4."""
    return (1 - s**2) ** 2 / 4


# ------------------------------------------------------------ the composition's well
#: The logarithmic well's argument x = c* c is continued beyond |x| = 1 − LOG_CUT by its
#: second-order Taylor polynomial there (C², defined for every c): a Newton iterate may step
#: past the singularity. Its curvature there, A c*² θ/(2 LOG_CUT) ≈ 3·10³ (θ = 0.5), holds c
#: within ~1 % of the bound 1/c* against the drives met (f' ~ 20-50 at Ca = 0.035-0.1). With
#: 10⁻⁶ (3·10⁵) Newton did not converge in the first step of the 2D V3 analogue even at Ca = 1.
LOG_CUT = 1e-4


def _entropy(x):  # (1 + x) ln(1 + x) + (1 − x) ln(1 − x) for |x| < 1
    if isinstance(x, ufl.core.expr.Expr):
        return (1 + x) * ufl.ln(1 + x) + (1 - x) * ufl.ln(1 - x)
    return (1 + x) * np.log(1 + x) + (1 - x) * np.log(1 - x)


@functools.lru_cache(maxsize=None)
def log_well_constants(theta: float) -> tuple[float, float, float]:
    """(c*, A, g*) of ``f_log`` for the temperature ratio θ = θ/θ_c in (0, 1).

    c* solves θ artanh(c*) = c* (the minima of θ/2 h(x) − x²/2); A is set by
    ∫₋₁¹ √(2 f_log) dc = 2√2/3, the double well's value, so that η = 3/(2√2) still makes
    ∫ζ_c = 1 across an equilibrium l_o/l_d interface and Cn keeps its meaning (the line
    tension); g* = θ/2 h(c*) − c*²/2 puts the minima at f = 0."""
    if not 0.0 < theta < 1.0:
        raise ValueError(f"log_well_constants: theta = {theta} must be in (0, 1)")
    lo, hi = 1e-12, 1.0 - 1e-16  # bisection on θ artanh(c) − c: < 0 near 0, > 0 near 1
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if theta * math.atanh(mid) < mid else (lo, mid)
    cs = 0.5 * (lo + hi)
    g_star = theta / 2 * _entropy(cs) - cs**2 / 2
    x, w = np.polynomial.legendre.leggauss(400)
    g = theta / 2 * _entropy(cs * x) - (cs * x) ** 2 / 2 - g_star
    integral = float(np.sum(w * np.sqrt(2 * np.maximum(g, 0.0))))
    return cs, (2 * math.sqrt(2) / 3 / integral) ** 2, g_star


def f_log(c, theta):
    """Logarithmic (Flory–Huggins) well in c, rescaled so that its minima are c = ±1:

        f_log(c) = A [ θ/2 ((1 + x) ln(1 + x) + (1 − x) ln(1 − x)) − x²/2 − g* ],  x = c* c,

    with c*, A, g* from ``log_well_constants(θ)``. It is singular at c = ±1/c* (1.044 for
    θ = 0.5), so no drive takes c far past that bound; beyond |x| = 1 − LOG_CUT it is
    continued by its Taylor polynomial (``LOG_CUT``: within ~1 % of the bound). Chosen by
    physics.c_potential = "log" (docs/choices.md: why)."""
    cs, A, g_star = log_well_constants(float(theta))
    x = cs * c
    b = 1.0 - LOG_CUT
    if isinstance(c, ufl.core.expr.Expr):
        xb = ufl.max_value(ufl.min_value(x, b), -b)
    else:
        x = np.asarray(x)
        xb = np.where(np.real(x) > b, b, np.where(np.real(x) < -b, -b, x))
    # h(x_b) + h'(x_b)(x − x_b) + h''(x_b)(x − x_b)²/2: h itself where |x| ≤ b
    if isinstance(c, ufl.core.expr.Expr):
        h1 = ufl.ln((1 + xb) / (1 - xb))
    else:
        h1 = np.log((1 + xb) / (1 - xb))
    h = _entropy(xb) + h1 * (x - xb) + (x - xb) ** 2 / (1 - xb**2)
    out = A * (theta / 2 * h - x**2 / 2 - g_star)
    return out if isinstance(c, ufl.core.expr.Expr) or np.ndim(out) else out[()]


#: ``log_clip``: how far past the log well's singular bound 1/c* the coupled iteration lets
#: an iterate's c go (there f'_log ≈ 3·10³ at θ = 0.5). Measured on the 2D V3 analogue, 40
#: steps of 2·10⁻⁴ at Ca = 0.1 and 0.035: at h = ε the margins 0.5, 1 and 2 give the same
#: steps; at h = 2ε only 1 ran both (0.5 stalls, 2 and 4 diverge); without a clip the
#: first step diverges at Ca = 0.035 (docs/choices.md, "The log well").
LOG_CLIP_MARGIN = 1.0


def log_clip(theta: float) -> float:
    """The bound the coupled iteration clips c to with the log well: 1/c* + LOG_CLIP_MARGIN
    (femvesicle.coupled ``_clip_c``)."""
    return 1.0 / log_well_constants(float(theta))[0] + LOG_CLIP_MARGIN


def f_c(c, phys):
    """The composition's well: f(c) (the paper's double well, physics.c_potential =
    "quartic") or ``f_log(c, physics.c_log_theta)`` ("log"). ζ_c and the ω_c row read it."""
    if getattr(phys, "c_potential", "quartic") == "log":
        return f_log(c, phys.c_log_theta)
    return f(c)


#: tanh's argument in ``saturate`` is capped here (tanh(20) = 1 − 8·10⁻¹⁸): see its comment.
SATURATION_CAP = 20.0


def saturate(c, delta):
    """c on [−1, 1]; outside, ±(1 + δ tanh((|c| − 1)/δ)), which stays within 1 + δ (twice
    continuously differentiable at ±1); δ = 0: c itself.

    κ(c) and σ(c) read c through it (``kappa_of``, ``sigma_of``; physics.c_saturation = δ).
    The paper's laws are defined for the composition range [−1, 1]; extrapolated linearly
    they reach κ = 0 at c = (1 + κ_B)/(1 − κ_B) (1.67 for κ_B = 0.25), beyond which the
    bending energy is unbounded below, and at the paper's low Ca the bending drive does push c
    past 1 at the tips and in the outer profile (docs/implicit.md, "Bending heterogeneity at
    low Ca")."""
    if not delta:
        return c
    if isinstance(c, ufl.core.expr.Expr):
        # tanh's argument capped at SATURATION_CAP: UFL differentiates tanh as
        # 2cosh(y)/(cosh(2y) + 1), inf/inf = NaN once cosh overflows (c ≳ 1 + 355δ, which a
        # diverging Newton iterate reaches in the tails)
        up = ufl.min_value((c - 1) / delta, SATURATION_CAP)
        down = ufl.max_value((c + 1) / delta, -SATURATION_CAP)
        return ufl.conditional(ufl.gt(c, 1), 1 + delta * ufl.tanh(up),
                               ufl.conditional(ufl.lt(c, -1), -1 + delta * ufl.tanh(down), c))
    c = np.asarray(c)
    r = np.real(c)
    out = np.where(r > 1, 1 + delta * np.tanh((c - 1) / delta),
                   np.where(r < -1, -1 + delta * np.tanh((c + 1) / delta), c))
    return out if out.ndim else out[()]  # a number for a number


def kappa(c, kappa_B):
    """Bending rigidity κ(c) = (1 + c)/2 · κ_B + (1 − c)/2 (κ_lo = 1, κ_ld = κ_B)."""
    return (1 + c) / 2 * kappa_B + (1 - c) / 2


def sigma(c, sigma_S):
    """Surface tension σ(c) = (1 + c)/2 · σ_S + (1 − c)/2."""
    return (1 + c) / 2 * sigma_S + (1 - c) / 2


def kappa_of(c, phys):
    """κ as the energy reads it: kappa(saturate(c, physics.c_saturation), κ_B)."""
    return kappa(saturate(c, phys.c_saturation), phys.kappa_B)


def sigma_of(c, phys):
    """σ as the energy reads it: sigma(saturate(c, physics.c_saturation), σ_S)."""
    return sigma(saturate(c, phys.c_saturation), phys.sigma_S)


def mu(phi, mu_ratio):
    """Viscosity μ(φ) = (1 + φ)/2 · μ_in/μ_out + (1 − φ)/2 (φ = +1 inside)."""
    return (1 + phi) / 2 * mu_ratio + (1 - phi) / 2


def mobility(s):
    """Degenerate mobility m(s) = (1 − s²)² (diffusivities sit in Pe, Pe_Γ)."""
    return (1 - s**2) ** 2


def area_penalty(S, S0, M_s):
    """(M_s/2)(S − S₀)²/S₀ for the numbers S = ∫ζ_φ and S₀."""
    return 0.5 * M_s * (S - S0) ** 2 / S0


# ------------------------------------------------------------ derivatives of the laws
def d(law, x, *args, order: int = 1):
    """The ``order``-th derivative of ``law(x, *args)`` with respect to x.

    UFL expressions: ``ufl.diff`` at a ``ufl.variable``. Numbers and numpy arrays: a
    complex step, Im law(x + ih)/h, exact to round-off for the analytic laws here
    (first order only)."""
    if isinstance(x, ufl.core.expr.Expr):
        v = ufl.variable(x)
        out = law(v, *args)
        for _ in range(order):
            out = ufl.diff(out, v)
        return out
    if order != 1:
        raise ValueError("numeric derivatives of order > 1 are not needed")
    h = 1e-30
    return (law(x + 1j * h, *args)).imag / h


def fprime(s):  # f'(s) = s³ − s for the double well
    return d(f, s)


def fsecond(s):  # f''(s) = 3s² − 1
    return d(f, s, order=2)


def area_tension(S, S0, M_s):  # τ = d/dS of the area penalty: M_s (S − S₀)/S₀
    return d(area_penalty, S, S0, M_s)


# ------------------------------------------------------------ deltas and curvature
def zeta(s, eps, eta=ETA, well=f):
    """Regularized surface delta ζ(s) = η ( f(s)/ε + ε|∇s|²/2 ); ζ_φ for s = φ, ζ_c for s = c
    (``zeta_c``: with the composition's well)."""
    return eta * (well(s) / eps + eps * ufl.inner(ufl.grad(s), ufl.grad(s)) / 2)


def zeta_c(c, eps_c, phys, eta=ETA):
    """ζ_c = η ( f_c(c)/ε_c + ε_c|∇c|²/2 ), f_c the composition's well (``f_c``)."""
    return zeta(c, eps_c, eta, well=lambda s: f_c(s, phys))


def omega_rhs(phi, v, eps, eta=ETA):
    """Right-hand side of the L² projection of ω = η (f'(φ)/ε − εΔφ), integrated by parts:

        ∫ ω v = η ∫ ( f'(φ) v/ε + ε ∇φ·∇v )      (no-flux boundary)

    It is also the first variation of S = ∫ζ_φ in the direction v (δS/δφ = ω)."""
    return eta * (fprime(phi) * v / eps + eps * ufl.inner(ufl.grad(phi), ufl.grad(v)))


def omega_variation(phi, X, r, eps, eta=ETA):
    """The derivative of ``omega_rhs(φ, X)`` with respect to φ in the direction r,

        η ( f''(φ) r X/ε + ε ∇r·∇X )

    (ω_rhs is linear in ∇φ, and f'' is ``d(f)`` twice). With X = ∂e_bend/∂ω it is
    the bending part of δF/δφ tested with r (the chain rule through ω(φ)); its
    strong form is η[f''(φ)X/ε − εΔX]."""
    return eta * (fsecond(phi) * r * X / eps + eps * ufl.inner(ufl.grad(r), ufl.grad(X)))


# ------------------------------------------------------------ energy densities
def bending_density(omega, c, phys, eps):
    """e_bend = κ(c) ω²/(2ε_φ Ca): the model's bending energy density."""
    return kappa_of(c, phys) * omega**2 / (2 * eps) / phys.Ca


def bending_sharp_density(omega, c, phys, eps, eta=ETA):
    """Bending density in sharp-interface (Helfrich) units, κ(c) ω²/(2ε η).

    For φ = tanh(r/(√2ε)), ω ≈ −ηε H φ'(r) and ∫φ'² dr = 2√2/(3ε), so
    ∫ω²/(2ε) dr = η² (2√2/3) H²/2 = η H²/2 (η·2√2/3 = 1): dividing by η gives
    ∫κH²/2 dS, i.e. 8πκ for a sphere and πκ/R for a circle of radius R.
    """
    return kappa_of(c, phys) * omega**2 / (2 * eps * eta)


def tension_density(c, phys, eps_c):
    """Cs σ(c) + Cn ζ_c(c): the surface and line energies per unit ζ_φ (their ∂/∂ζ_φ)."""
    return phys.Cs * sigma_of(c, phys) + phys.Cn * zeta_c(c, eps_c, phys)


#: ζ_φ at which membrane_weight is 1/2: where ζ_φ is below it the bending energy's c-derivative
#: is switched off (forms.composition.chemical_potential). ζ_φ peaks at η/(2ε) ≈ 5 (ε = 0.1) on
#: the membrane, where the weight is 0.998; w = 1/2 at |φ| ≈ 0.98 (ε = 0.1). It changes the
#: c-derivative of the bending energy by 0.7-0.9 % at ε = 0.1 (tests/test_laws.py). 10⁻⁴ (0.03 %)
#: left c at 5-9 in the tails |φ| > 0.99 and a 2D V3 run at Ca = 1 failed at t = 0.35; 10⁻²
#: keeps them within 1.35 and the run goes on (docs/implicit.md). Editable here.
ZETA_CUTOFF = 1e-2


def membrane_weight(z, cutoff=None):
    """w = ζ/(ζ + ζ_cut): 1 on the membrane, 0 where ζ_φ = 0. It weights the bending source
    κ'(c) ω²/(2ε_φ Ca) of the ω_c row. Why: off the membrane the ω_c row reduces to
    −Cn η_c ε_c δ Δc = κ' ω²/(2ε_φ Ca); ζ_φ vanishes there but a discrete ω does not
    quite, so c ~ κ' ω² /(Ca Cn ε_c δ) (measured: c from −34 to 98 in the second Newton
    iterate of a κ_B = 0.95, Ca = 0.035 step, with b̃ = −ω_c c + … at 10⁶), and the
    coupled Newton iteration diverged at any Δt (docs/implicit.md, "Bending heterogeneity
    at low Ca")."""
    return z / (z + (ZETA_CUTOFF if cutoff is None else cutoff))


def coupling_density(c, omega, z, phys, eps_phi):
    """κ(c) ω²/(2ε_φ Ca) + Cs σ(c) z: how the membrane energies depend on c at fixed
    φ (ζ_φ = z) and ω; its c-derivative is the bending and surface part of ζ ω_c."""
    return (kappa_of(c, phys) * omega**2 / (2 * eps_phi) / phys.Ca
            + phys.Cs * sigma_of(c, phys) * z)


def surface_density(phi, c, phys, eps_phi):
    """Cs σ(c) ζ_φ."""
    return phys.Cs * sigma_of(c, phys) * zeta(phi, eps_phi)


def line_density(phi, c, phys, eps_phi, eps_c):
    """Cn ζ_c ζ_φ."""
    return phys.Cn * zeta_c(c, eps_c, phys) * zeta(phi, eps_phi)


def kinetic_density(u, phys):
    """Re ½|u|² (the kinetic term carries the momentum equation's Re scaling)."""
    return phys.Re * 0.5 * ufl.inner(u, u)


def terms(phi, omega, c, u, phys, eps_phi, eps_c) -> dict:
    """The free energy's integrands (multiply by dx), by name: bending, bending_sharp
    (Helfrich units, not part of F), surface, line, kinetic (None without u), and S
    (the membrane area ∫ζ_φ, which enters F through ``area_penalty``)."""
    out = {
        "bending": bending_density(omega, c, phys, eps_phi),
        "bending_sharp": bending_sharp_density(omega, c, phys, eps_phi),
        "surface": surface_density(phi, c, phys, eps_phi),
        "line": line_density(phi, c, phys, eps_phi, eps_c),
        "S": zeta(phi, eps_phi),
    }
    if u is not None:
        out["kinetic"] = kinetic_density(u, phys)
    return out


def perimeter_density(phi, c, eps_phi, eps_c, phys=None):
    """ζ_φ ζ_c: its integral is the total l_o/l_d line length (2D: number of points); ζ_c with
    the well of ``phys`` (None: the double well)."""
    return zeta(phi, eps_phi) * (zeta(c, eps_c) if phys is None else zeta_c(c, eps_c, phys))
