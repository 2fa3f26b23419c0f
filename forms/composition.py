"""Weak form of Step 2, the composition step (MODEL.md "The split-step scheme").

Diffuse-domain surface Cahn–Hilliard, one linear system in (c, ω_c)ⁿ⁺¹ on
Pk × Pk (k = ``mesh.degree``, 1 or 2), with ζ = ζ_φ(φⁿ⁺¹) (φⁿ⁺¹ from Step 1, or the fixed φ), ζⁿ = ζ_φ(φⁿ)::

    (ζⁿ⁺¹ cⁿ⁺¹ − ζⁿ cⁿ)/Δt + ∇·(ζⁿ cⁿ uⁿ) = (1/Pe_Γ) ∇·( ζⁿ⁺¹ m(cⁿ) ∇ω_cⁿ⁺¹ )

    ζⁿ⁺¹ ω_cⁿ⁺¹ = (1/Ca)(1/(2ε_φ)) κ' (ωⁿ⁺¹)² + Cs σ' ζⁿ⁺¹
                 + Cn η_c [ ζⁿ⁺¹ (f'(cⁿ) + f''(cⁿ)(cⁿ⁺¹ − cⁿ))/ε_c − ε_c ∇·(ζⁿ⁺¹ ∇cⁿ⁺¹) ]

No-flux boundaries (natural): the boundary terms of the integrations by parts
are dropped, including ζⁿcⁿuⁿ·n (ζ ≈ 0 on ∂Ω).

Regularization (δ = ``interface.delta_zeta``).  ζ vanishes off the membrane,
so the system degenerates there.  δ is added exactly where an operator must
stay invertible off the membrane, in the two elliptic terms, and nowhere else:

- the flux: (1/Pe_Γ) ∫ (ζⁿ⁺¹ m(cⁿ) + δ) ∇ω_c·∇q.  Regularizing ζ alone,
  (ζ + δ) m(cⁿ), is not enough: m(±1) = 0 and the paper's random initial c is
  exactly ±1, so the rows of vertices with ζ = 0 and c = ±1 would be empty;
- the line-tension gradient term: Cn η_c ε_c ∫ (ζⁿ⁺¹ + δ) ∇c·∇v.

The time derivative ζⁿ⁺¹cⁿ⁺¹ − ζⁿcⁿ, the ω_c mass ζⁿ⁺¹ω_c v and the reaction
term ζⁿ⁺¹ f''(cⁿ) c v keep the bare ζ.  Consequences:

- taking q = 1 in the first equation gives ∫ ζⁿ⁺¹ cⁿ⁺¹ = ∫ ζⁿ cⁿ exactly (up to
  the linear-solver tolerance), whatever δ: the conserved quantity is the
  unregularized ∫ζ_φ c;
- where ζ = 0 the equations reduce to δΔω_c = 0 and δΔc = 0: ω_c and c are
  harmonic extensions of their values near the membrane, so c stays within the
  range it has there (discrete maximum principle).  Regularizing the ω_c mass
  as well, (ζ + δ)ω_c, would instead give δω_c = −δ Cn η_c ε_c Δc off the
  membrane, c ~ ω_c L²/(Cn η_c ε_c): |c| ≈ 30 in the corners of a 2D test box,
  and m(c) ~ c⁴ then makes ζ m(c) spurious where ζ is small but not zero;
  regularizing the reaction term too would make the off-membrane problem a
  linearized stationary Allen–Cahn equation, indefinite where f''(cⁿ) < 0.
"""
from __future__ import annotations

import ufl

from femvesicle.forms.energy import ETA, dkappa, dsigma, fprime, fsecond, mobility, zeta

#: Quadrature of the time derivative: ζ_φ(φ) c q is a polynomial of degree 6k for
#: Pk φ, c, q (f(φ) is quartic), so degree 6k integrates it exactly and the
#: conserved discrete quantity is the exact ∫ζ_φ c.  These are the P1 values.
QUADRATURE_DEGREE_TIME = 6
#: Quadrature of every other term (P1).  UFL's estimate is 8 (ζ m(cⁿ) is of degree 8),
#: which costs twice the assembly time in 3D for no visible change of the solution.
QUADRATURE_DEGREE = 4


def quadrature_degrees(degree: int = 1) -> tuple[int, int]:
    """(time-derivative, other terms) quadrature degrees for Pk fields: (6k, 2k + 2).

    6k keeps the time derivative exact (so ∫ζ_φ c is conserved as an exact
    integral); 2k + 2 integrates every product of two Pk fields with the gradients
    of two more exactly and is (6, 4) → (12, 6) from P1 to P2."""
    return 6 * degree, 2 * degree + 2


def time_derivative(zeta_new, zeta_old, c, c_old, q, dt):
    """(ζⁿ⁺¹ cⁿ⁺¹ − ζⁿ cⁿ)/Δt · q  →  bilinear part ζⁿ⁺¹ c q/Δt, linear part ζⁿ cⁿ q/Δt."""
    return zeta_new * c * q / dt, zeta_old * c_old * q / dt


