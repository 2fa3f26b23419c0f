"""Seconds per coupled step, split by sub-step, with DOFs and Krylov iterations.

    python benchmarks/coupled_step.py [--dim 2|3] [--steps N] [--h H] [--mu-ratio R]
                                      [--boundary walls_periodic] [--fluid direct]
    python benchmarks/coupled_step.py --config configs/sec32_d070_small.toml [--steps N]
    python benchmarks/coupled_step.py --coupling implicit --config configs/shear_2d.toml --eps 0.05 --h 0.025
    python benchmarks/coupled_step.py --coupling implicit --small3d --h 0.25 --eps 0.125 [--dt DT]
                                      [--coupled anderson|iterative|direct|mg]
    mpirun -n 2 python benchmarks/coupled_step.py --dim 3

Both modes also print the "unit" of issue 12 — one P1 Poisson solve (CG +
BoomerAMG, rtol 1e-8, assembly included) on the same mesh in the same process —
the step in units, and the peak resident memory (max over ranks).

``--coupling implicit``: the implicit coupled step (femvesicle.coupled) with the
solver.coupled of ``--coupled`` (default: the config's, "anderson" unless set); the
state's t and step advance as in a run (the first-iterate predictor reads them); the first step, from the analytic
profile, is taken at Δt = 10⁻⁵ (as time.dt = "auto" does), Δt then grows 1.5× a step
up to ``--dt`` (untimed: a jump to 5·10⁻³ from the profile makes Newton diverge),
then ``--steps`` steps at ``--dt`` are timed: seconds, Newton iterations, GMRES iterations
and LU factorizations per step (anderson: "Newton its" are its iterations, one LU
application each).

Prints one table (rank 0). Times are wall-clock maxima over ranks, averaged over
the steps after the first (which includes JIT, first factorizations and AMG set-ups);
"KSP its" is the mean over all steps. The last line gives the ũ matrix assemblies
and preconditioner builds (several with --mu-ratio ≠ 1: the lagged preconditioner).
Other users' processes on the machine inflate the times: compare runs made together.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from mpi4py import MPI

from femvesicle import config
from femvesicle.initial import initial_state
from femvesicle.io import quiet_jit_logging
from femvesicle.meshes.box import mesh_from_config
from femvesicle.stepper import Coupled


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dim", type=int, default=2)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--h", type=float, default=None)
    ap.add_argument("--iterative", action="store_true", help="iterative membrane/composition solvers")
    ap.add_argument("--mu-ratio", type=float, default=None, help="physics.mu_ratio (viscosity contrast)")
    ap.add_argument("--boundary", default=None, help="physics.boundary")
    ap.add_argument("--fluid", default=None, help="solver.fluid (iterative or direct)")
    ap.add_argument("--coupling", choices=("split", "implicit"), default="split")
    ap.add_argument("--coupled", choices=("anderson", "iterative", "direct", "mg"), default=None,
                    help="implicit: solver.coupled (default: the config's)")
    ap.add_argument("--small3d", action="store_true", help="the small 3D shear box of tests/test_coupled.py "
                    "(box [1.2, 1, 1], axes [0.6, 0.45, 0.45], h_bulk max(0.5, 2h), band 0.25)")
    ap.add_argument("--eps", type=float, default=None, help="eps_phi = eps_c (default: the config's)")
    ap.add_argument("--dt", type=float, default=None, help="implicit: the timed steps' dt (default 0.005)")
    ap.add_argument("--config", default=None, help="a TOML config instead of the built-in set-up "
                    "(--dim and the box are then the config's; --h and --eps still apply)")
    args = ap.parse_args()
    quiet_jit_logging()
    comm = MPI.COMM_WORLD
    if args.config:
        over = []
    else:
        h = args.h or (0.025 if args.dim == 2 and not args.small3d else 0.1)
        over = [f"mesh.dim={args.dim}", f"mesh.h_membrane={h}", "physics.flow='shear'", "time.dt=0.0005"]
        if args.small3d:
            over = ["mesh.dim=3", f"mesh.h_membrane={h}", "physics.flow='shear'", "mesh.half_lengths=[1.2,1.0,1.0]",
                    "vesicle.axes=[0.6,0.45,0.45]", f"mesh.h_bulk={max(0.5, 2 * h)}", "mesh.band_width=0.25"]
        elif args.dim == 3:
            over += ["mesh.half_lengths=[1.6,1.2,1.2]", "mesh.h_bulk=0.4", "mesh.band_width=0.15"]
    if args.iterative:
        over += ["solver.membrane='iterative'", "solver.composition='iterative'"]
    if args.mu_ratio is not None:
        over += [f"physics.mu_ratio={args.mu_ratio}"]
    if args.boundary:
        over += [f"physics.boundary='{args.boundary}'"]
    if args.fluid:
        over += [f"solver.fluid='{args.fluid}'"]
    if args.config and args.h:
        over += [f"mesh.h_membrane={args.h}"]
    if args.eps:
        over += [f"interface.eps_phi={args.eps}", f"interface.eps_c={args.eps}"]
    if args.coupling == "implicit":
        over += ["solver.coupling='implicit'", "physics.boundary='walls_periodic'"]
        if args.coupled:
            over += [f"solver.coupled='{args.coupled}'"]
    cfg = config.load(args.config, overrides=over)
    h, dim = cfg.mesh.h_membrane, cfg.mesh.dim
    mesh, _, ft = mesh_from_config(comm, cfg)
    st = initial_state(mesh, ft, cfg)
    unit = poisson_unit(mesh)
    if args.coupling == "implicit":
        return implicit(st, cfg, args.steps, args.dt or 0.005, unit)
    steps = Coupled(st, cfg)
    parts = {
        "membrane": lambda: steps.membrane.advance(cfg.time.dt),
        "composition": lambda: steps.composition.advance(cfg.time.dt),
        "velocity": lambda: steps.fluid.tentative_velocity(cfg.time.dt),
        "pressure": lambda: steps.fluid.pressure_correction(cfg.time.dt),
        "update": lambda: steps.fluid.velocity_update(cfg.time.dt),
        "inextensibility": lambda: steps.inextensibility.advance(),
    }
    times = {k: [] for k in parts}
    its = {k: [] for k in parts}
    for n in range(args.steps):
        for k, f in parts.items():
            comm.barrier()
            t0 = time.perf_counter()
            f()
            times[k].append(comm.allreduce(time.perf_counter() - t0, op=MPI.MAX))
        steps.fluid.phi_P.x.array[:] = st.phi.x.array
        fl = steps.fluid
        for k, system in (("velocity", fl.velocity), ("pressure", fl.pressure), ("update", fl.update),
                          ("inextensibility", steps.inextensibility.system),
                          ("composition", steps.composition.system)):
            its[k].append(system.last.iterations)
    ndof = {"phase field (P%d)" % cfg.mesh.degree: st.V.dofmap.index_map.size_global,
            "u (P2 vector)": st.Vu.dofmap.index_map.size_global * st.dim,
            "p (P1)": st.Vp.dofmap.index_map.size_global}
    if comm.rank == 0:
        print(f"coupled step, {dim}D, {comm.size} rank(s), h_membrane {h}, "
              f"{mesh.topology.index_map(dim).size_global} cells; {cfg.physics.boundary}, "
              f"mu_ratio {cfg.physics.mu_ratio:g}, solver.fluid {cfg.solver.fluid}")
        for k, v in ndof.items():
            print(f"  dofs {k:22s} {v}")
        total = 0.0
        print(f"  {'sub-step':16s} {'s/step':>9s} {'KSP its':>8s}")
        for k in parts:
            s = float(np.mean(times[k][1:])) if len(times[k]) > 1 else times[k][0]
            total += s
            it = f"{np.mean(its[k]):.1f}" if its[k] else "direct"
            print(f"  {k:16s} {s:9.4f} {it:>8s}")
        print(f"  {'total':16s} {total:9.4f}")
        fl = steps.fluid
        print(f"  velocity matrix: {fl.velocity.assemblies} assemblies, "
              f"{fl.velocity.lag.setups} preconditioner builds in {args.steps} steps")
    report_units(comm, total if comm.rank == 0 else None, unit)


def poisson_unit(mesh, repeat: int = 2) -> float:
    """Seconds of one P1 Poisson solve on ``mesh`` (−Δu = 1, u = 0 on the boundary; CG +
    BoomerAMG, rtol 1e-8; assembly, set-up and solve), the best of ``repeat`` (the
    first includes the JIT), max over ranks."""
    import ufl
    from dolfinx import fem
    import dolfinx.fem.petsc as fp
    from dolfinx import mesh as dmesh
    from petsc4py import PETSc

    comm = mesh.comm
    V = fem.FunctionSpace(mesh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    tdim = mesh.topology.dim
    mesh.topology.create_connectivity(tdim - 1, tdim)
    facets = dmesh.exterior_facet_indices(mesh.topology)
    bc = fem.dirichletbc(PETSc.ScalarType(0), fem.locate_dofs_topological(V, tdim - 1, facets), V)
    a = fem.form(ufl.inner(ufl.grad(u), ufl.grad(v)) * ufl.dx)
    L = fem.form(v * ufl.dx)
    best = float("inf")
    for _ in range(repeat):
        comm.barrier()
        t0 = time.perf_counter()
        A = fp.assemble_matrix(a, bcs=[bc])
        A.assemble()
        b = fp.assemble_vector(L)
        fp.apply_lifting(b, [a], [[bc]])
        b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        fp.set_bc(b, [bc])
        ksp = PETSc.KSP().create(comm)
        ksp.setOperators(A)
        ksp.setType("cg")
        ksp.setTolerances(rtol=1e-8)
        ksp.getPC().setType("hypre")
        x = b.duplicate()
        ksp.solve(b, x)
        if ksp.getConvergedReason() <= 0:
            raise RuntimeError(f"Poisson unit: CG did not converge ({ksp.getConvergedReason()})")
        best = min(best, comm.allreduce(time.perf_counter() - t0, op=MPI.MAX))
        for obj in (ksp, A, b, x):
            obj.destroy()
    return best


def peak_rss_gb(comm) -> float:
    """Peak resident set size, max over ranks (GB)."""
    import resource

    return comm.allreduce(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, op=MPI.MAX) / 1e6


def report_units(comm, step_seconds, unit: float) -> None:
    peak = peak_rss_gb(comm)
    if comm.rank == 0:
        print(f"  Poisson unit (P1, CG + BoomerAMG, rtol 1e-8) {unit:.4f} s: the step is "
              f"{step_seconds / unit:.1f} units; peak RSS {peak:.2f} GB")


def implicit(st, cfg, nsteps: int, dt: float, unit: float) -> None:
    """Time ``nsteps`` implicit coupled steps at ``dt`` after an untimed ramp from 1e-5."""
    from femvesicle.coupled import ImplicitCoupled

    comm = st.comm
    step = ImplicitCoupled(st, cfg)
    warm = 1e-5
    def advance(h):
        rec = step.advance(h)
        st.t, st.step = st.t + h, st.step + 1  # as the run loop does
        return rec

    while warm < dt:  # Δt grows by at most 1.5× a step, as time.dt = "auto" lets it (untimed)
        advance(warm)
        warm *= 1.5
    rows = []
    for _ in range(nsteps):
        comm.barrier()
        t0 = time.perf_counter()
        rec = advance(dt)
        rows.append((comm.allreduce(time.perf_counter() - t0, op=MPI.MAX), step.newton_its, rec.iterations,
                     rec.factorizations))
    r = np.array(rows, dtype=float)
    mesh = st.mesh
    if comm.rank == 0:
        print(f"implicit coupled step, {st.dim}D, {comm.size} rank(s), h_membrane {cfg.mesh.h_membrane}, "
              f"eps {cfg.interface.eps_phi}, {mesh.topology.index_map(st.dim).size_global} cells, dt {dt:g}; "
              f"{step.W.dofmap.index_map.size_global} dofs (P1 {st.V.dofmap.index_map.size_global}), "
              f"solver.coupled = {step.mode}")
        print(f"  per step (mean of {nsteps}): {r[:, 0].mean():.2f} s, {r[:, 1].mean():.1f} Newton its, "
              f"{r[:, 2].mean():.1f} GMRES its (composition included), {r[:, 3].mean():.1f} factorizations")
    report_units(comm, r[:, 0].mean() if comm.rank == 0 else None, unit)
    step.destroy()


if __name__ == "__main__":
    main()
