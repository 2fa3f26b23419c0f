"""femvesicle.precond: the membrane block preconditioners and the coupled multigrid (issue 12, docs/implicit.md).

The symbol bound of the three-factor Schur approximation, and that FGMRES with
MembranePC solves Step 1's system to the direct solution (φ to 1e-8 relative), with
and without the periodic constraints, on 1 and 2 ranks.
"""
from __future__ import annotations

import numpy as np
import pytest
import ufl
from mpi4py import MPI
from petsc4py import PETSc

from femvesicle import config, precond
from femvesicle.forms import energy as E
from femvesicle.initial import initial_state
from femvesicle.membrane import MembraneStep
from femvesicle.meshes.box import mesh_from_config
from femvesicle.solvers import field_index_sets


@pytest.mark.parametrize("p, q", [(0.0, 1e-8), (1e-5, 1e-8), (1e-2, 1e-8), (1.0, 0.0), (3e-4, 1e-4)])
def test_factor_coefficients_bound_the_symbol(p, q):
    """∏(1 + s_i x) ≥ 1 + p x² + q x³ for x ≥ 0 with equal x³ coefficients, and the ratio
    stays below 4 (bending-dominated) or 1 + a few (tension-dominated): the bound that
    makes Ŝ spectrally equivalent to S for constant coefficients."""
    s = precond.factor_coefficients(p, q)
    assert min(s) >= 0.0
    assert np.prod(s) == pytest.approx(q, rel=1e-9, abs=1e-300)
    x = np.logspace(-3, 9, 4000)
    prod = (1 + s[0] * x) * (1 + s[1] * x) * (1 + s[2] * x)
    ratio = prod / (1 + p * x**2 + q * x**3)
    assert ratio.min() >= 1.0 - 1e-12
    assert ratio.max() <= 4.0 + 1e-9


#: the coarse 2D box of these tests: ε = h = 0.1 at the membrane
COARSE = ["mesh.h_membrane=0.1", "mesh.h_bulk=0.25", "interface.eps_phi=0.1", "interface.eps_c=0.1"]


def membrane_system(boundary: str):
    cfg = config.load(overrides=COARSE + ["physics.flow='shear'", f"physics.boundary='{boundary}'", "time.dt=0.01"])
    mesh, _, ft = mesh_from_config(MPI.COMM_WORLD, cfg)
    st = initial_state(mesh, ft, cfg)
    step = MembraneStep(st, cfg)
    step.dt.value = 0.01
    step.tau.value = E.area_tension(step.area(), st.S0, cfg.physics.M_s)
    step._b()
    step.system.assemble_matrix()
    step.system.assemble_rhs()
    return cfg, st, step


@pytest.mark.mpi
@pytest.mark.parametrize("boundary", ["box_shear", "walls_periodic"])
def test_membrane_pc_solves_step1(boundary):
    """FGMRES + MembranePC to rtol 1e-12 reproduces MUMPS's φ to 1e-8 (relative to max |φ|)
    in few iterations (Ca = 36, Δt = 0.01, ε = h = 0.1: 17 measured serial, box_shear)."""
    cfg, st, step = membrane_system(boundary)
    s = step.system
    s.solve("membrane step (direct)")
    x_direct = s.x.copy()
    fields = field_index_sets(step.W)
    p, q = precond.symbol_coefficients(0.01, cfg.physics, cfg.interface.eps_phi, cfg.physics.Cs)
    ctx = precond.MembranePC(step.space, fields, st.phi, ufl.TrialFunctions(step.W)[0],
                             ufl.TestFunctions(step.W)[0], lambda: (p, q), "test_mpc_")
    ksp = PETSc.KSP().create(MPI.COMM_WORLD)
    ksp.setOperators(s.A)
    ksp.setType("fgmres")
    ksp.setGMRESRestart(100)
    ksp.setTolerances(rtol=1e-12, atol=0.0, max_it=100)
    precond.attach(ksp, ctx)
    x = s.x.duplicate()  # ghosted, the system's layout
    ksp.solve(s.b, x)
    assert ksp.getConvergedReason() > 0, ksp.getConvergedReason()
    assert ksp.getIterationNumber() <= 40
    step.space.finish(x)  # ghosts and (periodic) the slave values, as LinearSystem.solve does
    a, b = x.getSubVector(fields[0]), x_direct.getSubVector(fields[0])
    d = a.copy()
    d.axpy(-1.0, b)
    assert d.norm(PETSc.NormType.INFINITY) <= 1e-8 * b.norm(PETSc.NormType.INFINITY)
    # the preconditioner is not the identity: plain GMRES does not get there in as many iterations
    plain = PETSc.KSP().create(MPI.COMM_WORLD)
    plain.setOperators(s.A)
    plain.setType("gmres")
    plain.getPC().setType("jacobi")
    plain.setTolerances(rtol=1e-12, atol=0.0, max_it=ksp.getIterationNumber())
    y = s.A.createVecRight()
    plain.solve(s.b, y)
    assert plain.getConvergedReason() <= 0
    x.restoreSubVector(fields[0], a)
    x_direct.restoreSubVector(fields[0], b)
    for obj in (ksp, plain, x, y, x_direct, d):
        obj.destroy()
    step.destroy()


