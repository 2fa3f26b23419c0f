"""The whole implicit coupled system by the monolithic multigrid femvesicle.precond.CoupledMG
(docs/implicit.md, "The whole coupled system by multigrid", issue 12).

    .venv/bin/python benchmarks/coupled_mg.py [--dim 2|3] [--h H ...] [--eps EPS] [--dt DT]
        [--Ca CA] [--boundary box_shear|walls_periodic] [--direct] [--velocity-degree 1|2]
        [--opts "k=v ..."]

For each h: the first Newton Jacobian on the shear box of benchmarks/coupled_blocks.py
(3D: its small box, h_bulk = max(0.5, 2h)) solved once with FGMRES (rtol 10⁻¹⁰) and CoupledMG
(precond.COUPLED_MG: ILU(1) on every level, four smoothing iterations, eight with
``--velocity-degree 1`` (COUPLED_MG_P1); options under ``cmg_``,
the scalar hierarchy under ``cmg_hierarchy_``), and with ``--direct`` also by MUMPS. Prints
the dofs, levels, iterations, seconds of the hierarchy and of the solve (its set-up, the
Galerkin products and ILU factorizations, included), the true relative residual, the P1
Poisson unit of that mesh and the peak RSS so far (max over ranks). ``--direct`` prints the
difference of the two solutions, max over φ and u relative to the direct one's maximum.
"""
from __future__ import annotations

import argparse
import time

from mpi4py import MPI
from petsc4py import PETSc

from coupled_blocks import first_jacobian
from coupled_step import peak_rss_gb, poisson_unit
from femvesicle import precond
from femvesicle.forms.coupled import FIELDS
from femvesicle.solvers import field_index_sets


def solve(A, b, prefix: str, setup) -> tuple[PETSc.Vec, int, int, float]:
    """(x, reason, iterations, seconds) of one KSP solve with options ``prefix``; ``setup(ksp)``
    configures the PC before the options are read."""
    ksp = PETSc.KSP().create(A.getComm())
    ksp.setOptionsPrefix(prefix)
    ksp.setOperators(A)
    setup(ksp)
    ksp.setFromOptions()
    x = b.duplicate()
    t0 = time.perf_counter()
    ksp.solve(b, x)
    seconds = time.perf_counter() - t0
    out = x, ksp.getConvergedReason(), ksp.getIterationNumber(), seconds
    ksp.destroy()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dim", type=int, default=3)
    ap.add_argument("--h", type=float, nargs="+", default=None, help="h_membrane (2D 0.05, 3D 0.25)")
    ap.add_argument("--eps", type=float, default=None, help="eps_phi = eps_c (2D 0.05, 3D 0.125)")
    ap.add_argument("--dt", type=float, default=0.02)
    ap.add_argument("--Ca", type=float, default=None)
    ap.add_argument("--boundary", default="walls_periodic")
    ap.add_argument("--direct", action="store_true", help="also solve by MUMPS and compare")
    ap.add_argument("--velocity-degree", type=int, choices=(1, 2), default=2,
                    help="mesh.velocity_degree: 2 Taylor–Hood, 1 stabilized P1–P1")
    ap.add_argument("--opts", default="", help="extra PETSc options, 'key=value ...' (no leading -)")
    a = ap.parse_args()
    comm = MPI.COMM_WORLD
    opts = PETSc.Options()
    base = precond.COUPLED_MG_P1 if a.velocity_degree == 1 else precond.COUPLED_MG
    precond.set_defaults("cmg_", {**base, "ksp_rtol": 1e-10, "ksp_atol": 1e-14})
    for k, v in {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps",
                 "mat_mumps_icntl_14": 400}.items():
        opts["lu_" + k] = v
    for kv in a.opts.split():
        k, _, v = kv.partition("=")
        opts[k] = v
    eps = a.eps or (0.05 if a.dim == 2 else 0.125)
    for h in a.h or [0.05 if a.dim == 2 else 0.25]:
        cfg, step = first_jacobian(comm, a.dim, h, eps, a.dt, a.Ca, boundary=a.boundary,
                                   velocity_degree=a.velocity_degree)
        A, b = step.system.A, step.system.b
        t0 = time.perf_counter()
        mg = precond.CoupledMG(step.space, FIELDS.index("p"), "cmg_hierarchy_")
        t_h = time.perf_counter() - t0
        x, reason, its, sec = solve(A, b, "cmg_", mg.configure)
        r = b.duplicate()
        A.mult(x, r)
        r.axpy(-1.0, b)
        rel = r.norm() / b.norm()
        unit = poisson_unit(step.state.mesh)
        if comm.rank == 0:
            print(f"{a.dim}D h = {h}, eps = {eps}, dt = {a.dt}, Ca = {cfg.physics.Ca}, {a.boundary}: "
                  f"{A.getSize()[0]} dofs, {mg.levels} levels", flush=True)
            print(f"  CoupledMG: reason {reason}, {its} iterations, hierarchy {t_h:.1f} s, solve {sec:.1f} s "
                  f"({sec / unit:.0f} units of {unit:.3f} s), relative residual {rel:.1e}, peak RSS "
                  f"{peak_rss_gb(comm):.2f} GB", flush=True)
        if a.direct:
            xd, reason_d, _, sec_d = solve(A, b, "lu_", lambda ksp: None)
            iss = field_index_sets(step.W)
            diffs = []
            for name in ("phi", "u"):
                f = iss[FIELDS.index(name)]
                u, v = x.getSubVector(f), xd.getSubVector(f)
                d = u.copy()
                d.axpy(-1.0, v)
                diffs.append(d.norm(PETSc.NormType.INFINITY) / v.norm(PETSc.NormType.INFINITY))
                x.restoreSubVector(f, u)
                xd.restoreSubVector(f, v)
            if comm.rank == 0:
                print(f"  MUMPS: reason {reason_d}, {sec_d:.1f} s ({sec_d / unit:.0f} units); CoupledMG against it: "
                      f"phi {diffs[0]:.1e}, u {diffs[1]:.1e} (relative); peak RSS {peak_rss_gb(comm):.2f} GB",
                      flush=True)
        mg.destroy()
        step.destroy()


if __name__ == "__main__":
    main()
