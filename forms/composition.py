"""Weak form of Step 2, the composition step (MODEL.md "The split-step scheme").

Diffuse-domain surface Cahn–Hilliard, one linear system in (c, ω_c)ⁿ⁺¹ on
Pk × Pk (k = ``mesh.degree``, 1 or 2), with ζ = ζ_φ(φⁿ⁺¹) (φⁿ⁺¹ from Step 1, or the fixed φ), ζⁿ = ζ_φ(φⁿ)::

    (ζⁿ⁺¹ cⁿ⁺¹ − ζⁿ cⁿ)/Δt + ∇·(ζⁿ cⁿ uⁿ) = (1/Pe_Γ) ∇·( ζⁿ⁺¹ m(cⁿ) ∇ω_cⁿ⁺¹ )

    ζⁿ⁺¹ ω_cⁿ⁺¹ = (1/Ca)(1/(2ε_φ)) κ' (ωⁿ⁺¹)² w(ζⁿ⁺¹) + Cs σ' ζⁿ⁺¹
                 + Cn η_c [ ζⁿ⁺¹ (f'(cⁿ) + f''(cⁿ)(cⁿ⁺¹ − cⁿ))/ε_c − ε_c ∇·(ζⁿ⁺¹ ∇cⁿ⁺¹) ]

The first line is ∂/∂c of e_κσ = κ(c)ω²/(2ε_φ Ca) + Cs σ(c) ζ
(``energy.coupling_density``) at cⁿ, explicit, as the paper has it, its bending part
weighted by w(ζ) = ζ/(ζ + ζ_cut) (``energy.membrane_weight``: 1 on the membrane, 0 off
it, where an unweighted κ'ω² drove c to O(100) through the δ-regularized rows); the f-terms are
the Taylor linearization of f'(c) about cⁿ. Both derivatives are taken by UFL from
the laws (``energy.d``), so an edited κ(c) or σ(c) needs no edit here. Explicit is
also the stable choice for a concave law: a quadratic κ with κ'' < 0 taken
implicitly made the off-membrane rows indefinite (c reached 290 in the first step).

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
- where ζ = 0 the equations reduce to δΔω_c = 0 and δΔc = 0 (the bending source
  is weighted by w(ζ) = 0 there): ω_c and c are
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

from femvesicle.forms import energy as E
from femvesicle.forms.energy import ETA, mobility, zeta


def quadrature_degrees(degree: int = 1) -> tuple[int, int]:
    """(time-derivative, other terms) quadrature degrees for Pk fields: (6k, 2k + 2).

    6k integrates ζ_φ(φ) c q exactly (f(φ) is quartic), so the conserved discrete
    quantity is the exact ∫ζ_φ c; 2k + 2 integrates every product of two Pk fields
    with the gradients of two more exactly ((6, 4) for P1: UFL's estimate, 8, costs
    twice the assembly time in 3D for no visible change)."""
    return 6 * degree, 2 * degree + 2


#: P1 quadrature degrees (time derivative, other terms)
QUADRATURE_DEGREE_TIME, QUADRATURE_DEGREE = quadrature_degrees(1)


#: the slope S of f'(c) ≈ f'(cⁿ) + S (c − cⁿ) with c_well = "stabilized": max f'' / 2 on [−1, 1]
#: (f'' = 3c² − 1 ≤ 2), the constant of the linearly stabilized scheme for a double well
WELL_STABILIZATION = 1.0


def chemical_potential(c, c_old, omega, z, v, phys, eps_phi, eps_c, delta, eta_c=ETA, c_well: str = "taylor"):
    """The ω_c row's c-terms, (bilinear in c, linear) parts of ∫ ζ ω_c v:

        ∫ e_κσ'(cⁿ) v + Cn η_c ∫ [ z (f'(cⁿ) + s (c − cⁿ)) v/ε_c + ε_c (ζ + δ) ∇c·∇v ]

    with f the composition's well ``energy.f_c`` (the double well, or the log well with
    physics.c_potential = "log"), s = f''(cⁿ) (``c_well = "taylor"``, the paper's Step 2) or s = WELL_STABILIZATION
    (``"stabilized"``: the slope is never negative, so the c system stays positive definite
    where cⁿ is in the spinodal range |cⁿ| < 1/√3; docs/composition.md), or, with
    ``"implicit"``, f'(c) itself at the unknown c (nonlinear: the coupled Newton step only;
    the log well needs it, since a slope from cⁿ does not see its singularity).
    e_κσ = ``energy.coupling_density`` at ζ = z, ω = ωⁿ⁺¹ (module docstring), its bending
    part κ'(cⁿ) ω²/(2ε_φ Ca) times ``energy.membrane_weight(z)``."""
    if c_well not in ("taylor", "stabilized", "implicit"):
        raise ValueError(f"chemical_potential: c_well = {c_well!r} is not 'taylor', 'stabilized' or 'implicit'")
    if c_well == "implicit" and isinstance(c, ufl.Argument):
        raise ValueError("chemical_potential: c_well = 'implicit' makes the ω_c row nonlinear in c; it needs "
                         "the coupled Newton step (solver.coupling = 'implicit'), not a trial function")
    # the bending part weighted by membrane_weight(ζ) (its docstring: why), the surface part ∝ ζ already
    e1 = (E.d(lambda s: E.bending_density(omega, s, phys, eps_phi), c_old) * E.membrane_weight(z)
          + E.d(lambda s: E.coupling_density(s, omega, z, phys, eps_phi) - E.bending_density(omega, s, phys, eps_phi),
                c_old))
    if c_well == "stabilized" and getattr(phys, "c_potential", "quartic") != "quartic":
        raise ValueError("chemical_potential: c_well = 'stabilized' is written for the double well "
                         "(physics.c_potential = 'quartic'); the log well has no bounded f''")
    well = phys.Cn * eta_c * z / eps_c
    fc = lambda s: E.f_c(s, phys)  # noqa: E731 - the composition's well (f or f_log)
    grad_term = phys.Cn * eta_c * eps_c * (z + delta) * ufl.inner(ufl.grad(c), ufl.grad(v))
    if c_well == "implicit":  # f'(c) at the iterate: Newton's Jacobian carries f''(c)
        return well * E.d(fc, c) * v + grad_term, e1 * v
    slope = E.d(fc, c_old, order=2) if c_well == "taylor" else WELL_STABILIZATION
    a = well * slope * c * v + grad_term
    return a, (e1 + well * (E.d(fc, c_old) - slope * c_old)) * v