def advection(zeta_old, c_old, u, q):
    """∇·(ζⁿ cⁿ uⁿ) q integrated by parts: −ζⁿ cⁿ uⁿ·∇q (moved to the right-hand side: +ζⁿcⁿuⁿ·∇q)."""
    return zeta_old * c_old * ufl.inner(u, ufl.grad(q))


def diffusion(zeta_new, c_old, omega_c, q, Pe_Gamma, delta):
    """−(1/Pe_Γ) ∇·(ζⁿ⁺¹ m(cⁿ) ∇ω_cⁿ⁺¹) q → (1/Pe_Γ)(ζⁿ⁺¹ m(cⁿ) + δ) ∇ω_c·∇q."""
    return (zeta_new * mobility(c_old) + delta) * ufl.inner(ufl.grad(omega_c), ufl.grad(q)) / Pe_Gamma


def chemical_potential_mass(zeta_new, omega_c, v):
    """ζⁿ⁺¹ ω_cⁿ⁺¹ v (not regularized: see the module docstring)."""
    return zeta_new * omega_c * v


def line_tension(zeta_new, c, c_old, v, Cn, eps_c, delta, eta_c=ETA):
    """Cn η_c [ ζ (f'(cⁿ) + f''(cⁿ)(c − cⁿ))/ε_c v + ε_c (ζ + δ) ∇c·∇v ]
    (the divergence −ε_c ∇·(ζ∇c) integrated by parts), split into
    (bilinear in c, linear) parts."""
    a = Cn * eta_c * (zeta_new * fsecond(c_old) * c * v / eps_c
                      + eps_c * (zeta_new + delta) * ufl.inner(ufl.grad(c), ufl.grad(v)))
    L = -Cn * eta_c * zeta_new * (fprime(c_old) - fsecond(c_old) * c_old) * v / eps_c
    return a, L


def bending_coupling(omega, v, Ca, kappa_B, eps_phi):
    """(1/Ca)(1/(2ε_φ)) κ' (ωⁿ⁺¹)² v, κ' = (κ_B − 1)/2: the bending energy's c-derivative."""
    return dkappa(kappa_B) * omega**2 / (2 * eps_phi) / Ca * v


def surface_coupling(zeta_new, v, Cs, sigma_S):
    """Cs σ' ζⁿ⁺¹ v, σ' = (σ_S − 1)/2: the surface energy's c-derivative."""
    return Cs * dsigma(sigma_S) * zeta_new * v


def composition_forms(W, c_old, phi_new, phi_old, omega, u, p, eps_phi, eps_c, dt, delta,
                      degree: int = 1):
    """(a, L) of Step 2 on the mixed space W = Pk × Pk (c, ω_c), k = degree.

    c_old = cⁿ, phi_new = φⁿ⁺¹, phi_old = φⁿ, omega = ωⁿ⁺¹, u = uⁿ;
    p: PhysicsConfig (Pe_Gamma, Cn, Ca, Cs, kappa_B, sigma_S); dt, delta:
    fem.Constant (or numbers); degree: k, which sets the quadrature
    (``quadrature_degrees``).  Rows: first the c-equation (test q), then the
    ω_c-equation (test v), written as a(·) = L(·)::

        ∫ ζⁿ⁺¹ c q/Δt + (1/Pe_Γ)(ζⁿ⁺¹m(cⁿ)+δ)∇ω_c·∇q
            = ∫ ζⁿ cⁿ q/Δt + ζⁿ cⁿ uⁿ·∇q
        ∫ ζⁿ⁺¹ ω_c v − Cn η_c [ζⁿ⁺¹ f''(cⁿ) c v/ε_c + ε_c (ζⁿ⁺¹+δ)∇c·∇v]
            = ∫ [κ'(ωⁿ⁺¹)²/(2ε_φ Ca) + Cs σ' ζⁿ⁺¹] v
              + Cn η_c ζⁿ⁺¹ (f'(cⁿ) − f''(cⁿ)cⁿ) v/ε_c
    """
    c, omega_c = ufl.TrialFunctions(W)
    q, v = ufl.TestFunctions(W)
    z1 = zeta(phi_new, eps_phi)
    z0 = zeta(phi_old, eps_phi)
    q_t, q_other = quadrature_degrees(degree)
    dx = ufl.dx(domain=W.mesh, metadata={"quadrature_degree": q_other})
    dx_t = ufl.dx(domain=W.mesh, metadata={"quadrature_degree": q_t})

    a_t, L_t = time_derivative(z1, z0, c, c_old, q, dt)
    a_lt, L_lt = line_tension(z1, c, c_old, v, p.Cn, eps_c, delta)
    a = a_t * dx_t + (diffusion(z1, c_old, omega_c, q, p.Pe_Gamma, delta)
                      + chemical_potential_mass(z1, omega_c, v) - a_lt) * dx
    L = L_t * dx_t + (advection(z0, c_old, u, q)
                      + bending_coupling(omega, v, p.Ca, p.kappa_B, eps_phi)
                      + surface_coupling(z1, v, p.Cs, p.sigma_S) - L_lt) * dx
    return a, L


__all__ = ["composition_forms", "quadrature_degrees", "time_derivative", "advection", "diffusion", "chemical_potential_mass",
           "line_tension", "bending_coupling", "surface_coupling"]
