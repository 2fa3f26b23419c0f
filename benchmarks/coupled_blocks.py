"""Block preconditioners for the implicit coupled system (docs/implicit.md, issue 12).

    .venv/bin/python benchmarks/coupled_blocks.py [--dim 2|3] [--h H] [--eps EPS] [--dt DT]
        [--Ca CA] [--order membrane|flow] [--flow lu|schur-amg|pencil [--u-amg] [--inner-rtol R]]
        [--membrane lu|mpc|split-lu|mg [--membrane-rtol R]]
        [--direct] [--opts "k=v ..."]

Assembles the Jacobian of the first Newton iteration (from the initial state) on
a shear box (walls_periodic; 3D: the small box of tests/test_coupled.py) and
solves J x = −F with FGMRES (rtol 10⁻¹⁰) preconditioned by a multiplicative
fieldsplit over two groups of forms.coupled.FIELDS: membrane (φ, ω, g, c, ω_c, b̃) and flow
(u, p̂, λ̂), ``--order`` first. Each group: MUMPS LU; ``--flow schur-amg`` makes
the flow group one application of a Schur fieldsplit (u | p̂, λ̂) with
BoomerAMG on u and ``selfp`` + Jacobi on the Schur complement (options of the
flow group under the prefix ``fieldsplit_flow_``, settable with ``--opts``); ``--flow pencil``
makes it one application of the lower Schur factorization of benchmarks/flow_schur.py with
the one-pencil (p̂, λ̂) block (``--u-amg``: A by one BoomerAMG V-cycle; ``--inner-rtol R``: an
inner FGMRES on the flow group to R instead of one application).
``--membrane mpc``: the membrane group as a multiplicative fieldsplit, (φ, ω, g) by
femvesicle.precond.MembranePC and (c, ω_c, b̃) by LU (``--membrane-rtol R``: an inner FGMRES
on (φ, ω, g) to R).
``--membrane mg``: the whole membrane group by the monolithic multigrid
femvesicle.precond.MembraneMG (one V-cycle, or ``--membrane-rtol R``: an inner FGMRES to R).
``--direct``: a MUMPS LU of the whole system instead. Prints the outer
iterations, seconds and the true relative residual. Serial.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from femvesicle import config
from femvesicle.coupled import ImplicitCoupled
from femvesicle.forms.coupled import FIELDS
from femvesicle.initial import initial_state
from femvesicle.meshes.box import mesh_from_config
from femvesicle.solvers import field_index_sets

MEMBRANE, FLOW = ("phi", "omega", "g", "c", "omega_c", "b"), ("u", "p", "lam")
SCHUR_AMG = {"ksp_type": "preonly", "pc_fieldsplit_type": "schur", "pc_fieldsplit_schur_precondition": "selfp",
             "pc_fieldsplit_schur_fact_type": "upper", "fieldsplit_u_ksp_type": "preonly",
             "fieldsplit_u_pc_type": "hypre", "fieldsplit_plam_ksp_type": "preonly",
             "fieldsplit_plam_pc_type": "jacobi"}


def first_jacobian(comm, dim: int, h: float, eps: float, dt: float, Ca: float | None = None,
                   boundary: str = "walls_periodic", velocity_degree: int = 2):
    """The shear box of this benchmark (``boundary``, implicit coupling; 3D: the small box
    of tests/test_coupled.py) with the first Newton Jacobian and residual assembled at Δt = dt
    from the initial state (u in P``velocity_degree``, mesh.velocity_degree). Returns
    (cfg, step); the system is ``step.system`` (A, b)."""
    over = [f"mesh.h_membrane={h}", f"interface.eps_phi={eps}", f"interface.eps_c={eps}"]
    over += (["mesh.dim=3", "mesh.half_lengths=[1.2, 1.0, 1.0]", "vesicle.axes=[0.6, 0.45, 0.45]",
              f"mesh.h_bulk={max(0.5, 2 * h)}", "mesh.band_width=0.25"] if dim == 3 else ["mesh.h_bulk=0.25"])
    over += ["solver.coupling='implicit'", "physics.flow='shear'", f"physics.boundary='{boundary}'",
             f"mesh.velocity_degree={velocity_degree}"]
    if Ca is not None:
        over.append(f"physics.Ca={Ca}")
    cfg = config.load(overrides=over)
    mesh, _, ft = mesh_from_config(comm, cfg)
    st = initial_state(mesh, ft, cfg)
    step = ImplicitCoupled(st, cfg)
    step.linearize(dt)
    return cfg, step


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dim", type=int, default=3)
    ap.add_argument("--h", type=float, default=None, help="h_membrane (2D 0.05, 3D 0.25)")
    ap.add_argument("--eps", type=float, default=None, help="eps_phi = eps_c (2D 0.05, 3D 0.125)")
    ap.add_argument("--dt", type=float, default=0.02)
    ap.add_argument("--Ca", type=float, default=None)
    ap.add_argument("--order", choices=("membrane", "flow"), default="membrane")
    ap.add_argument("--flow", choices=("lu", "schur-amg", "pencil"), default="lu")
    ap.add_argument("--inner-rtol", type=float, default=None, help="--flow pencil: an inner FGMRES on "
                    "the flow group to this tolerance (default: one application)")
    ap.add_argument("--u-amg", action="store_true", help="--flow pencil: A by one BoomerAMG V-cycle "
                    "(strong threshold 0.5) instead of LU")
    ap.add_argument("--membrane", choices=("lu", "mpc", "split-lu", "mg"), default="lu",
                    help="the membrane group by LU, or (mpc) as a multiplicative fieldsplit: (φ, ω, g) by "
                    "femvesicle.precond.MembranePC, (c, ω_c, b̃) by LU; split-lu: the split of "
                    "--membrane-groups with LU blocks")
    ap.add_argument("--symmetric", action="store_true",
                    help="--membrane split-lu or mpc: the membrane group's split symmetric multiplicative "
                    "(a forward and a backward sweep)")
    ap.add_argument("--membrane-groups", default="phi,omega,g|c,omega_c,b",
                    help="--membrane split-lu: the two groups, multiplicative, first first")
    ap.add_argument("--membrane-rtol", type=float, default=None, help="--membrane mpc: an inner FGMRES on "
                    "the (φ, ω, g) block to this tolerance (default: one application)")
    ap.add_argument("--direct", action="store_true")
    ap.add_argument("--opts", default="", help="extra PETSc options, 'key=value ...' (no leading -)")
    a = ap.parse_args()
    comm = MPI.COMM_WORLD
    if comm.size > 1:
        sys.exit("serial only")
    h = a.h or (0.05 if a.dim == 2 else 0.25)
    eps = a.eps or (0.05 if a.dim == 2 else 0.125)
    cfg, step = first_jacobian(comm, a.dim, h, eps, a.dt, a.Ca)
    s = step.system
    A, b = s.A, s.b
    print(f"{a.dim}D h = {h}, eps = {eps}, dt = {a.dt}, Ca = {cfg.physics.Ca}: {A.getSize()[0]} dofs")

    opts = PETSc.Options()
    for pre in ("", "fieldsplit_membrane_", "fieldsplit_flow_"):
        opts[pre + "mat_mumps_icntl_14"] = 400
    if a.flow == "schur-amg":
        for k, v in SCHUR_AMG.items():
            opts["fieldsplit_flow_" + k] = v
    for kv in a.opts.split():
        k, _, v = kv.partition("=")
        opts[k] = v
    iss = field_index_sets(step.W)

    def indices(names):
        return np.sort(np.concatenate([iss[FIELDS.index(n)].getIndices() for n in names]))

    def IS(idx):
        return PETSc.IS().createGeneral(np.asarray(idx).astype(PETSc.IntType), comm=comm)

    ksp = PETSc.KSP().create(comm)
    ksp.setOperators(A)
    pc = ksp.getPC()
    if a.direct:
        ksp.setType("preonly")
        pc.setType("lu")
        pc.setFactorSolverType("mumps")
    else:
        ksp.setType("fgmres")
        ksp.setTolerances(rtol=1e-10, atol=1e-16, max_it=300)
        ksp.setGMRESRestart(300)
        pc.setType("fieldsplit")
        groups = {"membrane": MEMBRANE, "flow": FLOW}
        order = [a.order] + [g for g in groups if g != a.order]
        pc.setFieldSplitIS(*[(g, IS(indices(groups[g]))) for g in order])
        pc.setFieldSplitType(PETSc.PC.CompositeType.MULTIPLICATIVE)
        pc.setUp()
        for g, sub in zip(order, pc.getFieldSplitSubKSP()):
            sub.setOptionsPrefix(f"fieldsplit_{g}_")
            if g == "flow" and a.flow == "pencil":
                pencil_flow(sub, A, step, cfg, indices, IS, a.u_amg, comm, a.inner_rtol)
                continue
            if g == "membrane" and a.membrane == "mg":
                mg_membrane(sub, step, a.membrane_rtol)
                continue
            if g == "membrane" and a.membrane == "mpc":
                mpc_membrane(sub, step, cfg, iss, indices, IS, a.dt, a.membrane_rtol, a.symmetric)
                continue
            if g == "membrane" and a.membrane == "split-lu":
                first, second = (tuple(x.split(",")) for x in a.membrane_groups.split("|"))
                gm = indices(MEMBRANE)
                sub.setType("preonly")
                spc = sub.getPC()
                spc.setType("fieldsplit")
                spc.setFieldSplitIS(("m1", IS(np.searchsorted(gm, indices(first)))),
                                    ("m2", IS(np.searchsorted(gm, indices(second)))))
                spc.setFieldSplitType(PETSc.PC.CompositeType.SYMMETRIC_MULTIPLICATIVE if a.symmetric
                                      else PETSc.PC.CompositeType.MULTIPLICATIVE)
                spc.setUp()
                for k in spc.getFieldSplitSubKSP():
                    k.setType("preonly")
                    k.getPC().setType("lu")
                    k.getPC().setFactorSolverType("mumps")
                continue
            if g == "flow" and a.flow == "schur-amg":
                gf = indices(FLOW)
                u = np.searchsorted(gf, indices(("u",)))
                plam = np.searchsorted(gf, indices(("p", "lam")))
                sub.getPC().setType("fieldsplit")
                sub.getPC().setFieldSplitIS(("u", IS(u)), ("plam", IS(plam)))
            else:
                sub.setType("preonly")
                sub.getPC().setType("lu")
                sub.getPC().setFactorSolverType("mumps")
            sub.setFromOptions()
    ksp.setFromOptions()
    x = b.duplicate()
    t0 = time.perf_counter()
    ksp.solve(b, x)
    r = b.duplicate()
    A.mult(x, r)
    r.axpy(-1.0, b)
    label = "direct (MUMPS)" if a.direct else f"{a.order} first, flow {a.flow}"
    print(f"{label}: reason {ksp.getConvergedReason()}, {ksp.getIterationNumber()} iterations, "
          f"{time.perf_counter() - t0:.1f} s, relative residual {r.norm() / b.norm():.2e}")


def mg_membrane(sub, step, inner_rtol=None) -> None:
    """The whole membrane group (φ, ω, g, c, ω_c, b̃) by the monolithic multigrid
    femvesicle.precond.MembraneMG (one V-cycle, or an inner FGMRES to ``inner_rtol``)."""
    import ufl

    from femvesicle import precond

    opts = PETSc.Options()
    pre = "fieldsplit_membrane_"
    precond.set_defaults(pre, precond.MG)
    opts[pre + "ksp_type"] = "preonly" if inner_rtol is None else "fgmres"
    if inner_rtol is not None:
        opts[pre + "ksp_rtol"] = inner_rtol
    i = FIELDS.index("phi")
    mg = precond.MembraneMG(step.space, ufl.TrialFunctions(step.W)[i], ufl.TestFunctions(step.W)[i],
                            "cb_hierarchy_", subs=[FIELDS.index(f) for f in MEMBRANE])
    sub.setFromOptions()
    mg.configure(sub)
    print(f"membrane group: MembraneMG, {mg.levels} levels")


def mpc_membrane(sub, step, cfg, iss, indices, IS, dt, inner_rtol=None, symmetric=False) -> None:
    """The membrane group as a multiplicative fieldsplit: (φ, ω, g) by MembranePC (one
    application, or an inner FGMRES to ``inner_rtol``), then (c, ω_c, b̃) by MUMPS. The symbol's
    tension b̄ is Cs (c = −1 on the membrane)."""
    import ufl

    from femvesicle import precond

    gm = indices(MEMBRANE)
    pog, comp = indices(("phi", "omega", "g")), indices(("c", "omega_c", "b"))
    sub.setType("preonly")
    spc = sub.getPC()
    spc.setType("fieldsplit")
    spc.setFieldSplitIS(("pog", IS(np.searchsorted(gm, pog))), ("comp", IS(np.searchsorted(gm, comp))))
    spc.setFieldSplitType(PETSc.PC.CompositeType.SYMMETRIC_MULTIPLICATIVE if symmetric
                          else PETSc.PC.CompositeType.MULTIPLICATIVE)
    spc.setUp()
    k3, kc = spc.getFieldSplitSubKSP()
    kc.setType("preonly")
    kc.getPC().setType("lu")
    kc.getPC().setFactorSolverType("mumps")
    if inner_rtol is None:
        k3.setType("preonly")
    else:
        k3.setType("fgmres")
        k3.setTolerances(rtol=inner_rtol, max_it=300)
        k3.setGMRESRestart(300)
    local = [IS(np.searchsorted(pog, indices((f,)))) for f in ("phi", "omega", "g")]
    p, q = precond.symbol_coefficients(dt, cfg.physics, cfg.interface.eps_phi, cfg.physics.Cs)
    i = FIELDS.index("phi")
    ctx = precond.MembranePC(step.space, local, step.state.phi, ufl.TrialFunctions(step.W)[i],
                             ufl.TestFunctions(step.W)[i], lambda: (p, q), "mpc_", phi_dofs=iss[i])
    precond.attach(k3, ctx)


def pencil_flow(sub, A, step, cfg, indices, IS, u_amg, comm, inner_rtol=None) -> None:
    """The flow group as one application (``inner_rtol``: an inner FGMRES to that tolerance) of a
    lower Schur factorization (u | p̂, λ̂): A by LU (or
    one BoomerAMG V-cycle, strong threshold 0.5), the (p̂, λ̂) block by flow_schur.PencilSchur
    (c = 4, θ = 0.3, α = 1, block lower triangular with the exact S_λp; docs/implicit.md)."""
    import ufl
    from dolfinx import fem

    from flow_schur import PencilSchur, candidate, lower_schur, schur_terms

    gf = indices(FLOW)
    fl = IS(gf)
    iu, ipl = IS(np.searchsorted(gf, indices(("u",)))), IS(np.searchsorted(gf, indices(("p", "lam"))))
    terms = schur_terms(step.W, step.state.phi, cfg.physics, cfg.interface.eps_phi)

    def on_pl(form):
        M = step.space.matrix(fem.form(form * ufl.dx), step.system.bcs).createSubMatrix(fl, fl)
        return M.createSubMatrix(ipl, ipl)

    Jf = A.createSubMatrix(fl, fl)
    if inner_rtol is None:
        sub.setType("preonly")
    else:  # an inner FGMRES on the flow group to that relative tolerance
        sub.setType("fgmres")
        sub.setTolerances(rtol=inner_rtol, max_it=400)
        sub.setGMRESRestart(400)
    if u_amg:
        PETSc.Options()["amg_u_pc_hypre_boomeramg_strong_threshold"] = 0.5
    _, ks = lower_schur(sub.getPC(), iu, ipl, on_pl(-candidate("diag", terms, step.W.mesh.topology.dim)), u_amg)
    pl = indices(("p", "lam"))
    shell = PencilSchur(on_pl, terms, (IS(np.searchsorted(pl, indices(("p",)))),
                                       IS(np.searchsorted(pl, indices(("lam",))))), 4.0, 0.3, 1.0, 1.0, "lu", comm)
    shell.couple(Jf, iu, IS(np.searchsorted(gf, indices(("p",)))), IS(np.searchsorted(gf, indices(("lam",)))),
                 u_amg)
    ks.getPC().setType("python")
    ks.getPC().setPythonContext(shell)


if __name__ == "__main__":
    main()
