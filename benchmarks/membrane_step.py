"""Cost of the membrane step: the linearized one-solve step (MembraneStep, direct and
iterative) against Newton + MUMPS on the un-linearized residual (the style of dolfinx's
Cahn–Hilliard demo: NonlinearProblem + NewtonSolver), same mesh, same Δt, same start.

    .venv/bin/python benchmarks/membrane_step.py [--steps N] [--dim 2 3] [--dt DT]

The Newton residual is Step 1 with f'(φⁿ⁺¹), f''(φⁿ⁺¹) instead of their Taylor
expansions about φⁿ; m(φⁿ), κ(cⁿ), bⁿ stay explicit as in the scheme.
Meshes: the default ellipse box (2D, h_membrane = 0.025) and a coarse ellipsoid
box (3D, [−1.5, 1.5]³, h_membrane = 0.1, h_bulk = 0.4).
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np
import ufl
from dolfinx import fem
from dolfinx.nls.petsc import NewtonSolver
from mpi4py import MPI
from petsc4py import PETSc

import dolfinx.fem.petsc  # noqa: F401
from femvesicle import config, geometry
from femvesicle.forms import energy as E
from femvesicle.forms.membrane import bending_variation
from femvesicle.membrane import MembraneStep
from femvesicle.initial import set_reference_area
from femvesicle.meshes.box import mesh_from_config
from femvesicle.solvers import DIRECT
from femvesicle.state import State, solve_mass


def initial_state(cfg):
    msh, _, ft = mesh_from_config(MPI.COMM_WORLD, cfg)
    st = State.on_mesh(msh, ft)
    eps, dim = cfg.interface.eps_phi, cfg.mesh.dim
    st.phi.interpolate(lambda x: np.tanh(-geometry.signed_distance(x, cfg.vesicle, dim) / (math.sqrt(2) * eps)))
    st.c.x.array[:] = -1.0
    solve_mass(E.omega_rhs(st.phi, ufl.TestFunction(st.V), eps), st.V, st.omega)
    set_reference_area(st, cfg)
    return st


class NewtonMembrane:
    """Step 1 with f', f'' at φⁿ⁺¹, solved by dolfinx's NewtonSolver (MUMPS LU each iteration)."""

    def __init__(self, state, cfg, ref: MembraneStep):
        p, eps, eta = cfg.physics, cfg.interface.eps_phi, E.ETA
        self.state, self.ref = state, ref
        W = ref.W
        self.w = fem.Function(W)
        phi, om, g = ufl.split(self.w)
        v, q, r = ufl.TestFunctions(W)
        phi_n, c_n, u_n = state.phi, state.c, state.u
        grad, inner, dx = ufl.grad, ufl.inner, ufl.dx
        m, dt = E.mobility(phi_n), ref.dt
        b_t = ref._b.out  # b̃ⁿ (projected), shared with the linear step
        b = b_t + ref.tau
        # the linear step's rows with f'(φ), f''(φ) at the unknown φ: the same definitions
        F = ((phi - phi_n) * v + dt / p.Pe * m * inner(grad(g), grad(v)) + dt * ufl.div(phi_n * u_n) * v) * dx
        F += (om * q - E.omega_rhs(phi, q, eps, eta)) * dx
        F += (g * r - b * om * r - bending_variation(phi, om, c_n, r, p, eps, eta)
              + eta * eps * inner(grad(b_t), grad(phi_n)) * r) * dx
        self.problem = fem.petsc.NonlinearProblem(F, self.w)
        self.solver = NewtonSolver(MPI.COMM_WORLD, self.problem)
        self.solver.convergence_criterion = "incremental"
        self.solver.rtol = 1e-8
        ksp = self.solver.krylov_solver
        ksp.setOptionsPrefix("newton_")
        opts = PETSc.Options()
        for key, val in DIRECT.items():
            opts.setValue("newton_" + key, val)
        ksp.setFromOptions()

    def advance(self, dt):
        ref, s = self.ref, self.state
        ref.dt.value = dt
        ref.tau.value = E.area_tension(ref.area(), s.S0, ref.cfg.physics.M_s)
        ref._b()
        sys = ref.system
        sys.gather(self.w)  # initial guess: the last step
        its, ok = self.solver.solve(self.w)
        assert ok
        self.w.x.scatter_forward()
        sys.store(self.w)
        return its


def run(dim, steps, dt):
    if dim == 2:
        cfg = config.from_dict({"mesh": {"dim": 2, "h_membrane": 0.025}, "time": {"dt": dt}})
    else:
        cfg = config.from_dict({"mesh": {"dim": 3, "h_membrane": 0.1, "h_bulk": 0.4, "half_lengths": [1.5] * 3},
                                "time": {"dt": dt}})
    comm = MPI.COMM_WORLD
    out = {}
    phis = {}
    for name in ("direct", "iterative", "newton"):
        st = initial_state(cfg)
        solver = "iterative" if name == "iterative" else "direct"
        step = MembraneStep(st, cfg.replace(solver={"membrane": solver}))
        runner = NewtonMembrane(st, cfg, step) if name == "newton" else step
        ndofs = step.W.dofmap.index_map.size_global
        times, its = [], []
        for _ in range(steps):
            comm.barrier()
            t0 = time.perf_counter()
            n = runner.advance(dt)
            times.append(time.perf_counter() - t0)
            its.append(n if name == "newton" else step.system.last.iterations)
        out[name] = (np.mean(times[1:]) if steps > 1 else times[0], its, step.system.lag.setups)
        phis[name] = st.phi.x.array.copy()
    diff = comm.allreduce(float(np.abs(phis["direct"] - phis["newton"]).max()), op=MPI.MAX)
    if comm.rank == 0:
        print(f"\n{dim}D, {ndofs} dofs (P1^3), dt = {dt:g}, {steps} steps, {comm.size} rank(s)")
        d = out["direct"][0]
        for name, (t, its, nf) in out.items():
            extra = {"direct": "", "iterative": f"  GMRES its {its}, {nf} factorizations",
                     "newton": f"  Newton its {its}"}[name]
            print(f"  {name:9s} {t:8.3f} s/step   ratio to linear direct {t / d:5.2f}{extra}")
        print(f"  max |phi_linear - phi_newton| after {steps} steps: {diff:.2e}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--dt", type=float, default=1e-2)
    ap.add_argument("--dim", type=int, nargs="+", default=[2, 3])
    a = ap.parse_args()
    for dim in a.dim:
        run(dim, a.steps, a.dt)


if __name__ == "__main__":
    main()