@pytest.mark.mpi
def test_membrane_step_block_solver_matches_direct():
    """solver.membrane = "block" in MembraneStep: five no-flow steps give the φ of "direct" to
    1e-8, with F non-increasing (the energy law of Step 1) and ∫φ conserved."""
    from femvesicle.membrane import relax

    from helpers import check_relaxation

    phis = {}
    base = COARSE + ["time.dt=0.01"]
    mesh, _, ft = mesh_from_config(MPI.COMM_WORLD, config.load(overrides=base))
    for mode in ("direct", "block"):
        cfg = config.load(overrides=base + [f"solver.membrane='{mode}'"])
        st = initial_state(mesh, ft, cfg)
        step = MembraneStep(st, cfg)
        energies = relax(st, cfg, 5, dt=0.01, step=step)
        check_relaxation(energies)
        if mode == "block":
            assert step.system.total.iterations <= 5 * 25  # 83 measured (1 and 2 ranks)
            assert step.pc.applications >= step.system.total.iterations  # the block PC did the solves
        phis[mode] = st.phi.x.array[: st.V.dofmap.index_map.size_local].copy()
        step.destroy()
    comm = MPI.COMM_WORLD
    diff = comm.allreduce(float(np.abs(phis["block"] - phis["direct"]).max(initial=0.0)), op=MPI.MAX)
    assert diff <= 1e-8


@pytest.mark.mpi
def test_failed_mass_solve_is_a_solver_error_and_equal_factors_are_built_once():
    """An inner mass solve that does not converge ends the solve with a SolverError naming it
    (petsc4py re-raises the python PC's exception as it is, so the step's retry logic sees
    it); with s₂ = s₃ (bending-dominated
    symbol, all q^{1/3}) H₂ = H₃ is one matrix and one AMG."""
    from femvesicle.solvers import SolverError, solve
    cfg, st, step = membrane_system("box_shear")
    s = step.system
    fields = field_index_sets(step.W)
    q = 1e-6
    ctx = precond.MembranePC(step.space, fields, st.phi, ufl.TrialFunctions(step.W)[0],
                             ufl.TestFunctions(step.W)[0], lambda: (0.0, q), "test_mpcfail_")
    opts = PETSc.Options()
    opts["test_mpcfail_mass_ksp_max_it"] = 1
    opts["test_mpcfail_mass_ksp_rtol"] = 1e-14
    ksp = PETSc.KSP().create(MPI.COMM_WORLD)
    ksp.setOperators(s.A)
    ksp.setType("fgmres")
    ksp.setTolerances(rtol=1e-12, atol=0.0, max_it=50)
    precond.attach(ksp, ctx)
    x = s.x.duplicate()
    try:
        with pytest.raises(SolverError, match="mass solve 'test_mpcfail_mass_' did not converge"):
            solve(ksp, s.b, x, "membrane step (block)")
        assert ctx.s == pytest.approx((q ** (1 / 3),) * 3)
        assert len(ctx.H) == 2 and len(ctx.ksp_H) == 2 and ctx._factor == [0, 1, 1]
    finally:
        for k in ("mass_ksp_max_it", "mass_ksp_rtol"):
            opts.delValue("test_mpcfail_" + k)
        ksp.destroy()
        x.destroy()
        step.system.destroy()


