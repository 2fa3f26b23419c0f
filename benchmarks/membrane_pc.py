"""The membrane block preconditioner (femvesicle.precond.MembranePC) on Step 1's system:
FGMRES iterations, seconds and Poisson units against MUMPS, over meshes, Δt and Ca.

    .venv/bin/python benchmarks/membrane_pc.py [--dim 2|3] [--h H ...] [--eps EPS ...]
        [--dt DT ...] [--Ca CA ...] [--degree 1|2] [--rtol R]
        [--schur product|lumped-lu|lumped-amg|lumped-ilu|twolevel] [--shift none|signed|abs|plus] [--factor-lu]

For every combination: the membrane system (φ, ω, g) of the first step from the
analytic profile (forms/membrane.py, the default ellipse in 2D; in 3D the small box
[1.2, 1, 1] with the ellipsoid (0.6, 0.45, 0.45), h_bulk = max(0.4, 2h), band 0.25),
the initial state of femvesicle.initial (the library's default vesicle and composition), solved by MUMPS and by FGMRES(100) to rtol (default 10⁻¹⁰) with MembranePC. Printed:
dofs, iterations, V-cycles, seconds of each, the "unit" of issue 12 (one P1 Poisson
solve, CG + BoomerAMG, rtol 10⁻⁸, on the same mesh in the same process), and
max |φ_iterative − φ_direct| / max |φ_direct|. A failed FGMRES prints its reason.

Diagnostics of the product's failure at small Ca (docs/implicit.md, "Why the product fails
at small Ca"): ``--shift`` adds the Allen–Cahn term w f''(φ)/ε² (signed, |f''| or max(f'', 0))
to the weighted stiffness of H₂, H₃; ``--factor-lu`` solves each factor H_i by MUMPS instead
of one V-cycle; ``--schur twolevel`` adds to the product a coarse correction on S_L with the
interface-translation modes (1 − φ²)χ_j, χ_j the indicator of the band's dofs in a square
(cube) of side ε (serial only).
"""
from __future__ import annotations

import argparse
import itertools
import time

import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

from coupled_step import peak_rss_gb, poisson_unit
from femvesicle import config, precond
from femvesicle.forms import energy as E
from femvesicle.initial import initial_state
from femvesicle.io import quiet_jit_logging
from femvesicle.membrane import MembraneStep
from femvesicle.meshes.box import mesh_from_config
from femvesicle.solvers import field_index_sets


