"""Dense spectra of Ŝ⁻¹S for the membrane Schur complement (docs/implicit.md, "Why the product
fails at small Ca"): S exact from the blocks of the first Step 1 system, Ŝ the candidates
below with exact (dense) factor solves, and the iterations of full GMRES on S x = b (b random,
seed 0) right-preconditioned by Ŝ to 10⁻¹⁰. One process, 2D, small meshes only (dense).

    .venv/bin/python benchmarks/membrane_spectrum.py [--h 0.1] [--eps 0.1] [--dt 1e-3] [--Ca 0.01]

Candidates (H₁ = M + s₁K_m in all, s_i = precond.factor_coefficients; w = m^{1/4}):
    product        H₂,₃ = M + s K_w (precond.MembranePC)
    q×0.3, q×3     the same with the s_i of 0.3 q and 3 q
    shift ...      H₂,₃ = M + s (K_w + w g(f''(φ))/ε² M), g = identity, |·|, max(·, 0)
    S_L            the lumped-mass Schur complement (exact structure)
"""
from __future__ import annotations

import argparse

import numpy as np
import scipy.linalg as sla
import ufl
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

from membrane_pc import config_for, mean_tension
from femvesicle import precond
from femvesicle.forms import energy as E
from femvesicle.initial import initial_state
from femvesicle.io import quiet_jit_logging
from femvesicle.membrane import MembraneStep
from femvesicle.meshes.box import mesh_from_config
from femvesicle.solvers import field_index_sets


def dense(A: PETSc.Mat) -> np.ndarray:
    return A.convert("dense").getDenseArray().copy()


def gmres_its(S: np.ndarray, solve, b: np.ndarray, tol: float = 1e-10, maxit: int = 400):
    """Full right-preconditioned GMRES (Arnoldi with one reorthogonalization): iterations to
    |r| ≤ tol |b|, or '>maxit'."""
    beta = np.linalg.norm(b)
    V, H = [b / beta], np.zeros((maxit + 1, maxit))
    for k in range(maxit):
        w = S @ solve(V[k])
        for _ in range(2):
            for j in range(k + 1):
                c = V[j] @ w
                H[j, k] += c
                w = w - c * V[j]
        H[k + 1, k] = np.linalg.norm(w)
        e = np.zeros(k + 2)
        e[0] = beta
        y = np.linalg.lstsq(H[:k + 2, :k + 1], e, rcond=None)[0]
        if np.linalg.norm(e - H[:k + 2, :k + 1] @ y) <= tol * beta:
            return k + 1
        V.append(w / H[k + 1, k])
    return f">{maxit}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--h", type=float, default=0.1)
    ap.add_argument("--eps", type=float, default=0.1)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--Ca", type=float, default=0.01)
    a = ap.parse_args()
    if MPI.COMM_WORLD.size > 1:
        raise SystemExit("membrane_spectrum.py: one process (the matrices are dense)")
    quiet_jit_logging()
    cfg = config_for(2, a.h, a.eps, a.dt, a.Ca, 1)
    mesh, _, ft = mesh_from_config(MPI.COMM_WORLD, cfg)
    st = initial_state(mesh, ft, cfg)
    step = MembraneStep(st, cfg)
    step.dt.value = a.dt
    step.tau.value = E.area_tension(step.area(), st.S0, cfg.physics.M_s)
    step._b()
    step.system.assemble_matrix()
    p, q = precond.symbol_coefficients(a.dt, cfg.physics, a.eps, mean_tension(step, st, a.eps))
    W = step.W
    fields = field_index_sets(W)
    u, v = ufl.TrialFunctions(W)[0], ufl.TestFunctions(W)[0]
    ctx = precond.MembranePC(step.space, fields, st.phi, u, v, lambda: (p, q), "spec_")
    ksp = PETSc.KSP().create(MPI.COMM_WORLD)
    ksp.setOperators(step.system.A)
    precond.attach(ksp, ctx)
    ksp.setUp()
    B = {k: dense(A) for k, A in ctx.blocks.items()}
    I = fields[0]

    def block(expr) -> np.ndarray:
        A = step.space.matrix(fem.form(expr * ufl.dx))
        sub = A.createSubMatrix(I, I)
        out = dense(sub)
        A.destroy()
        sub.destroy()
        return out

    m = abs(E.mobility(st.phi))
    w = m**precond.WEIGHT_EXPONENT
    grad = ufl.inner(ufl.grad(u), ufl.grad(v))
    fpp = E.fsecond(st.phi)
    M, Km, Kw = B["M"], block(m * grad), block(w * grad)
    S = B["00"] - B["02"] @ np.linalg.solve(B["22"], B["20"] - B["21"] @ np.linalg.solve(B["11"], B["10"]))
    D = np.diag(1.0 / M.sum(axis=1))
    S_L = B["00"] - B["02"] @ D @ (B["20"] - B["21"] @ D @ B["10"])
    Mi = np.linalg.inv(M)

    def product(H2, scale=1.0):
        s1, s2, s3 = precond.factor_coefficients(p * scale, q * scale)
        H = lambda s, K: M + s * K
        return H(s1, Km) @ Mi @ H(s2, H2) @ Mi @ H(s3, H2)

    cands = {"product": product(Kw), "q×0.3": product(Kw, 0.3), "q×3": product(Kw, 3.0)}
    for name, g in (("signed", fpp), ("|f''|", abs(fpp)), ("max(f'', 0)", ufl.max_value(fpp, 0.0))):
        cands[f"shift {name}"] = product(Kw + block(w * g / a.eps**2 * u * v))
    cands["S_L"] = S_L
    b = np.random.default_rng(0).standard_normal(S.shape[0])
    print(f"2D h = {a.h}, eps = {a.eps}, dt = {a.dt:g}, Ca = {a.Ca:g}: {S.shape[0]} phi dofs, p = {p:.3g}, "
          f"q = {q:.3g}; |J20| / |J02| = {np.linalg.norm(B['20']) / np.linalg.norm(B['02']):.2g}")
    print(f"{'S-hat':>16} {'GMRES its':>9} {'Re lambda':>18} {'max |Im|':>9} {'Re < 0.2':>9}")
    for name, Shat in cands.items():
        lu = sla.lu_factor(Shat)
        lam = sla.eigvals(S, Shat)
        its = gmres_its(S, lambda r: sla.lu_solve(lu, r), b)
        print(f"{name:>16} {its!s:>9} [{lam.real.min():7.3g}, {lam.real.max():7.3g}] {abs(lam.imag).max():9.3g} "
              f"{int((lam.real < 0.2).sum()):9d}", flush=True)
    ksp.destroy()
    ctx.destroy()
    step.destroy()


if __name__ == "__main__":
    main()