def mg_against_direct(over, check):
    """One Step 1 from the same state on one mesh with solver.membrane = "direct" and "mg";
    ``check(step, record)`` inspects the mg step. Returns (max |φ_mg − φ_direct|, max |φ_direct|)."""
    from femvesicle.membrane import MembraneStep

    mesh, _, ft = mesh_from_config(MPI.COMM_WORLD, config.load(overrides=over))
    phis = []
    for mode in ("direct", "mg"):
        cfg = config.load(overrides=over + [f"solver.membrane='{mode}'"])
        st = initial_state(mesh, ft, cfg)
        step = MembraneStep(st, cfg)
        rec = step.advance(0.01)
        if mode == "mg":
            check(step, rec)
        phis.append(st.phi.x.array.copy())
        step.destroy()
    n = st.phi.function_space.dofmap.index_map.size_local
    diff = MPI.COMM_WORLD.allreduce(np.abs(phis[1][:n] - phis[0][:n]).max(), op=MPI.MAX)
    return diff, MPI.COMM_WORLD.allreduce(np.abs(phis[0][:n]).max(), op=MPI.MAX)


@pytest.mark.mpi
@pytest.mark.parametrize("boundary", ["box_shear", "walls_periodic"])
@pytest.mark.parametrize("Ca", [36.0, 0.01])
def test_membrane_mg_step_matches_direct(boundary, Ca):
    """solver.membrane = "mg" (FGMRES + MembraneMG) gives MUMPS's φ to 1e-8 (relative to max |φ|),
    with and without the periodic constraints, at Ca = 36 and at Ca = 0.01, where MembranePC
    fails on fine meshes; few iterations (measured: 3 at Ca = 36 and 23–26 at 0.01 on one
    process, 8–9 and 26–28 on two, where the ILU is per process)."""
    over = COARSE + ["physics.flow='shear'", f"physics.boundary='{boundary}'", "time.dt=0.01", f"physics.Ca={Ca}"]

    def check(step, rec):
        assert step.mg.levels >= 2
        assert 0 < rec.iterations <= (15 if Ca > 1 else 50), rec.iterations

    diff, scale = mg_against_direct(over, check)
    assert diff <= 1e-8 * scale, diff / scale


@pytest.mark.mpi
def test_membrane_mg_p2_on_a_coarse_mesh():
    """With P2 fields MembraneMG starts with a P2 → P1 level (the interpolation), then the P1
    hierarchy; on a coarse mesh (h = ε = 0.1, Ca = 36) it gives MUMPS's φ to 1e-8. It is not
    robust on fine P2 meshes (docs/implicit.md): hence not the P2 default.

    The iteration count is bounded tightly on one process only (measured 3). On two it depends
    on the partition: 10–47 over 32 partitions of this mesh that SCOTCH made with its threads
    (the ILU(1) smoother alone, without the hierarchy: 40–42), 8 with the one it makes with one
    thread (femvesicle/__init__.py). Another SCOTCH may give another partition, so there the
    bound only asks for convergence well inside max_it (it does not tell the hierarchy from
    the smoother alone there); the finest level of the two-rank hierarchy, the P2 → P1
    prolongation, is checked exactly by test_membrane_mg_p2_level_is_exact_for_p1."""
    over = COARSE + ["physics.flow='shear'", "time.dt=0.01", "mesh.degree=2"]
    assert config.load(overrides=over).solver.membrane == "direct"
    bound = 5 if MPI.COMM_WORLD.size == 1 else 100

    def check(step, rec):
        assert step.mg.degree == 2 and step.mg.levels >= 2
        assert rec.iterations <= bound, rec.iterations

    diff, scale = mg_against_direct(over, check)
    assert diff <= 1e-8 * scale, diff / scale