class LumpedSchurPC(precond.MembranePC):
    """MembranePC with Ŝ = S_L, the Schur complement with the row-sum lumped mass D for M⁻¹,

        S_L = J₀₀ − J₀₂ D⁻¹ (J₂₀ − J₂₁ D⁻¹ J₁₀)

    (sparse: three rings of neighbours), solved by ``inner`` (options prefix ``sl_``):
    "lu" (MUMPS, exact: the quality of the approximation S ≈ S_L alone), "amg" (GMRES +
    BoomerAMG to rtol 10⁻²) or "ilu" (GMRES + ILU(2) to rtol 10⁻²). A diagnostic: the
    elimination of ω and g stays MembranePC's."""

    def __init__(self, *args, inner: str = "lu", **kw):
        super().__init__(*args, **kw)
        self.inner, self.S_L, self.ksp_S, self.inner_its = inner, None, None, 0

    def setUp(self, pc):
        super().setUp(pc)
        B = self.blocks
        d = B["M"].getRowSum()
        d.reciprocal()
        T = B["10"].copy()
        T.diagonalScale(L=d)  # D⁻¹ J₁₀
        Y = B["21"].matMult(T)
        Y.axpy(-1.0, B["20"], structure=PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN)
        Y.diagonalScale(L=d)  # D⁻¹ (J₂₁ D⁻¹ J₁₀ − J₂₀)
        S = B["02"].matMult(Y)
        S.axpy(1.0, B["00"], structure=PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN)
        for obj in (T, Y, self.S_L, self.ksp_S):
            if obj is not None:
                obj.destroy()
        self.S_L = S
        opts = {"lu": {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"},
                "amg": {"ksp_type": "gmres", "pc_type": "hypre", "ksp_rtol": 1e-2, "ksp_max_it": 100},
                "ilu": {"ksp_type": "gmres", "pc_type": "ilu", "pc_factor_levels": 2, "ksp_rtol": 1e-2,
                        "ksp_max_it": 100}}[self.inner]
        self.ksp_S = precond._inner_ksp(S.getComm(), "sl_", S, opts)
        self.ksp_S.setUp()

    def _schur_inverse(self, r, z):
        self.ksp_S.solve(r, z)
        self.inner_its += self.ksp_S.getIterationNumber()

    def destroy(self, pc=None):
        super().destroy(pc)
        for obj in (self.S_L, self.ksp_S):
            if obj is not None:
                obj.destroy()
        self.S_L = self.ksp_S = None


class ShiftedPC(precond.MembranePC):
    """MembranePC with H₂,₃ = M + s (K_w + w g(f''(φ))/ε² M), g = identity ("signed"), |·|
    ("abs") or max(·, 0) ("plus"): the Allen–Cahn part of the ω and g rows in the factors."""

    def __init__(self, space, fields, phi, trial, test, coefficients, prefix, *, shift: str, eps: float, **kw):
        super().__init__(space, fields, phi, trial, test, coefficients, prefix, **kw)
        w = abs(E.mobility(phi)) ** precond.WEIGHT_EXPONENT
        fpp = E.fsecond(phi)
        fpp = {"signed": fpp, "abs": abs(fpp), "plus": ufl.max_value(fpp, 0.0)}[shift]
        self._a_K2 = fem.form(w * (ufl.inner(ufl.grad(trial), ufl.grad(test)) + fpp / eps**2 * trial * test)
                              * ufl.dx(domain=space.V.mesh))


class TwoLevelPC(LumpedSchurPC):
    """MembranePC's product Ŝ with a coarse correction on S_L (balancing, pre and post):
    Z = span{(1 − φ²)χ_j}, χ_j the band's φ dofs (1 − φ² > 10⁻²) in the j-th square (cube) of
    side ε, Z_c = Zᵀ S_L Z by MUMPS. One process (the φ dofs' coordinates are taken locally)."""

    def __init__(self, *args, eps: float, **kw):
        super().__init__(*args, inner="lu", **kw)
        self.phi_fn, self.eps, self.coarse_dim = args[2], eps, 0
        self.Z = self.Zc = None

    def setUp(self, pc):
        precond.MembranePC.setUp(self, pc)
        B = self.blocks
        d = B["M"].getRowSum()
        d.reciprocal()
        T = B["10"].copy()
        T.diagonalScale(L=d)
        Y = B["21"].matMult(T)
        Y.axpy(-1.0, B["20"], structure=PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN)
        Y.diagonalScale(L=d)
        S = B["02"].matMult(Y)
        S.axpy(1.0, B["00"], structure=PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN)
        for obj in (T, Y, self.S_L, self.Z, self.Zc, self.ksp_S):
            if obj is not None:
                obj.destroy()
        self.S_L = S
        W = self.space.V
        V0, dmap = W.sub(0).collapse()
        dmap = np.asarray(dmap)
        order = np.argsort(dmap)  # the rows of the φ block: ascending W dofs
        coords = V0.tabulate_dof_coordinates()[order]
        w = fem.Function(W)
        w.sub(0).interpolate(self.phi_fn)
        weight = 1.0 - w.x.array[dmap[order]] ** 2
        band = np.nonzero(weight > 1e-2)[0]
        dim = W.mesh.geometry.dim
        _, agg = np.unique(np.floor(coords[band, :dim] / self.eps).astype(np.int64), axis=0, return_inverse=True)
        agg = agg.ravel()
        self.coarse_dim = int(agg.max()) + 1
        Z = PETSc.Mat().createAIJ([len(order), self.coarse_dim], nnz=1, comm=S.getComm())
        for r, j in zip(band, agg):
            Z.setValue(int(r), int(j), float(weight[r]))
        Z.assemble()
        self.Z, self.Zc = Z, S.PtAP(Z)
        self.ksp_S = precond._inner_ksp(S.getComm(), "coarse_", self.Zc, {"ksp_type": "preonly", "pc_type": "lu",
                                                                          "pc_factor_mat_solver_type": "mumps"})
        self.ksp_S.setUp()
        self._c = [self.Zc.createVecLeft() for _ in range(2)]
        self._t = [S.createVecLeft() for _ in range(3)]

    def _coarse(self, r, z):
        self.Z.multTranspose(r, self._c[0])
        self.ksp_S.solve(self._c[0], self._c[1])
        self.Z.mult(self._c[1], z)

    def _schur_inverse(self, r, z):
        t0, t1, t2 = self._t
        self._coarse(r, t0)
        for smooth in (True, False):  # product on the residual, then the coarse correction again
            self.S_L.mult(t0, t1)
            t1.aypx(-1.0, r)
            if smooth:
                precond.MembranePC._schur_inverse(self, t1, t2)
            else:
                self._coarse(t1, t2)
            t0.axpy(1.0, t2)
        t0.copy(z)
        self.inner_its += 1

    def destroy(self, pc=None):
        for obj in (self.Z, self.Zc):
            if obj is not None:
                obj.destroy()
        self.Z = self.Zc = None
        super().destroy(pc)


def config_for(dim: int, h: float, eps: float, dt: float, Ca: float, degree: int):
    if dim == 2:
        mesh = {"dim": 2, "h_membrane": h, "degree": degree}
        extra = {}
    else:
        mesh = {"dim": 3, "h_membrane": h, "h_bulk": max(0.4, 2 * h), "half_lengths": [1.2, 1.0, 1.0],
                "band_width": 0.25, "degree": degree}
        extra = {"vesicle": {"axes": [0.6, 0.45, 0.45]}}
    # the reference solve is MUMPS whatever the dimension's default (3D: "mg")
    return config.from_dict({"mesh": mesh, "interface": {"eps_phi": eps, "eps_c": eps},
                             "physics": {"Ca": Ca}, "time": {"dt": dt},
                             "solver": {"membrane": "direct", "composition": "direct"}, **extra})


def mean_tension(step, st, eps) -> float:
    """b̄ = ∫ζ(φ)(b̃ + τ)/∫ζ(φ): the tension of the symbol coefficient p."""
    z = E.zeta(st.phi, eps)
    comm = st.comm
    num = comm.allreduce(fem.assemble_scalar(fem.form(z * (step._b.out + step.tau) * ufl.dx)), op=MPI.SUM)
    den = comm.allreduce(fem.assemble_scalar(fem.form(z * ufl.dx)), op=MPI.SUM)
    return num / den


def phi_rel_diff(x: PETSc.Vec, x_direct: PETSc.Vec, phi: PETSc.IS) -> float:
    """max |φ − φ_direct| / max |φ_direct| over the dofs of ``phi``."""
    a, b = x.getSubVector(phi), x_direct.getSubVector(phi)
    d = a.copy()
    d.axpy(-1.0, b)
    rel = d.norm(PETSc.NormType.INFINITY) / b.norm(PETSc.NormType.INFINITY)
    x.restoreSubVector(phi, a)
    x_direct.restoreSubVector(phi, b)
    d.destroy()
    return rel


def unit_of(cfg, mesh, cache: dict) -> float:
    """The Poisson unit of this mesh, measured once per (dim, h)."""
    key = (cfg.mesh.dim, cfg.mesh.h_membrane)
    if key not in cache:
        cache[key] = poisson_unit(mesh)
    return cache[key]


def run_case(cfg, dt: float, rtol: float, unit_cache: dict, schur: str = "product", shift: str = "none"):
    comm = MPI.COMM_WORLD
    mesh, _, ft = mesh_from_config(comm, cfg)
    st = initial_state(mesh, ft, cfg)
    step = MembraneStep(st, cfg)
    s = step.system
    step.dt.value = dt
    step.tau.value = E.area_tension(step.area(), st.S0, cfg.physics.M_s)
    step._b()
    s.assemble_matrix()
    s.assemble_rhs()
    comm.barrier()
    t0 = time.perf_counter()
    s.solve("membrane step (direct)")
    t_direct = time.perf_counter() - t0
    x_direct = s.x.copy()
    eps = cfg.interface.eps_phi
    p, q = precond.symbol_coefficients(dt, cfg.physics, eps, mean_tension(step, st, eps))
    W = step.W
    fields = field_index_sets(W)
    args = (step.space, fields, st.phi, ufl.TrialFunctions(W)[0], ufl.TestFunctions(W)[0], lambda: (p, q), "mpc_")
    if schur == "mg":
        return run_mg(cfg, step, s, x_direct, t_direct, rtol, unit_cache)
    if schur == "twolevel":
        ctx = TwoLevelPC(*args, eps=eps)
    elif schur != "product":
        ctx = LumpedSchurPC(*args, inner=schur.split("-")[1])
    elif shift != "none":
        ctx = ShiftedPC(*args, shift=shift, eps=eps)
    else:
        ctx = precond.MembranePC(*args)
    ksp = PETSc.KSP().create(comm)
    ksp.setOperators(s.A)
    ksp.setType("fgmres")
    ksp.setGMRESRestart(100)
    ksp.setTolerances(rtol=rtol, atol=1e-14, max_it=300)
    precond.attach(ksp, ctx)
    x = s.A.createVecRight()
    comm.barrier()
    t0 = time.perf_counter()
    ksp.solve(s.b, x)
    t_iter = time.perf_counter() - t0
    out = dict(dofs=s.A.getSize()[0], its=ksp.getIterationNumber(), reason=ksp.getConvergedReason(),
               vcycles=ctx.vcycles if schur in ("product", "twolevel") else ctx.inner_its,
               t_iter=t_iter, t_direct=t_direct, unit=unit_of(cfg, st.mesh, unit_cache),
               rel=phi_rel_diff(x, x_direct, fields[0]), s=ctx.s)
    for obj in (ksp, x, x_direct):
        obj.destroy()
    ctx.destroy()
    step.destroy()
    return out


def run_mg(cfg, step, s, x_direct, t_direct, rtol, unit_cache):
    """The monolithic multigrid (precond.MembraneMG, the options precond.MG) instead of MembranePC."""
    comm = MPI.COMM_WORLD
    W = step.W
    fields = field_index_sets(W)
    t0 = time.perf_counter()
    mg = precond.MembraneMG(step.space, ufl.TrialFunctions(W)[0], ufl.TestFunctions(W)[0], "bench_hier_")
    t_hier = time.perf_counter() - t0
    ksp = precond._inner_ksp(comm, "bench_mg_", s.A, precond.MG)
    mg.configure(ksp)
    ksp.setTolerances(rtol=rtol, atol=1e-14, max_it=300)
    x = s.A.createVecRight()
    comm.barrier()
    t0 = time.perf_counter()
    ksp.solve(s.b, x)
    t_iter = time.perf_counter() - t0
    out = dict(dofs=s.A.getSize()[0], its=ksp.getIterationNumber(), reason=ksp.getConvergedReason(),
               vcycles=ksp.getIterationNumber(), t_iter=t_iter, t_direct=t_direct,
               unit=unit_of(cfg, step.state.mesh, unit_cache), rel=phi_rel_diff(x, x_direct, fields[0]),
               s=(mg.levels, t_hier, 0.0))
    for obj in (ksp, x, x_direct):
        obj.destroy()
    mg.destroy()
    step.destroy()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dim", type=int, default=2)
    ap.add_argument("--h", type=float, nargs="+", default=None)
    ap.add_argument("--eps", type=float, nargs="+", default=[0.05])
    ap.add_argument("--dt", type=float, nargs="+", default=[1e-3, 1e-2])
    ap.add_argument("--Ca", type=float, nargs="+", default=[36.0, 0.01])
    ap.add_argument("--degree", type=int, default=1)
    ap.add_argument("--rtol", type=float, default=1e-10)
    ap.add_argument("--shift", choices=("none", "signed", "abs", "plus"), default="none",
                    help="the Allen–Cahn term w f''/ε² in H₂, H₃ (signed, |f''|, max(f'', 0)); product only")
    ap.add_argument("--factor-lu", action="store_true", help="each factor H_i by MUMPS, not one V-cycle")
    ap.add_argument("--schur", choices=("product", "lumped-lu", "lumped-amg", "lumped-ilu", "twolevel", "mg"),
                    default="product",
                    help="Ŝ: MembranePC's three-factor product, or the lumped-mass S_L (LumpedSchurPC) "
                    "by LU, GMRES + BoomerAMG or GMRES + ILU(2) (the V-cycle column then counts inner iterations), "
                    "twolevel (the product with a coarse correction), or mg: not a Schur method, the monolithic "
                    "multigrid MembraneMG on the whole (φ, ω, g) system (its V-cycles are the iterations; the last "
                    "column gives its levels and the hierarchy's set-up time, not in 'iter s')")
    a = ap.parse_args()
    quiet_jit_logging()
    if a.factor_lu:
        opts = PETSc.Options()
        opts["mpc_H_pc_type"] = "lu"
        opts["mpc_H_pc_factor_mat_solver_type"] = "mumps"
    hs = a.h or ([0.05, 0.025] if a.dim == 2 else [0.1, 0.07])
    comm = MPI.COMM_WORLD
    units: dict = {}
    if comm.rank == 0:
        print(f"{a.dim}D, P{a.degree}, FGMRES rtol {a.rtol:g}, Schur approximation {a.schur}, shift {a.shift}, "
              f"factors by {'LU' if a.factor_lu else 'one V-cycle'}, {comm.size} rank(s)")
        print(f"{'h':>6} {'eps':>5} {'dt':>7} {'Ca':>6} {'dofs':>8} {'its':>5} {'V-cyc':>6} {'iter s':>7} "
              f"{'units':>6} {'direct s':>8} {'units':>6} {'phi rel diff':>12}  s1, s2, s3")
    for h, eps, dt, Ca in itertools.product(hs, a.eps, a.dt, a.Ca):
        r = run_case(config_for(a.dim, h, eps, dt, Ca, a.degree), dt, a.rtol, units, a.schur, a.shift)
        if comm.rank == 0:
            its = f"{r['its']}" if r["reason"] > 0 else f"fail({r['reason']})"
            print(f"{h:6.3g} {eps:5.3g} {dt:7.1e} {Ca:6.3g} {r['dofs']:8d} {its:>5} {r['vcycles']:6d} "
                  f"{r['t_iter']:7.2f} {r['t_iter'] / r['unit']:6.1f} {r['t_direct']:8.2f} "
                  f"{r['t_direct'] / r['unit']:6.1f} {r['rel']:12.2e}  "
                  + (f"{r['s'][0]} levels, hierarchy {r['s'][1]:.2f} s" if a.schur == "mg"
                     else ", ".join(f"{v:.3g}" for v in r["s"])), flush=True)
    peak = peak_rss_gb(comm)
    if comm.rank == 0:
        print(f"peak RSS {peak:.2f} GB")


if __name__ == "__main__":
    main()
