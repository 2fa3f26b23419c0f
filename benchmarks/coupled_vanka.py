"""CoupledMG on the P1–P1 coupled system with a vertex-star Vanka smoother: a prototype
(docs/implicit.md, "The P1–P1 velocity", issue 12). Serial.

    .venv/bin/python benchmarks/coupled_vanka.py [--dim 2|3] [--h H] [--eps EPS] [--dt DT] [--Ca CA]
        [--alone] [--c-threshold 1e-8] [--opts "k=v ..."]

The first Newton Jacobian of benchmarks/coupled_blocks.py (u in P1, mesh.velocity_degree = 1)
solved by FGMRES (rtol 10⁻¹⁰, 300 iterations at most) with CoupledMG (precond.COUPLED_MG, its
options under ``cmg_``) whose level smoothers are PCASM with one patch per vertex (node): every
field at the vertex and all but p̂ and λ̂ at its neighbours in the graph of the φ rows, one LU
each. c and ω_c are left out of the patches at vertices whose c diagonal is below
``--c-threshold`` of its largest (ζ = 0 away from the membrane makes those rows of a patch
singular). ``--alone``: the patches as the only preconditioner. Prints the residual every 10
iterations, then the iterations, seconds and the true relative residual.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from coupled_blocks import first_jacobian
from femvesicle import precond
from femvesicle.forms.coupled import FIELDS


def fine_nodes(W):
    """(node, field) of every owned dof of the mixed space W, all fields P1 (vector fields by
    component): node = the dof's index in its collapsed component space."""
    n = W.dofmap.index_map.size_local
    node, field = np.full(n, -1), np.full(n, -1)
    comps = []
    for k in range(W.num_sub_spaces):
        sub = W.sub(k)
        comps += [sub.sub(j) for j in range(sub.num_sub_spaces)] if sub.num_sub_spaces else [sub]
    for f, sub in enumerate(comps):
        Vf, mf = sub.collapse()
        mf = np.asarray(mf)[:Vf.dofmap.index_map.size_local]
        node[mf], field[mf] = np.arange(len(mf)), f
    if np.any(node < 0):
        raise ValueError("a dof is on no P1 component: u must be P1 (--velocity-degree 1)")
    return node, field


def patches(A: PETSc.Mat, node, field, dim: int, c_threshold: float) -> list[PETSc.IS]:
    """One index set per node (docstring of the module)."""
    p, lam = dim, FIELDS.index("lam") + dim - 1
    phi, c = FIELDS.index("phi") + dim - 1, FIELDS.index("c") + dim - 1
    ai, aj, _ = A.getValuesCSR()
    nn = int(node.max()) + 1
    dofs_of = [[] for _ in range(nn)]
    for i, v in enumerate(node):
        dofs_of[v].append(i)
    nbr = [set() for _ in range(nn)]
    for i in np.nonzero(field == phi)[0]:
        cols = aj[ai[i]:ai[i + 1]]
        nbr[node[i]].update(int(node[j]) for j in cols if field[j] == phi)
    diag = np.abs(A.getDiagonal().getArray())
    dc = np.zeros(nn)
    sel = np.nonzero(field == c)[0]
    dc[node[sel]] = diag[sel]
    on = dc > c_threshold * dc.max()

    def keep(i, centre):
        return (field[i] not in (c, c + 1) or on[node[i]]) and (centre or field[i] not in (p, lam))

    out = []
    for v in range(nn):
        idx = [i for i in dofs_of[v] if keep(i, True)]
        idx += [i for w in nbr[v] if w != v for i in dofs_of[w] if keep(i, False)]
        out.append(PETSc.IS().createGeneral(np.array(sorted(idx), dtype=PETSc.IntType), comm=PETSc.COMM_SELF))
    return out