@pytest.mark.mpi
def test_membrane_mg_p2_level_is_exact_for_p1():
    """The finest prolongation of the P2 hierarchy (P1 coarse dofs, the fields interlaced node
    by node → the P2 system's layout) reproduces a P1 function exactly in every field, on
    any partition: P (f ⊗ (1, 2, 3)) = (f, 2f, 3f) on P2 for f = 1 + x + 2y. In the walls'
    box (box_shear): without periodic constraints the system's layout is W's."""
    over = COARSE + ["physics.flow='shear'", "time.dt=0.01", "mesh.degree=2", "solver.membrane='mg'"]
    from dolfinx import fem as dfem

    cfg = config.load(overrides=over)
    mesh, _, ft = mesh_from_config(MPI.COMM_WORLD, cfg)
    step = MembraneStep(initial_state(mesh, ft, cfg), cfg)
    try:
        W, nf = step.W, step.W.num_sub_spaces
        V1 = dfem.FunctionSpace(mesh, ("P", 1))
        f1 = dfem.Function(V1)
        f1.interpolate(lambda x: 1 + x[0] + 2 * x[1])
        n1 = V1.dofmap.index_map.size_local
        top = step.mg.P[-1]
        assert top.getSizes()[1][0] == nf * n1
        v, y = top.createVecRight(), top.createVecLeft()
        coarse = np.zeros(nf * n1)
        for k in range(nf):
            coarse[k::nf] = (k + 1) * f1.x.array[:n1]
        v.setArray(coarse)
        top.mult(v, y)
        w = dfem.Function(W)
        for k in range(nf):
            wk = dfem.Function(W.sub(k).collapse()[0])
            wk.interpolate(lambda x, k=k: (k + 1) * (1 + x[0] + 2 * x[1]))
            w.sub(k).interpolate(wk)
        n = W.dofmap.index_map.size_local
        err = MPI.COMM_WORLD.allreduce(np.abs(y.getArray() - w.x.array[:n]).max(), op=MPI.MAX)
        assert err <= 1e-12, err
        v.destroy()
        y.destroy()
    finally:
        step.destroy()


def test_p2_smoother_default_is_not_inherited_by_a_later_p1_system():
    """The P2 hierarchy's ILU(1) on its finest level is an option of that level's number; a
    P1 system of the same prefix made later in the process (its finest level may have that
    number) does not inherit it, while a user's value of the same key is kept."""
    base = COARSE + ["physics.flow='shear'", "time.dt=0.01", "solver.membrane='mg'"]
    opts = PETSc.Options()

    def build(degree):
        cfg = config.load(overrides=base + [f"mesh.degree={degree}"])
        mesh, _, ft = mesh_from_config(MPI.COMM_WORLD, cfg)
        return MembraneStep(initial_state(mesh, ft, cfg), cfg)

    step = build(2)
    key = f"membrane_mg_levels_{step.mg.levels - 1}_sub_pc_factor_levels"
    assert opts.getInt(key) == 1
    step.destroy()
    step = build(1)
    try:
        assert not opts.hasName(key)
        opts.setValue(key, 2)  # the user's
        step.destroy()
        step = build(2)
        assert opts.getInt(key) == 2
        step.destroy()
        step = build(1)
        assert opts.getInt(key) == 2
    finally:
        step.destroy()
        opts.delValue(key)


def test_membrane_mg_refuses_mixed_elements():
    """MembraneMG needs one element for every field: a P2 × P1 space is refused by name."""
    from dolfinx import fem as dfem, mesh as dmesh
    from femvesicle.boundary import ConstrainedSpace
    msh = dmesh.create_unit_square(MPI.COMM_WORLD, 4, 4)
    el = ufl.MixedElement([ufl.FiniteElement("P", msh.ufl_cell(), 2), ufl.FiniteElement("P", msh.ufl_cell(), 1)])
    W = dfem.FunctionSpace(msh, el)
    with pytest.raises(ValueError, match="do not share one element"):
        precond.MembraneMG(ConstrainedSpace(W), ufl.TrialFunctions(W)[0], ufl.TestFunctions(W)[0], "test_mgmix_")


