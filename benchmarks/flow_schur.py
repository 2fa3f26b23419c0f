"""Schur-complement approximations for the flow block (u | p̂, λ̂) of the coupled Jacobian
(docs/implicit.md "The flow block's Schur complement", issue 12).

    .venv/bin/python benchmarks/flow_schur.py [--dim 2|3] [--h H] [--eps EPS] [--dt DT]
        [--cand diag|coupled|scALPHA|lapB] [--u-amg] [--eig]
        [--pencil C,THETA,ALPHA [--poles K] [--sub lu|amg] [--lower]]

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
- ``lapB``:     ``diag`` plus B ε²∫φ²∇λ̂·∇w/μ (a bulk Laplacian off the membrane).

``--pencil C,THETA,ALPHA`` replaces the λ̂ block by the one-pencil half-order inverse of
:class:`PencilSchur` (sparse solves, ``--poles K`` the quadrature step, ``--sub lu|amg``);
``--lower`` makes the (p̂, λ̂) preconditioner block lower triangular with the exact coupling
S_λp (one more A solve per application).

``--eig`` (small meshes): the dense S and the spectrum of Ŝ⁻¹S, the same for the p̂ part
alone and for λ̂ after p̂ is eliminated, with the share of the slowest λ̂ modes that sits in
the band |φ| < 0.9, and the dense half-order candidates (forward, inverse, one pencil).
Serial.

    .venv/bin/python benchmarks/flow_schur.py --h 0.025 --eps 0.05 --pencil 4,0.3,1 --lower   # 64 its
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
    ap.add_argument("--amg-opts", default="", metavar="'k=v ...'",
                    help="--u-amg: PETSc options for the A V-cycles (prefix amg_u_, no leading -), e.g. "
                    "'pc_hypre_boomeramg_strong_threshold=0.5 pc_hypre_boomeramg_max_iter=2'")
    ap.add_argument("--pencil", default=None, metavar="C,THETA,ALPHA",
                    help="the λ̂ block by the one-pencil half-order inverse (sparse solves; see PencilSchur)")
    ap.add_argument("--poles", type=float, default=1.0, metavar="K",
                    help="--pencil: trapezoid step in log s of x^{-1/2} = (2/π)∫ds/(x + s²) (poles ~ 13/K)")
    ap.add_argument("--sub", choices=("lu", "amg"), default="lu", help="--pencil: the sub-solves")
    ap.add_argument("--lower", action="store_true", help="--pencil: block lower triangular in (p̂, λ̂), the "
                    "coupling S_λp = J_λp − J_λu A⁻¹ J_up applied with one more A solve (LU, or --u-amg)")
    a = ap.parse_args()
    comm = MPI.COMM_WORLD
    if comm.size > 1:
        sys.exit("serial only")
    opts = PETSc.Options()
    for kv in a.amg_opts.split():
        k, _, v = kv.partition("=")
        opts["amg_u_" + k] = v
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
    ku, ks = lower_schur(ksp.getPC(), iu, ipl, Shat, a.u_amg)
    if a.pencil is not None:
        c, theta, alpha = (float(v) for v in a.pencil.split(","))
        pl = idx(("p", "lam"))
        sub_is = (IS(np.searchsorted(pl, idx(("p",)))), IS(np.searchsorted(pl, idx(("lam",)))))

        def on_pl(form):
            M = step.space.matrix(fem.form(form * ufl.dx), s.bcs).createSubMatrix(fl, fl)
            return M.createSubMatrix(ipl, ipl)
        shell = PencilSchur(on_pl, terms, sub_is, c, theta, alpha, a.poles, a.sub, comm)
        if a.lower:
            in_flow = [IS(np.searchsorted(flow, idx((n,)))) for n in ("p", "lam")]
            shell.couple(Jf, iu, *in_flow, a.u_amg)
        ks.getPC().setType("python")
        ks.getPC().setPythonContext(shell)
        print(f"  pencil (c = {c:g}, theta = {theta:g}, alpha = {alpha:g}): {len(shell.shifts)} poles, "
              f"x in [{shell.x_lo:.3g}, {shell.x_hi:.3g}], sub-solves {a.sub}")
    x = bf.duplicate()
    t0 = time.perf_counter()
    ksp.solve(bf, x)
    print(f"  FGMRES: reason {ksp.getConvergedReason()}, {ksp.getIterationNumber()} iterations, "
          f"{time.perf_counter() - t0:.1f} s (A: {'BoomerAMG' if a.u_amg else 'LU'})")
    if ksp.getConvergedReason() <= 0:
        sys.exit(f"FGMRES did not converge: reason {ksp.getConvergedReason()}")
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
        for i in pinned:  # eigenvalue 1 there, as for the other candidates
            Pinv[i, i] = 1.0 / Sl[i, i]
        show(f"lam after p, inverse form (c = {c:g}, theta = {theta:g}, C in the band solve x {shift:g})",
             np.linalg.eigvals(Pinv @ Sl))

    # one pencil on all λ̂ dofs: M_t = M + C/θ, K_t = K + αC; Ŝ = θ M_t f(M_t⁻¹ K_t) is ≈ C off the
    # band (x = αθ there, f ≈ 1) and θ M f(M⁻¹K) in it, and its inverse is the sum
    # θ⁻¹[M_t⁻¹ + c^{-1/2} M_t^{-1/2} X^{-1/2} M_t^{-1/2}]
    for c, theta, alpha in PENCIL_FORMS:
        Pinv = -pencil_inverse(M, K, C, c, theta, alpha, pinned)
        for i in pinned:
            Pinv[i, i] = 1.0 / Sl[i, i]
        show(f"lam after p, one pencil (c = {c:g}, theta = {theta:g}, alpha = {alpha:g})",
             np.linalg.eigvals(Pinv @ Sl))
        if (c, theta, alpha) == PENCIL_FORMS[0]:  # the whole (p̂, λ̂) block with this λ̂ part
            n = S.shape[0]
            Pd = np.zeros((n, n))
            Pd[np.ix_(ip, ip)] = np.linalg.inv(Sh[np.ix_(ip, ip)])
            Pd[np.ix_(il, il)] = Pinv
            show("(p, lam), blockdiag(M_p/mu, one pencil)", np.linalg.eigvals(Pd @ S))
            # block lower triangular with the exact S_pp and S_lp: what dropping the coupling costs
            Spp_inv = np.linalg.inv(Spp)
            Pt = np.zeros((n, n))
            Pt[np.ix_(ip, ip)] = Spp_inv
            Pt[np.ix_(il, il)] = Pinv
            Pt[np.ix_(il, ip)] = -Pinv @ S[np.ix_(il, ip)] @ Spp_inv
            show("(p, lam), lower triangular, exact S_pp and S_lp, one-pencil lam", np.linalg.eigvals(Pt @ S))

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


def lower_schur(pc, iu, ipl, Shat, u_amg: bool):
    """Make pc a lower Schur factorization (u | p̂, λ̂) preconditioned by the user matrix Shat:
    A by MUMPS LU or (``u_amg``) one BoomerAMG V-cycle with the options under ``amg_u_``, the
    Schur block by an LU of Shat. Returns the (u, Schur) sub-KSPs."""
    pc.setType("fieldsplit")
    pc.setFieldSplitIS(("u", iu), ("plam", ipl))
    pc.setFieldSplitType(PETSc.PC.CompositeType.SCHUR)
    pc.setFieldSplitSchurFactType(PETSc.PC.SchurFactType.LOWER)
    pc.setFieldSplitSchurPreType(PETSc.PC.SchurPreType.USER, Shat)
    pc.setUp()
    ku, ks = pc.getFieldSplitSubKSP()
    for sub, amg in ((ku, u_amg), (ks, False)):
        sub.setType("preonly")
        if amg:
            sub.getPC().setType("hypre")
            sub.setOptionsPrefix("amg_u_")
            sub.setFromOptions()
        else:
            sub.getPC().setType("lu")
            sub.getPC().setFactorSolverType("mumps")
    return ku, ks


class PencilSchur:
    """The (p̂, λ̂) Schur preconditioner −[M_p/μ ⊕ Ŝ_λ], Ŝ_λ = θ M_t f(M_t⁻¹ K_t), applied by
    sparse solves (a petsc4py python PC):

        Ŝ_λ⁻¹ = θ⁻¹ [M_t⁻¹ + c^{-1/2} M_t^{-1/2} X^{-1/2} M_t^{-1/2}],   f(x) = √(cx)/(1 + √(cx)),
        M_t^{-1/2} X^{-1/2} M_t^{-1/2} ≈ (2k/π) Σ_j s_j (K_t + s_j² M_t)⁻¹

    with M_t = M_{ζ²}/μ + C/θ, K_t = K_Γ + αC (K_Γ = ε²∫ζ²P∇λ̂·∇w/μ, C = ξε²∫φ²∇λ̂·∇w), X the
    pencil's eigenvalues, and the trapezoid rule in y = ln s for x^{-1/2} = (2/π)∫₀^∞ ds/(x + s²),
    step k, s_j² spanning [x_lo/e⁴, x_hi·e⁴] (x_hi from the diagonal ratio, x_lo = 10⁻⁸ x_hi: the
    smoothest modes get at most (2/π)/s_min). Each sub-solve is LU or one BoomerAMG V-cycle."""

    def __init__(self, on_pl, terms, sub_is, c, theta, alpha, k, sub, comm):
        self.ip, self.il = sub_is
        self.c, self.theta = c, theta
        Mp = on_pl(terms["Mp"]).createSubMatrix(self.ip, self.ip)
        sub_l = lambda form: on_pl(form).createSubMatrix(self.il, self.il)  # noqa: E731
        Mt = sub_l(terms["Ml"] + terms["C"] / theta)
        Kt = sub_l(terms["K"] + alpha * terms["C"])
        dm, dk = Mt.getDiagonal().getArray(), Kt.getDiagonal().getArray()
        ratio = dk / np.maximum(dm, 1e-300)
        self.x_hi = 2.0 * comm.allreduce(float(ratio.max()), op=MPI.MAX)
        self.x_lo = 1e-8 * self.x_hi
        y = np.arange(0.5 * np.log(self.x_lo) - 2.0, 0.5 * np.log(self.x_hi) + 2.0 + 1e-12, k)
        self.shifts, self.weights = np.exp(2 * y), (2 * k / np.pi) * np.exp(y)
        self.kp, self.km = self._ksp(Mp, sub, comm), self._ksp(Mt, sub, comm)
        self.kj = []
        for t in self.shifts:
            A = Kt.copy()
            A.axpy(float(t), Mt)
            self.kj.append(self._ksp(A, sub, comm))
        self.rl, self.zl, self.tmp = Mt.createVecLeft(), Mt.createVecLeft(), Mt.createVecLeft()
        self.rp, self.zp = Mp.createVecLeft(), Mp.createVecLeft()

    def couple(self, Jf, iu, ip_f, il_f, amg):
        """Use the block lower-triangular form: z_λ = Ŝ_λ⁻¹(x_λ − S_λp z_p) with the exact
        coupling S_λp = J_λp − J_λu A⁻¹ J_up (one A solve per application)."""
        self.J_lp, self.J_lu = Jf.createSubMatrix(il_f, ip_f), Jf.createSubMatrix(il_f, iu)
        self.J_up = Jf.createSubMatrix(iu, ip_f)
        self.ka = self._ksp(Jf.createSubMatrix(iu, iu), "amg" if amg else "lu", Jf.getComm(), prefix="amg_u_")
        self.vu, self.wu = self.J_up.createVecLeft(), self.J_up.createVecLeft()

    @staticmethod
    def _ksp(A, sub, comm, prefix=None):
        ksp = PETSc.KSP().create(comm)
        ksp.setOperators(A)
        ksp.setType("preonly")
        pc = ksp.getPC()
        if sub == "amg":
            pc.setType("hypre")
            if prefix:
                ksp.setOptionsPrefix(prefix)
                ksp.setFromOptions()
        else:
            pc.setType("lu")
            pc.setFactorSolverType("mumps")
        ksp.setUp()
        return ksp

    def apply(self, pc, x, y):
        x.getSubVector(self.ip, self.rp)
        self.kp.solve(self.rp, self.zp)
        x.restoreSubVector(self.ip, self.rp)
        x.getSubVector(self.il, self.rl)
        r = self.rl
        if hasattr(self, "ka"):  # x_λ − S_λp z_p, z_p = −zp (S_pp ≈ −M_p/μ)
            r = self.rl.copy()
            self.J_up.mult(self.zp, self.vu)
            self.ka.solve(self.vu, self.wu)   # A⁻¹ J_up zp
            self.J_lu.multAdd(-self.wu, r, r)  # r += J_λu A⁻¹ J_up z_p  (z_p = −zp)
            self.J_lp.multAdd(self.zp, r, r)   # r −= J_λp z_p
        self.km.solve(r, self.zl)
        corr = self.c ** -0.5
        for w, ksp in zip(self.weights, self.kj):
            ksp.solve(r, self.tmp)
            self.zl.axpy(corr * w, self.tmp)
        self.zl.scale(1.0 / self.theta)
        x.restoreSubVector(self.il, self.rl)
        # −Ŝ⁻¹: S is negative (S = −(B A⁻¹ Bᵀ + C̃))
        y.zeroEntries()
        y.isaxpy(self.ip, -1.0, self.zp)
        y.isaxpy(self.il, -1.0, self.zl)


#: (c, θ, α) of the one-pencil candidates printed by --eig
PENCIL_FORMS = ((4.0, 0.3, 1.0), (4.0, 0.3, 3.0), (4.0, 0.3, 10.0), (1.0, 0.3, 3.0), (16.0, 0.3, 3.0),
                (4.0, 1.0, 3.0), (4.0, 0.1, 3.0))


def pencil_inverse(M, K, C, c, theta, alpha, pinned):
    """θ⁻¹ V (1 + (cx)^{-1/2}) Vᵀ for (K + αC) v = x (M + C/θ) v, Vᵀ(M + C/θ)V = I, on the
    unpinned dofs: the inverse of θ M_t f(M_t⁻¹ K_t), f(x) = √(cx)/(1 + √(cx)). Dense."""
    import scipy.linalg as sla
    free = np.setdiff1d(np.arange(M.shape[0]), pinned)
    Mt, Kt = (M + C / theta)[np.ix_(free, free)], (K + alpha * C)[np.ix_(free, free)]
    x, V = sla.eigh(Kt, Mt)
    x = np.maximum(x, 1e-14 * x.max())
    Pinv = np.zeros_like(M)
    Pinv[np.ix_(free, free)] = (V * (1.0 + (c * x) ** -0.5)) @ V.T / theta
    return Pinv


def inverse_half_order(M, K, C, c, theta, shift, pinned):
    """P⁻¹ = (θM + C)⁻¹ + (c^{-1/2}/θ) F, F = V x^{-1/2} Vᵀ on the band dofs from
    (K + shift·C/θ) v = x M v (Vᵀ M V = I): on band modes with C ≪ θM this is (θ M f(M⁻¹K))⁻¹
    with f(x) = √(cx)/(1 + √(cx)), since 1/f = 1 + (cx)^{-1/2}. Dense, the exact x^{-1/2}:
    a rational approximation replaces it by Σ_j w_j (K + shift·C/θ + t_j M)⁻¹ (sparse solves).
    Pinned dofs: left to the caller."""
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
    return Pinv


if __name__ == "__main__":
    main()