def composition_forms(W, c_old, phi_new, phi_old, omega, u, phys, eps_phi, eps_c, dt, delta,
                      degree: int = 1, c_well: str = "taylor"):
    """(a, L) of Step 2 on the mixed space W = Pk × Pk (c, ω_c), k = degree.

    c_old = cⁿ, phi_new = φⁿ⁺¹, phi_old = φⁿ, omega = ωⁿ⁺¹, u = uⁿ;
    phys: PhysicsConfig (Pe_Gamma, Cn, Ca, Cs, kappa_B, sigma_S); dt, delta:
    fem.Constant (or numbers); degree: k, which sets the quadrature
    (``quadrature_degrees``); c_well: the linearization of f'(c) (``chemical_potential``). Rows: first the c-equation (test q), then the
    ω_c-equation (test v), written as a(·) = L(·)::

        ∫ ζⁿ⁺¹ c q/Δt + (1/Pe_Γ)(ζⁿ⁺¹m(cⁿ)+δ)∇ω_c·∇q  = ∫ ζⁿ cⁿ q/Δt + ζⁿ cⁿ uⁿ·∇q
        ∫ ζⁿ⁺¹ ω_c v − Cn η_c [ζⁿ⁺¹ f''(cⁿ) c v/ε_c + ε_c (ζⁿ⁺¹+δ)∇c·∇v]
            = ∫ e_κσ'(cⁿ) v + Cn η_c ζⁿ⁺¹ (f'(cⁿ) − f''(cⁿ)cⁿ) v/ε_c

    (the advection ∇·(ζⁿcⁿuⁿ) integrated by parts; ζ ≈ 0 on ∂Ω).
    """
    c, omega_c = ufl.TrialFunctions(W)
    q, v = ufl.TestFunctions(W)
    z1, z0 = zeta(phi_new, eps_phi), zeta(phi_old, eps_phi)
    q_t, q_other = quadrature_degrees(degree)
    dx = ufl.dx(domain=W.mesh, metadata={"quadrature_degree": q_other})
    dx_t = ufl.dx(domain=W.mesh, metadata={"quadrature_degree": q_t})
    grad, inner = ufl.grad, ufl.inner

    a_mu, L_mu = chemical_potential(c, c_old, omega, z1, v, phys, eps_phi, eps_c, delta, c_well=c_well)
    a = z1 * c * q / dt * dx_t + ((z1 * mobility(c_old) + delta) * inner(grad(omega_c), grad(q)) / phys.Pe_Gamma
                                  + z1 * omega_c * v - a_mu) * dx
    L = z0 * c_old * q / dt * dx_t + (z0 * c_old * inner(u, grad(q)) + L_mu) * dx
    return a, L


__all__ = ["composition_forms", "chemical_potential", "quadrature_degrees"]