def coupled_mg_against_direct(over, dt):
    """One implicit coupled step from the same state on one mesh with solver.coupled = "direct"
    and "mg". Returns (the mg stepper's Record and Newton iterations, max |φ_mg − φ_direct|,
    max |u_mg − u_direct|, max |u_direct|), over all ranks."""
    from femvesicle.coupled import ImplicitCoupled

    comm = MPI.COMM_WORLD
    mesh, _, ft = mesh_from_config(comm, config.load(overrides=over))
    out = []
    for mode in ("direct", "mg"):
        cfg = config.load(overrides=over + [f"solver.coupled='{mode}'"])
        st = initial_state(mesh, ft, cfg)
        step = ImplicitCoupled(st, cfg)
        rec = step.advance(dt)
        n_u = st.u.function_space.dofmap.index_map.size_local * st.u.function_space.dofmap.index_map_bs
        out.append((rec, step.newton_its, st.phi.x.array[:st.phi.function_space.dofmap.index_map.size_local].copy(),
                    st.u.x.array[:n_u].copy(), step.mg.levels if step.mg is not None else 0))
        step.destroy()
    (_, _, phi_d, u_d, _), (rec, its, phi_m, u_m, levels) = out

    def mx(a):
        return comm.allreduce(float(np.abs(a).max(initial=0.0)), op=MPI.MAX)
    return rec, its, levels, mx(phi_m - phi_d), mx(u_m - u_d), mx(u_d)


COUPLED_OVER = COARSE + ["composition.a_ld=0.7", "solver.coupling='implicit'", "physics.flow='shear'"]


@pytest.mark.mpi
@pytest.mark.parametrize("boundary", ["box_shear", "walls_periodic"])
def test_coupled_mg_step_matches_direct(boundary):
    """solver.coupled = "mg" (Newton, FGMRES + CoupledMG on the whole coupled system) gives MUMPS's
    φ and u to 1e-8, with and without the periodic constraints, on 1 and 2 ranks, in few
    iterations per linear solve (two a Newton iteration: the step and the area column;
    measured 17–22 on one process, 26–27 on two; φ to 2·10⁻¹³, u to 4·10⁻¹² relative)."""
    rec, its, levels, dphi, du, u_max = coupled_mg_against_direct(
        COUPLED_OVER + [f"physics.boundary='{boundary}'"], 1e-3)
    assert levels >= 3  # the system, the node level, at least one aggregation level
    assert rec.iterations <= 45 * 2 * its, rec.iterations / (2 * its)
    assert dphi <= 1e-8, dphi
    assert du <= 1e-8 * u_max, du / u_max


def test_multigrid_survives_a_preconditioner_reset():
    """LinearSystem resets a preconditioner whose build failed (and redoes its analysis); a reset
    frees PCMG's levels and interpolations, and a PCMG solve without them aborts the process.
    The multigrid steps set them up again (LinearSystem.after_reset): Step 1 with
    solver.membrane = "mg" after a reset gives the φ of a step without one."""
    over = COARSE + ["physics.flow='shear'", "time.dt=0.01", "solver.membrane='mg'"]
    cfg = config.load(overrides=over)
    mesh, _, ft = mesh_from_config(MPI.COMM_WORLD, cfg)
    phis = []
    for reset in (False, True):
        st = initial_state(mesh, ft, cfg)
        step = MembraneStep(st, cfg)
        step.advance(0.01)
        if reset:
            step.system._reset_pc()
        rec = step.advance(0.01)
        assert 0 < rec.iterations <= 15
        phis.append(st.phi.x.array.copy())
        step.destroy()
    assert np.abs(phis[1] - phis[0]).max() <= 1e-9


