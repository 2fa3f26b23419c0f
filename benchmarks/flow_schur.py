"""Schur-complement approximations for the flow block (u | p̂, λ̂) of the coupled Jacobian
(docs/implicit.md "The flow block's Schur complement", issue 12).

    .venv/bin/python benchmarks/flow_schur.py [--dim 2|3] [--h H] [--eps EPS] [--dt DT]
        [--cand diag|coupled|scALPHA] [--u-amg] [--eig]

Assembles the first Newton Jacobian on the shear box of benchmarks/coupled_blocks.py,
takes its flow block J_f = [[A, Bᵀ], [B, −C̃]] (B: the continuity and local-inextensibility
rows, C̃ = diag(0, ξε²∫φ²∇λ̂·∇w)) and solves J_f x = b_f with FGMRES (rtol 10⁻⁸) under a lower
Schur factorization: A by MUMPS (``--u-amg``: one BoomerAMG V-cycle), the Schur complement
S = −(B A⁻¹ Bᵀ + C̃) by an exact LU of a candidate Ŝ (assembled with the step's periodic
constraint and pins):

- ``diag``:    −[M_p/μ ⊕ (M_{ζ²}/μ + C)]        (the mass-matrix analogue for each constraint)
- ``coupled``: −[(1/μ)[[M_p, a M_ζ], [a M_ζ, a M_{ζ²}]] + C̃], a = (d − 1)/d (the isotropic
  average of |P k|²/|k|², the constant-coefficient symbol of the p̂–λ̂ cross term)
- ``scALPHA``: ``diag`` with M_{ζ²} scaled by ALPHA.

``--eig`` (small meshes): the dense S and the spectrum of Ŝ⁻¹S, the same for the p̂ part
alone and for λ̂ after p̂ is eliminated, with the share of the slowest λ̂ modes that sits in
the band |φ| < 0.9. Serial.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

from coupled_blocks import first_jacobian
from femvesicle.forms import energy as E
from femvesicle.forms.coupled import FIELDS
from femvesicle.forms.fluid import P
from femvesicle.solvers import field_index_sets


def schur_terms(W, phi, phys, eps):
    """The (p̂, λ̂) forms the candidates are built from, on the trial/test functions of W:
    M_p/μ, M_{ζ²}/μ, M_ζ-cross/μ, C = ξε²∫φ²∇λ̂·∇w and K_Γ = ε²∫ζ²P∇λ̂·∇w/μ."""
    trial, test = ufl.TrialFunctions(W), ufl.TestFunctions(W)
    p, lam = trial[FIELDS.index("p")], trial[FIELDS.index("lam")]
    q, w = test[FIELDS.index("p")], test[FIELDS.index("lam")]
    mu, z = E.mu(phi, phys.mu_ratio), E.zeta(phi, eps)
    return {"Mp": p * q / mu, "Ml": z**2 * lam * w / mu, "X": z * (p * w + lam * q) / mu,
            "C": phys.xi * eps**2 * phi**2 * ufl.inner(ufl.grad(lam), ufl.grad(w)),
            "K": eps**2 * z**2 * ufl.inner(P(phi) * ufl.grad(lam), ufl.grad(w)) / mu,
            "L": eps**2 * phi**2 * ufl.inner(ufl.grad(lam), ufl.grad(w)) / mu}


def candidate(name, terms, dim):
    """The form −Ŝ (positive) of a candidate."""
    Mp, Ml, C = terms["Mp"], terms["Ml"], terms["C"]
    if name == "diag":
        return Mp + Ml + C
    if name == "coupled":
        a = (dim - 1) / dim
        return Mp + a * Ml + a * terms["X"] + C
    if name.startswith("lap"):  # a bulk Laplacian off the membrane: its Dirichlet-to-Neumann map is ~ε|k|
        return Mp + Ml + C + float(name[3:]) * terms["L"]
    if name.startswith("sc"):
        return Mp + float(name[2:]) * Ml + C
    raise SystemExit(f"unknown candidate {name!r}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dim", type=int, default=2)
    ap.add_argument("--h", type=float, default=0.1)
    ap.add_argument("--eps", type=float, default=0.1)
    ap.add_argument("--dt", type=float, default=0.02)
    ap.add_argument("--cand", default="diag")
    ap.add_argument("--u-amg", action="store_true")
    ap.add_argument("--eig", action="store_true")
    a = ap.parse_args()
    comm = MPI.COMM_WORLD
    if comm.size > 1:
        sys.exit("serial only")
    cfg, step = first_jacobian(comm, a.dim, a.h, a.eps, a.dt)
    s, st = step.system, step.state
    iss = field_index_sets(step.W)

    def idx(names):
        return np.sort(np.concatenate([iss[FIELDS.index(n)].getIndices() for n in names]))

    def IS(i):
        return PETSc.IS().createGeneral(np.asarray(i).astype(PETSc.IntType), comm=comm)

    flow = idx(("u", "p", "lam"))
    fl = IS(flow)
    Jf = s.A.createSubMatrix(fl, fl)
    bf = s.b.getSubVector(fl).copy()
    iu, ipl = IS(np.searchsorted(flow, idx(("u",)))), IS(np.searchsorted(flow, idx(("p", "lam"))))
    terms = schur_terms(step.W, st.phi, cfg.physics, cfg.interface.eps_phi)
    Shat = step.space.matrix(fem.form(-candidate(a.cand, terms, a.dim) * ufl.dx), s.bcs)
    Shat = Shat.createSubMatrix(fl, fl).createSubMatrix(ipl, ipl)
    print(f"{a.dim}D h = {a.h}, eps = {a.eps}, dt = {a.dt}, candidate {a.cand}: flow block {Jf.getSize()[0]} dofs, "
          f"(p, lam) {Shat.getSize()[0]}")

    ksp = PETSc.KSP().create(comm)
    ksp.setOperators(Jf)
    ksp.setType("fgmres")
    ksp.setTolerances(rtol=1e-8, atol=1e-20, max_it=400)
    ksp.setGMRESRestart(400)
    pc = ksp.getPC()
    pc.setType("fieldsplit")
    pc.setFieldSplitIS(("u", iu), ("plam", ipl))
    pc.setFieldSplitType(PETSc.PC.CompositeType.SCHUR)
    pc.setFieldSplitSchurFactType(PETSc.PC.SchurFactType.LOWER)
    pc.setFieldSplitSchurPreType(PETSc.PC.SchurPreType.USER, Shat)
    pc.setUp()
    ku, ks = pc.getFieldSplitSubKSP()
    for sub, amg in ((ku, a.u_amg), (ks, False)):
        sub.setType("preonly")
        if amg:
            sub.getPC().setType("hypre")
        else:
            sub.getPC().setType("lu")
            sub.getPC().setFactorSolverType("mumps")
    x = bf.duplicate()
    t0 = time.perf_counter()
    ksp.solve(bf, x)
    print(f"  FGMRES: reason {ksp.getConvergedReason()}, {ksp.getIterationNumber()} iterations, "
          f"{time.perf_counter() - t0:.1f} s (A: {'BoomerAMG' if a.u_amg else 'LU'})")
    if a.eig:
        spectrum(Jf, iu, ipl, Shat, idx, step, fl, terms)


def spectrum(Jf, iu, ipl, Shat, idx, step, fl, terms) -> None:
    """Dense S = J_plam − B A⁻¹ Bᵀ and the spectra of Ŝ⁻¹S (all, p̂ part, λ̂ after p̂), and for
    λ̂ after p̂ the dense half-order candidate C + θ M^{1/2} f(M^{-1/2} K_Γ M^{-1/2}) M^{1/2}
    (``half_order``)."""
    import scipy.linalg as sla
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    def csr(M):
        ai, aj, av = M.getValuesCSR()
        return sp.csr_matrix((av, aj, ai), shape=M.getSize())

    def show(label, ev):
        ev = np.sort(ev.real)
        print(f"  {label}: eigenvalues of Shat^-1 S in [{ev[0]:.3g}, {ev[-1]:.3g}] (condition {ev[-1] / ev[0]:.3g}); "
              f"percentiles 1, 5, 50, 95, 99: " + ", ".join(f"{v:.3g}" for v in np.percentile(ev, [1, 5, 50, 95, 99])))

    A, Bt, B = (csr(Jf.createSubMatrix(r, c)) for r, c in ((iu, iu), (iu, ipl), (ipl, iu)))
    S = csr(Jf.createSubMatrix(ipl, ipl)).toarray() - B @ spla.splu(A.tocsc()).solve(Bt.toarray())
    Sh = csr(Shat).toarray()
    pl = idx(("p", "lam"))
    ip, il = np.searchsorted(pl, idx(("p",))), np.searchsorted(pl, idx(("lam",)))
    show("(p, lam)", sla.eigvals(S, Sh))
    Spp = S[np.ix_(ip, ip)]
    show("p alone", sla.eigvals(Spp, Sh[np.ix_(ip, ip)]))
    Sl = S[np.ix_(il, il)] - S[np.ix_(il, ip)] @ np.linalg.solve(Spp, S[np.ix_(ip, il)])
    Shl = Sh[np.ix_(il, il)]
    w, V = sla.eig(Sl, Shl)
    show("lam after p", w)

    def asm(form):  # on the λ̂ dofs, with the step's periodic constraint and pins
        M = step.space.matrix(fem.form(form * ufl.dx), step.system.bcs).createSubMatrix(fl, fl)
        return csr(M.createSubMatrix(ipl, ipl)).toarray()[np.ix_(il, il)]

    C, M, K = asm(terms["C"]), asm(terms["Ml"]), asm(terms["K"])
    pinned = [i for i in range(Shl.shape[0]) if np.count_nonzero(Shl[i]) == 1]
    for c, theta in ((1.0, 0.3), (4.0, 0.3), (4.0, 1.0)):
        H = -(C + theta * half_order(M, K, c))
        for i in pinned:
            H[i, :], H[:, i], H[i, i] = 0.0, 0.0, Shl[i, i]
        show(f"lam after p, half-order candidate (c = {c:g}, theta = {theta:g})", sla.eigvals(Sl, H))

    # the same operator through its inverse: (θG)⁻¹ = θ⁻¹[M⁻¹ + c^{-1/2} K^{-1/2}] on the band
    # (1/f(x) = 1 + (cx)^{-1/2}), a sum that sparse solves can apply; C⁻¹-like off it
    for c, theta, shift in INVERSE_FORMS:
        Pinv = -inverse_half_order(M, K, C, c, theta, shift, pinned)
        show(f"lam after p, inverse form (c = {c:g}, theta = {theta:g}, C in the band solve x {shift:g})",
             np.linalg.eigvals(Pinv @ Sl))

    W = step.W
    V5, m5 = W.sub(FIELDS.index("lam")).collapse()
    f5 = fem.Function(V5)
    f5.interpolate(step.state.phi)
    where = {int(g): i for i, g in enumerate(m5)}
    band = np.abs(np.array([f5.x.array[where[int(pl[i])]] for i in il])) < 0.9
    print(f"  lam dofs in the band |phi| < 0.9: {band.sum()} of {band.size}; the slowest lam modes:")
    for k in np.argsort(w.real)[:6]:
        e = np.abs(V[:, k].real) ** 2
        e /= e.sum()
        print(f"    eigenvalue {w[k].real:.4f}: share in the band {e[band].sum():.2f}")


def half_order(M, K, c):
    """G = M V f(x) Vᵀ M on the band dofs (K v = x M v, Vᵀ M V = I), f(x) = √(cx)/(1 + √(cx)):
    ~ √c·ε|k| M for a tension wave of wavenumber k ≪ 1/ε along the membrane, ~ M for k ≫ 1/ε
    (dense; an analysis tool, not a preconditioner)."""
    import scipy.linalg as sla
    band = np.nonzero(np.diag(M) > 1e-6 * np.diag(M).max())[0]
    Mb, Kb = M[np.ix_(band, band)], K[np.ix_(band, band)]
    x, V = sla.eigh(Kb, Mb)
    r = np.sqrt(c * np.maximum(x, 0.0))
    MV = Mb @ V
    G = np.zeros_like(M)
    G[np.ix_(band, band)] = MV @ np.diag(r / (1 + r)) @ MV.T
    return G


#: (c, θ, shift) of the inverse-form candidates printed by --eig (c = inf: (θM + C)⁻¹ alone)
INVERSE_FORMS = ((4.0, 0.3, 0.0), (4.0, 0.3, 1.0), (16.0, 0.3, 1.0), (64.0, 0.3, 1.0), (256.0, 0.3, 1.0),
                 (np.inf, 0.3, 1.0), (np.inf, 1.0, 1.0), (64.0, 1.0, 1.0))


def inverse_half_order(M, K, C, c, theta, shift, pinned):
    """P⁻¹ = (θM + C)⁻¹ + (c^{-1/2}/θ) F, F = V x^{-1/2} Vᵀ on the band dofs from
    (K + shift·C/θ) v = x M v (Vᵀ M V = I): on band modes with C ≪ θM this is (θ M f(M⁻¹K))⁻¹
    with f(x) = √(cx)/(1 + √(cx)), since 1/f = 1 + (cx)^{-1/2}. Dense, the exact x^{-1/2}:
    a rational approximation replaces it by Σ_j w_j (K + shift·C/θ + t_j M)⁻¹ (sparse solves).
    Pinned dofs: identity."""
    import scipy.linalg as sla
    n = M.shape[0]
    free = np.setdiff1d(np.arange(n), pinned)
    Pinv = np.zeros_like(M)
    A0 = theta * M + C
    Pinv[np.ix_(free, free)] = np.linalg.inv(A0[np.ix_(free, free)])
    band = np.nonzero(np.diag(M) > 1e-6 * np.diag(M).max())[0]
    band = np.setdiff1d(band, pinned)
    Mb = M[np.ix_(band, band)]
    Kb = (K + shift * C / theta)[np.ix_(band, band)]
    x, V = sla.eigh(Kb, Mb)
    x = np.maximum(x, 1e-12 * x.max())
    if np.isfinite(c):
        Pinv[np.ix_(band, band)] += (c ** -0.5 / theta) * (V @ np.diag(x ** -0.5) @ V.T)
    for i in pinned:
        Pinv[i, i] = 1.0
    return Pinv


if __name__ == "__main__":
    main()