def vanka(pc: PETSc.PC, A: PETSc.Mat, iss: list[PETSc.IS]) -> None:
    pc.reset()
    pc.setOperators(A, A)
    pc.setType(PETSc.PC.Type.ASM)
    pc.setASMLocalSubdomains(len(iss), iss, None)
    pc.setASMType(PETSc.PC.ASMType.BASIC)
    pc.setUp()
    for sub in pc.getASMSubKSP():
        sub.setType("preonly")
        sub.getPC().setType("lu")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dim", type=int, default=2)
    ap.add_argument("--h", type=float, default=None, help="h_membrane (2D 0.05, 3D 0.25)")
    ap.add_argument("--eps", type=float, default=None, help="eps_phi = eps_c (2D 0.05, 3D 0.125)")
    ap.add_argument("--dt", type=float, default=0.02)
    ap.add_argument("--Ca", type=float, default=None)
    ap.add_argument("--alone", action="store_true", help="the Vanka patches alone, no multigrid")
    ap.add_argument("--c-threshold", type=float, default=1e-8)
    ap.add_argument("--opts", default="", help="extra PETSc options, 'key=value ...' (no leading -)")
    a = ap.parse_args()
    comm = MPI.COMM_WORLD
    if comm.size > 1:
        raise SystemExit("coupled_vanka.py is serial (its patches are built from the local matrix)")
    opts = PETSc.Options()
    precond.set_defaults("cmg_", {**precond.COUPLED_MG, "ksp_rtol": 1e-10, "ksp_atol": 1e-14})
    for kv in a.opts.split():
        k, _, v = kv.partition("=")
        opts[k] = v
    h = a.h or (0.05 if a.dim == 2 else 0.25)
    eps = a.eps or (0.05 if a.dim == 2 else 0.125)
    cfg, step = first_jacobian(comm, a.dim, h, eps, a.dt, a.Ca, velocity_degree=1)
    A, b = step.system.A, step.system.b
    t0 = time.perf_counter()
    node, field = fine_nodes(step.W)
    ksp = PETSc.KSP().create(comm)
    ksp.setOptionsPrefix("cmg_")
    ksp.setOperators(A)
    mg = None
    if a.alone:
        ksp.setType("fgmres")
        ksp.setGMRESRestart(100)
        ksp.setTolerances(rtol=1e-10, atol=1e-14, max_it=300)
        vanka(ksp.getPC(), A, patches(A, node, field, a.dim, a.c_threshold))
    else:
        mg = precond.CoupledMG(step.space, FIELDS.index("p"), "cmg_hierarchy_")
        mg.configure(ksp)
        ksp.setUp()
        pc = ksp.getPC()
        for level in range(1, pc.getMGLevels()):
            sm = pc.getMGSmoother(level)
            Al = sm.getOperators()[0]
            n = Al.getSize()[0]
            lnode, lfield = (node, field) if level == pc.getMGLevels() - 1 else (np.arange(n) // mg.fields,
                                                                                np.arange(n) % mg.fields)
            vanka(sm.getPC(), Al, patches(Al, lnode, lfield, a.dim, a.c_threshold))
            sm.setOperators(Al, Al)
            sm.setUp()
    ksp.setMonitor(lambda k, i, r: print(f"  {i:4d} {r:.3e}", flush=True) if i % 10 == 0 else None)
    t_setup = time.perf_counter() - t0
    x = b.duplicate()
    t0 = time.perf_counter()
    ksp.solve(b, x)
    sec = time.perf_counter() - t0
    r = b.duplicate()
    A.mult(x, r)
    r.axpy(-1.0, b)
    print(f"{a.dim}D h = {h}, eps = {eps}, dt = {a.dt}, Ca = {cfg.physics.Ca}: {A.getSize()[0]} dofs, "
          f"{'Vanka alone' if a.alone else f'CoupledMG, {mg.levels} levels, Vanka smoothers'}: reason "
          f"{ksp.getConvergedReason()}, {ksp.getIterationNumber()} iterations, set-up {t_setup:.1f} s, solve "
          f"{sec:.1f} s, relative residual {r.norm() / b.norm():.1e}")


if __name__ == "__main__":
    main()