@pytest.mark.mpi
@pytest.mark.parametrize("vdeg", [1, 2])
def test_coupled_mg_coarse_correction_is_galerkin(vdeg):
    """One V-cycle of CoupledMG with no smoothing is the Galerkin coarse correction: its residual
    r = b − J x is orthogonal to the coarse space, Pᵀ r = 0 (P the product of the prolongations,
    the coarsest solve exact). With every field on the node element (P1–P1) the node transfer
    was square, and PETSc restricts by a square P itself, not by Pᵀ: the residual was then 27 %
    of b and not orthogonal (2D h = ε = 0.05); the transfer is now composed into the next
    prolongation, and a square P gets its transpose as the restriction."""
    from femvesicle.coupled import ImplicitCoupled
    from femvesicle.forms.coupled import FIELDS

    comm = MPI.COMM_WORLD
    cfg = config.load(overrides=COUPLED_OVER + ["physics.boundary='walls_periodic'", f"mesh.velocity_degree={vdeg}"])
    mesh, _, ft = mesh_from_config(comm, cfg)
    st = initial_state(mesh, ft, cfg)
    step = ImplicitCoupled(st, cfg)
    s = step.system
    step.linearize(0.01)
    A, b = s.A, s.b
    mg = precond.CoupledMG(step.space, FIELDS.index("p"), "test_cmg_hierarchy_")
    assert all(P.getSize()[0] != P.getSize()[1] for P in mg.P)  # no level only renumbers
    opts = PETSc.Options()
    for k, v in {"ksp_type": "richardson", "ksp_max_it": 1, "ksp_norm_type": "none", "pc_mg_galerkin": "both",
                 "mg_levels_ksp_type": "richardson", "mg_levels_ksp_max_it": 0, "mg_coarse_ksp_type": "preonly",
                 "mg_coarse_pc_type": "lu", "mg_coarse_pc_factor_mat_solver_type": "mumps"}.items():
        opts["test_cmg_" + k] = v
    ksp = PETSc.KSP().create(comm)
    ksp.setOptionsPrefix("test_cmg_")
    ksp.setOperators(A)
    mg.configure(ksp)
    x = b.duplicate()
    ksp.solve(b, x)
    r = b.duplicate()
    A.mult(x, r)
    r.axpy(-1.0, b)
    P = mg.P[0]
    for Q in mg.P[1:]:
        P = Q.matMult(P)
    Ptr, Ptb = P.createVecRight(), P.createVecRight()
    P.multTranspose(r, Ptr)
    P.multTranspose(b, Ptb)
    assert Ptr.norm() <= 1e-9 * Ptb.norm(), Ptr.norm() / Ptb.norm()
    for k in list(opts.getAll()):
        if k.startswith("test_cmg_"):
            opts.delValue(k)
    ksp.destroy()
    mg.destroy()
    step.destroy()


@pytest.mark.mpi
def test_coupled_mg_step_p1_velocity_3d():
    """solver.coupled = "mg" on the P1–P1 system (mesh.velocity_degree = 1), the small 3D shear
    box at h = 0.25, ε = 0.125, the first step from the profile (Δt = 10⁻⁵, as time.dt = "auto"
    takes it; at 10⁻³ Newton diverges from that profile on this mesh, test_coupled.py): MUMPS's φ
    and u to 1e-8, and few iterations a linear solve (10.5 measured on one process; φ to 10⁻¹³,
    u to 8·10⁻¹⁰ relative). Before the restriction fix the multigrid
    did not converge on this system (0.77 after 300 iterations at h = 0.2, Δt = 0.02)."""
    over = ["mesh.dim=3", "mesh.half_lengths=[1.2, 1.0, 1.0]", "vesicle.axes=[0.6, 0.45, 0.45]",
            "mesh.h_membrane=0.25", "mesh.h_bulk=0.5", "mesh.band_width=0.25", "interface.eps_phi=0.125",
            "interface.eps_c=0.125", "solver.coupling='implicit'", "physics.flow='shear'",
            "physics.boundary='walls_periodic'", "mesh.velocity_degree=1"]
    rec, its, levels, dphi, du, u_max = coupled_mg_against_direct(over, 1e-5)
    assert levels >= 2
    assert rec.iterations <= 25 * 2 * its, rec.iterations / (2 * its)
    assert dphi <= 1e-8, dphi
    assert du <= 1e-8 * u_max, du / u_max
