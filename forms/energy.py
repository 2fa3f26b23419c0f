"""Free energy of the multicomponent vesicle, term by term (MODEL.md "Free energy").

    F = ∫ ½|u|² + (1/Ca) ∫ κ(c) ω²/(2ε_φ) + Cs ∫ σ(c) ζ_φ + Cn ∫ ζ_c ζ_φ
        + (M_s/2)(S − S₀)²/S₀

Constitutive laws (κ(c), σ(c), μ(φ), mobilities) are defined here once; the
split-step forms and the diagnostics both import them, so a change here is seen
by the solver and by what is plotted.  Each energy function returns a UFL
integrand (to be multiplied by ``dx``), except the area penalty, which is a
function of the number S.
"""
from __future__ import annotations

import math

import ufl

#: η = 3/(2√2) normalizes ∫ζ across one equilibrium interface tanh(r/(√2ε)) to 1.
ETA = 3.0 / (2.0 * math.sqrt(2.0))


# ------------------------------------------------------------ double well
def f(s):
    """f(s) = (1 − s²)²/4."""
    return (1 - s**2) ** 2 / 4


def fprime(s):
    """f'(s) = s³ − s."""
    return s**3 - s


def fsecond(s):
    """f''(s) = 3s² − 1."""
    return 3 * s**2 - 1


# ------------------------------------------------------------ deltas
def zeta(s, eps, eta=ETA):
    """Regularized surface delta ζ(s) = η ( f(s)/ε + ε|∇s|²/2 ); ζ_φ for s = φ, ζ_c for s = c."""
    return eta * (f(s) / eps + eps * ufl.inner(ufl.grad(s), ufl.grad(s)) / 2)


# ------------------------------------------------------------ constitutive laws
def kappa(c, kappa_B):
    """Bending rigidity κ(c) = (1 + c)/2 · κ_B + (1 − c)/2 (κ_lo = 1, κ_ld = κ_B)."""
    return (1 + c) / 2 * kappa_B + (1 - c) / 2


def dkappa(kappa_B):
    """κ'(c) = (κ_B − 1)/2."""
    return (kappa_B - 1) / 2


def sigma(c, sigma_S):
    """Surface tension σ(c) = (1 + c)/2 · σ_S + (1 − c)/2."""
    return (1 + c) / 2 * sigma_S + (1 - c) / 2


def dsigma(sigma_S):
    """σ'(c) = (σ_S − 1)/2."""
    return (sigma_S - 1) / 2


def mu(phi, mu_ratio):
    """Viscosity μ(φ) = (1 + φ)/2 · μ_in/μ_out + (1 − φ)/2 (φ = +1 inside)."""
    return (1 + phi) / 2 * mu_ratio + (1 - phi) / 2


def mobility(s):
    """Degenerate mobility m(s) = (1 − s²)² (diffusivities sit in Pe, Pe_Γ)."""
    return (1 - s**2) ** 2


# ------------------------------------------------------------ curvature
def omega_rhs(phi, v, eps, eta=ETA):
    """Right-hand side of the L² projection of ω = η (f'(φ)/ε − εΔφ), integrated by parts:

        ∫ ω v = η ∫ ( f'(φ) v/ε + ε ∇φ·∇v )      (no-flux boundary)
    """
    return eta * (fprime(phi) * v / eps + eps * ufl.inner(ufl.grad(phi), ufl.grad(v)))


# ------------------------------------------------------------ energy terms
def bending_energy(omega, c, p, eps):
    """(1/Ca) κ(c) ω²/(2ε_φ): the model's bending energy density."""
    return kappa(c, p.kappa_B) * omega**2 / (2 * eps) / p.Ca


def bending_energy_sharp(omega, c, p, eps, eta=ETA):
    """Bending density in sharp-interface (Helfrich) units, κ(c) ω²/(2ε η).

    For φ = tanh(r/(√2ε)), ω ≈ −ηε H φ'(r) and ∫φ'² dr = 2√2/(3ε), so
    ∫ω²/(2ε) dr = η² (2√2/3) H²/2 = η H²/2 (η·2√2/3 = 1): dividing by η gives
    ∫κH²/2 dS, i.e. 8πκ for a sphere and πκ/R for a circle of radius R.
    """
    return kappa(c, p.kappa_B) * omega**2 / (2 * eps * eta)


def surface_energy(phi, c, p, eps):
    """Cs σ(c) ζ_φ."""
    return p.Cs * sigma(c, p.sigma_S) * zeta(phi, eps)


def line_energy(phi, c, p, eps_phi, eps_c):
    """Cn ζ_c ζ_φ."""
    return p.Cn * zeta(c, eps_c) * zeta(phi, eps_phi)


def perimeter_density(phi, c, eps_phi, eps_c):
    """ζ_φ ζ_c: its integral is the total l_o/l_d line length (2D: number of points)."""
    return zeta(phi, eps_phi) * zeta(c, eps_c)


def area_penalty(S, S0, M_s):
    """(M_s/2)(S − S₀)²/S₀ for the numbers S = ∫ζ_φ and S₀."""
    return 0.5 * M_s * (S - S0) ** 2 / S0


def kinetic_energy(u):
    """½|u|²."""
    return 0.5 * ufl.inner(u, u)
