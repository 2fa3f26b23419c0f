"""Block preconditioners built from a system's field index sets (issue 12, docs/implicit.md,
"The membrane block").

:class:`MembranePC` — the membrane system (φ, ω, g), sixth order. With the blocks of
the matrix J (rows φ, ω, g; J₀₁ = J₁₂ = 0 as in Step 1 and the coupled step),

    J₀₀ φ           + J₀₂ g = r₀        (M φ + Δt/Pe K_m g: the Cahn–Hilliard row)
    J₁₀ φ + J₁₁ ω           = r₁        (M ω − η(M_f''/ε + εK) φ)
    J₂₀ φ + J₂₁ ω + J₂₂ g   = r₂        (M g − (b M + η/Ca (K_κ + M_κf''/ε²)) ω)

ω and g are eliminated exactly up to the mass solves J₁₁⁻¹, J₂₂⁻¹ (CG + Jacobi),
leaving the Schur complement on φ,

    S = J₀₀ − J₀₂ J₂₂⁻¹ (J₂₀ − J₂₁ J₁₁⁻¹ J₁₀),

a mass matrix plus a sixth-order operator on the membrane. Its symbol, with the
lower-order f'' terms dropped, is 1 + m(φ)(p x² + q x³) (x ~ |k|², m = (1 − φ²)² the
degenerate mobility, p = Δt η ε b̄/Pe from the tension, q = Δt η² ε κ̄/(Ca Pe) from
the bending). It is approximated by a product of three SPD mass-plus-stiffness
factors (after Praetorius & Voigt, SISC 37 (2015), for phase-field-crystal systems),

    Ŝ = H₁ M⁻¹ H₂ M⁻¹ H₃,   H₁ = M + s₁ K_m,   H₂,₃ = M + s₂,₃ K_w,   w = m^{1/4},

with s₁s₂s₃ = q and s₁s₂ + s₁s₃ + s₂s₃ ≥ p (``factor_coefficients``). Ŝ⁻¹ = H₃⁻¹ M H₂⁻¹ M
H₁⁻¹ is three BoomerAMG V-cycles and two mass products.

Why the weights. The mobility sits on the left of S (J₀₂ = Δt/Pe K_m); with it in
H₁ no eigenvalue of Ŝ⁻¹S has a negative real part. The symmetric choice m^{1/3} in all
three factors (the one that matches the symbol's x³ coefficient pointwise) put 10 % of
them there at Ca = 0.01 (2D, h = ε = 0.1; the mobility weight does not commute with the
Laplacians on the scale ε where it varies). Plain K in H₂, H₃ overestimates S off the
membrane, where S ≈ M: 63 % of the eigenvalues below 0.1. m^{1/4} is the compromise
measured best (docs/implicit.md).

Use it with a flexible Krylov method (FGMRES): the mass solves are inexact CG.

:class:`MembraneMG` — a monolithic multigrid for the same (φ, ω, g) system, robust where the
product Ŝ is not (small Ca; docs/implicit.md, "Monolithic multigrid"). The hierarchy is
smoothed aggregation (GAMG) of the scalar operator K + M on the φ space; each of its
prolongations P acts on the three fields alike (P ⊗ I₃, the coarse dofs interlaced
node by node), the coarse operators are Galerkin (Pᵀ J P, rebuilt with J), and every level
is smoothed by two GMRES iterations with ILU(0) (block Jacobi + ILU(0) across processes),
which couples the three fields of a node as the vertex-block smoothers of the
finite-difference multigrid of the paper's authors do. The coarsest level is solved by
MUMPS. `solver.membrane = "mg"` selects it in Step 1 (the default in 3D with P1). With P2
fields a P2 → P1 interpolation level comes first; that version converges on coarse meshes
only (docs/implicit.md).
:class:`CoupledMG` — the same construction for the whole implicit coupled system (u, p̂, φ, ω,
g, λ̂, c, ω_c, b̃): a node level holding every field as P1 on the vertices (the P2 velocity
interpolated from it), then the aggregation hierarchy; ILU(1) on every level.
`solver.coupled = "mg"` selects it (docs/implicit.md, "The whole coupled system by multigrid").

MembranePC: `solver.membrane = "block"` selects it in Step 1 (femvesicle/membrane.py), as an experimental
choice: at Ca = 0.01 it does not reach 10⁻¹⁰ in 300 iterations on the finer meshes, and it
is not used in the coupled step yet (docs/implicit.md).
"""
from __future__ import annotations

import math

import numpy as np
import ufl
from dolfinx import fem
from petsc4py import PETSc

from femvesicle.forms import energy as E


def factor_coefficients(p: float, q: float) -> tuple[float, float, float]:
    """(s₁, s₂, s₃) with s₁s₂s₃ = q and the x² coefficient s₁s₂ + s₁s₃ + s₂s₃ ≥ p of
    ∏(1 + s_i x) ≥ 1 + p x² + q x³ (p, q ≥ 0): s₁ = s₂ = s, s₃ = q/s², s the largest
    root of s³ − p s + 2q = 0 when p > 3q^{2/3} (then s² + 2sq/s² = p), else all q^{1/3}."""
    p, q = max(p, 0.0), max(q, 0.0)
    r = q ** (1.0 / 3.0)
    if p <= 3.0 * r * r or q == 0.0:
        if q == 0.0:
            s = math.sqrt(p)
            return s, s, 0.0
        return r, r, r
    # s³ − p s + 2q has a root above √(p/3) (its minimum, negative when p > 3q^{2/3}); bisect
    lo, hi = math.sqrt(p / 3.0), math.sqrt(p)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid**3 - p * mid + 2 * q > 0:
            hi = mid
        else:
            lo = mid
    s = hi
    return s, s, q / (s * s)


def set_defaults(prefix: str, opts: dict) -> None:
    """Put ``opts`` under ``prefix`` in PETSc's options database where the user has not set them."""
    o = PETSc.Options()
    for k, v in opts.items():
        if not o.hasName(prefix + k):
            o.setValue(prefix + k, v)


def _inner_ksp(comm, prefix: str, A: PETSc.Mat, opts: dict) -> PETSc.KSP:
    set_defaults(prefix, opts)
    ksp = PETSc.KSP().create(comm)
    ksp.setOptionsPrefix(prefix)
    ksp.setOperators(A)
    ksp.setFromOptions()
    return ksp


#: the exponent of m in the weight of H₂, H₃ (module docstring)
WEIGHT_EXPONENT = 0.25
#: one BoomerAMG V-cycle on a mass-plus-stiffness factor H_i
AMG = {"ksp_type": "preonly", "pc_type": "hypre", "pc_hypre_type": "boomeramg",
       "pc_hypre_boomeramg_strong_threshold": 0.5}
#: the mass solves J₁₁⁻¹, J₂₂⁻¹ (the P1/P2 mass matrix is spectrally close to its diagonal)
MASS = {"ksp_type": "cg", "pc_type": "jacobi", "ksp_rtol": 1e-6, "ksp_max_it": 50}


class MembranePC:
    """petsc4py python PC for the (φ, ω, g) rows of a system (module docstring).

    Args:
        space: the ConstrainedSpace the system is assembled on (its matrices' layout).
        fields: the IS of the φ, ω, g dofs (solvers.field_index_sets order), owned, global.
        phi: the φ of the mobility in K_m, K_w (φⁿ in Step 1).
        trial, test: the φ components of a trial and a test function of the system's space.
        coefficients: a callable returning (p, q) of the symbol (``symbol_coefficients``)
            at the time of the set-up (Δt changes).
        prefix: options prefix of the inner solvers: ``<prefix>H_`` (AMG), ``<prefix>mass_`` (CG).
        qdeg: quadrature degree of the M, K_m and K_w forms.
        phi_dofs: the φ dofs in the numbering of ``space`` (where M, K_m, K_w are assembled),
            when ``fields`` number the rows of a sub-matrix (a fieldsplit group); default fields[0].
    """

    def __init__(self, space, fields, phi, trial, test, coefficients, prefix: str, qdeg: int | None = None,
                 phi_dofs=None):
        self.space, self.fields, self.coefficients, self.prefix = space, list(fields), coefficients, prefix
        self.phi_dofs = phi_dofs if phi_dofs is not None else self.fields[0]
        dx = ufl.dx(domain=space.V.mesh, metadata={} if qdeg is None else {"quadrature_degree": qdeg})
        m = abs(E.mobility(phi))
        w1, w2 = m, m**WEIGHT_EXPONENT
        self._a_M = fem.form(trial * test * dx)
        self._a_K = fem.form(w1 * ufl.inner(ufl.grad(trial), ufl.grad(test)) * dx)
        self._a_K2 = fem.form(w2 * ufl.inner(ufl.grad(trial), ufl.grad(test)) * dx)
        self._big_M = self._big_K = self._big_K2 = None  # the forms on the whole space
        self.blocks = {}
        self.H, self.ksp_H, self.ksp_M = [], [], []
        self.s = (0.0, 0.0, 0.0)
        self._factor = []  # factor i of Ŝ is ksp_H[_factor[i]]
        self._v, self._w = [], []
        self.applications = 0
        self.vcycles = 0

    # ------------------------------------------------------------ set-up
    def setUp(self, pc):
        A, P = pc.getOperators()
        comm = P.getComm()
        IS0, IS1, IS2 = self.fields
        for name, (I, J) in {"00": (IS0, IS0), "02": (IS0, IS2), "10": (IS1, IS0), "11": (IS1, IS1),
                             "20": (IS2, IS0), "21": (IS2, IS1), "22": (IS2, IS2)}.items():
            old = self.blocks.get(name)
            self.blocks[name] = P.createSubMatrix(I, J, submat=old)
        # M, K_m, K_w: forms on the φ component assembled on the whole space (the other blocks
        # empty), their φ block taken: the layout of J's blocks, MPC or not
        self._big_M = self.space.matrix(self._a_M, A=self._big_M)
        self._big_K = self.space.matrix(self._a_K, A=self._big_K)
        self._big_K2 = self.space.matrix(self._a_K2, A=self._big_K2)
        I = self.phi_dofs
        M = self._big_M.createSubMatrix(I, I, submat=self.blocks.get("M"))
        K = self._big_K.createSubMatrix(I, I, submat=self.blocks.get("K"))
        K2 = self._big_K2.createSubMatrix(I, I, submat=self.blocks.get("K2"))
        self.blocks["M"], self.blocks["K"], self.blocks["K2"] = M, K, K2
        p, q = self.coefficients()
        self.s = factor_coefficients(p, q)
        # one factor per distinct (weight, s): H₂ = H₃ when s₂ = s₃ (built and set up once)
        for H in self.H:
            H.destroy()
        for k in self.ksp_H:
            k.destroy()
        self.H, self.ksp_H, self._factor, built = [], [], [], {}
        for i, s in enumerate(self.s):
            key = (i == 0, s)
            if key not in built:
                H = M.duplicate(copy=True)
                H.axpy(s, K if i == 0 else K2, structure=PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
                self.H.append(H)
                self.ksp_H.append(_inner_ksp(comm, f"{self.prefix}H_", H, AMG))
                built[key] = len(self.H) - 1
            self._factor.append(built[key])
        if not self.ksp_M:
            self.ksp_M = [_inner_ksp(comm, f"{self.prefix}mass_", self.blocks[b], MASS) for b in ("11", "22")]
        else:
            for k, b in zip(self.ksp_M, ("11", "22")):
                k.setOperators(self.blocks[b])
        for k in self.ksp_H + self.ksp_M:
            k.setUp()
        # work vectors: their layout changes only with the system's (a new mesh: a new PC)
        if not self._v:
            self._v = [self.blocks["00"].createVecLeft() for _ in range(4)]
            self._w = [self.blocks["11"].createVecLeft() for _ in range(4)]

    # ------------------------------------------------------------ apply
    def apply(self, pc, x, y):
        B = self.blocks
        r0, r1, r2 = (x.getSubVector(I) for I in self.fields)
        t1, t2, tmp, tmp2 = self._w
        self._mass(0, r1, t1)  # t₁ = J₁₁⁻¹ r₁
        # ĝ = J₂₂⁻¹(r₂ − J₂₁ t₁): g without φ
        B["21"].mult(t1, tmp)
        tmp.aypx(-1.0, r2)
        self._mass(1, tmp, t2)
        # r̂ = r₀ − J₀₂ ĝ, φ = Ŝ⁻¹ r̂
        rhat, phi = self._v[:2]
        B["02"].mult(t2, rhat)
        rhat.aypx(-1.0, r0)
        self._schur_inverse(rhat, phi)
        # ω = J₁₁⁻¹(r₁ − J₁₀ φ), g = J₂₂⁻¹(r₂ − J₂₁ ω − J₂₀ φ)
        y0, y1, y2 = (y.getSubVector(I) for I in self.fields)
        phi.copy(y0)
        B["10"].mult(phi, tmp)
        tmp.aypx(-1.0, r1)
        self._mass(0, tmp, y1)
        B["21"].mult(y1, tmp)
        B["20"].multAdd(phi, tmp, tmp2)
        tmp2.aypx(-1.0, r2)
        self._mass(1, tmp2, y2)
        for I, v in zip(self.fields, (r0, r1, r2)):
            x.restoreSubVector(I, v)
        for I, v in zip(self.fields, (y0, y1, y2)):
            y.restoreSubVector(I, v)
        self.applications += 1

    def _mass(self, k: int, b, x):
        ksp = self.ksp_M[k]
        ksp.solve(b, x)
        if ksp.getConvergedReason() <= 0:
            from femvesicle.solvers import SolverError
            # petsc4py re-raises it from ksp.solve as it is (tests/test_precond.py)
            raise SolverError(f"MembranePC: the mass solve '{ksp.getOptionsPrefix()}' did not converge "
                              f"(reason {ksp.getConvergedReason()})")

    def _schur_inverse(self, r, z):
        """z = Ŝ⁻¹ r = H₃⁻¹ M H₂⁻¹ M H₁⁻¹ r (factors with s = 0 are M: skipped with their M)."""
        M = self.blocks["M"]
        a, b = self._v[2], self._v[3]
        r.copy(a)
        order = [i for i, s in enumerate(self.s) if s > 0]
        for j, i in enumerate(order):
            self.ksp_H[self._factor[i]].solve(a, b)
            self.vcycles += 1
            if j < len(order) - 1:
                M.mult(b, a)
            else:
                b.copy(z)
        if not order:  # Ŝ = M
            self._mass(0, r, z)

    def destroy(self, pc=None):
        """Free the blocks, factors and inner KSPs (PETSc calls it when the PC is destroyed;
        a second call does nothing)."""
        objs = list(self.blocks.values()) + self.H + self.ksp_H + self.ksp_M + self._v + self._w + \
            [m for m in (self._big_M, self._big_K, self._big_K2) if m is not None]
        for obj in objs:
            obj.destroy()
        self.blocks, self.H, self.ksp_H, self.ksp_M, self._v, self._w = {}, [], [], [], [], []
        self._big_M = self._big_K = self._big_K2 = None


def symbol_coefficients(dt: float, phys, eps: float, b_bar: float, kappa_bar: float = 1.0,
                        eta: float = E.ETA) -> tuple[float, float]:
    """(p, q) of the membrane Schur complement's symbol 1 + m(p x² + q x³) (module docstring):
    p = Δt η ε b̄/Pe (tension b̄ ≥ 0; a compressive b̄ < 0 is left to the Krylov method),
    q = Δt η² ε κ̄/(Ca Pe)."""
    tau = dt / phys.Pe
    return tau * eta * eps * max(b_bar, 0.0), tau * eta**2 * eps * kappa_bar / phys.Ca


def attach(ksp: PETSc.KSP, ctx) -> None:
    """Make ``ctx`` the python PC of ``ksp`` (FGMRES outside)."""
    pc = ksp.getPC()
    pc.setType(PETSc.PC.Type.PYTHON)
    pc.setPythonContext(ctx)


#: the membrane multigrid (MembraneMG) under FGMRES: options of the KSP's prefix
MG = {"ksp_type": "fgmres", "ksp_gmres_restart": 100, "ksp_max_it": 300, "pc_type": "mg",
      "pc_mg_galerkin": "both", "mg_levels_ksp_type": "gmres", "mg_levels_ksp_max_it": 2,
      "mg_levels_pc_type": "bjacobi", "mg_levels_sub_pc_type": "ilu",
      # RCM keeps a node's three fields close in the ILU (the natural mixed-space order, cell
      # by cell, took 136 iterations / none in 300 where RCM takes 35 / 40: 2D h = ε/2, Ca = 0.01)
      "mg_levels_sub_pc_factor_mat_ordering_type": "rcm",
      # the composition rows of the coupled step's group have zero diagonals off the membrane
      # (bare ζ in the c time derivative and the ω_c mass): shift those pivots, not fail
      "mg_levels_sub_pc_factor_shift_type": "nonzero",
      "mg_coarse_ksp_type": "preonly", "mg_coarse_pc_type": "lu", "mg_coarse_pc_factor_mat_solver_type": "mumps"}
#: the scalar hierarchy (GAMG on K + M): aggregation threshold and the coarsest size
HIERARCHY = {"pc_gamg_threshold": 0.02, "pc_gamg_agg_nsmooths": 1, "pc_gamg_coarse_eq_limit": 200}


def _expand(Pl: PETSc.Mat, nodes, kinds, nf: int, rsizes, csizes, comm, drop=None) -> PETSc.Mat:
    """The prolongation of nf fields: row r is the local row nodes[r] of the scalar Pl with
    its columns c → nf c + kinds[r] (the coarse dofs interlaced node by node); rows where
    ``drop`` is True are empty."""
    ip, jp, vp = Pl.getValuesCSR()
    lens = np.diff(ip)[nodes]
    if drop is not None:
        lens = np.where(drop, 0, lens)
    indptr = np.concatenate([[0], np.cumsum(lens)]).astype(PETSc.IntType)
    idx = np.repeat(ip[nodes] - indptr[:-1], lens) + np.arange(indptr[-1])
    cols = (nf * jp[idx] + np.repeat(kinds, lens)).astype(PETSc.IntType)
    return PETSc.Mat().createAIJ((rsizes, csizes), csr=(indptr, cols, vp[idx]), comm=comm)


def scalar_hierarchy(comm, prefix: str, scalar: PETSc.Mat) -> list:
    """The prolongations of smoothed aggregation (GAMG, options ``<prefix>``, defaults
    HIERARCHY) of a scalar operator, coarsest first (level 1 → 0, 2 → 1, ...); the caller
    destroys them."""
    set_defaults(prefix, HIERARCHY)
    pc = PETSc.PC().create(comm)
    pc.setOptionsPrefix(prefix)
    pc.setType(PETSc.PC.Type.GAMG)
    pc.setOperators(scalar)
    pc.setFromOptions()
    pc.setUp()
    coarse = [pc.getMGInterpolation(level) for level in range(1, pc.getMGLevels())]
    pc.destroy()
    return coarse


class MembraneMG:
    """The interpolations of a monolithic multigrid for a system whose fields share one
    element (φ, ω, g of Step 1; module docstring), or for a group of such fields of a larger
    system (the (φ, ω, g, c, ω_c, b̃) group of the coupled step, under a fieldsplit).

    Args:
        space: the ConstrainedSpace the system is assembled on (its layout, MPC or not).
        trial, test: the first field's components of a trial and a test function of
            ``space.V``; the scalar operator K + M of the hierarchy is assembled with them.
        prefix: options prefix of the hierarchy's GAMG (``<prefix>``, defaults HIERARCHY).
        subs: the sub-spaces of ``space.V`` the multigrid acts on (default all), first the one
            of ``trial``. Its rows are their owned dofs in ascending global order (the layout of
            a fieldsplit IS made of the sorted union of solvers.field_index_sets).

    ``configure(ksp)`` makes ``ksp``'s PC a PCMG on these interpolations (the level
    smoothers and the coarse solve come from the KSP's options, MG). The hierarchy depends
    on the mesh only: it is built once.
    """

    def __init__(self, space, trial, test, prefix: str, subs=None):
        from femvesicle.solvers import field_index_sets

        W = space.V
        comm = W.mesh.comm
        subs = list(range(W.num_sub_spaces)) if subs is None else list(subs)
        nf = len(subs)
        if len({str(W.sub(k).ufl_element()) for k in subs}) != 1:
            raise ValueError("MembraneMG: the fields of the system do not share one element")
        self.degree = W.sub(subs[0]).ufl_element().degree()
        fields = field_index_sets(W)
        imap = W.dofmap.index_map
        n_own, w0 = imap.size_local, imap.local_range[0]
        collapsed = [W.sub(k).collapse() for k in subs]
        maps = [np.asarray(m, dtype=np.int64) for _, m in collapsed]
        first = fields[subs[0]]
        if self.degree == 1:
            # the hierarchy's scalar operator on the first field, in the system's layout (MPC
            # slaves: identity rows, isolated in the aggregation)
            big = space.matrix(fem.form((ufl.inner(ufl.grad(trial), ufl.grad(test)) + trial * test) * ufl.dx))
            scalar = big.createSubMatrix(first, first)
            big.destroy()
            top = None
        else:
            # p-multigrid first: Pk → P1 by interpolation (exact for P1), then the P1 hierarchy
            V1 = fem.FunctionSpace(W.mesh, ("P", 1))
            u1, v1 = ufl.TrialFunction(V1), ufl.TestFunction(V1)
            import dolfinx.fem.petsc  # noqa: F401

            scalar = fem.petsc.assemble_matrix(fem.form((ufl.inner(ufl.grad(u1), ufl.grad(v1)) + u1 * v1) * ufl.dx))
            scalar.assemble()
            import dolfinx.cpp.fem.petsc as cpp_petsc

            top = cpp_petsc.interpolation_matrix(V1._cpp_object, collapsed[0][0]._cpp_object)
            top.assemble()
        coarse = scalar_hierarchy(comm, prefix, scalar)
        if top is not None:
            coarse.append(top)
        self.levels = len(coarse) + 1
        # the rows: the group's owned dofs (local W indices), ascending; each one's node (the
        # finest interpolation's local row) and field
        group = np.sort(np.concatenate([fields[k].getIndices() for k in subs]) - w0)
        own = np.nonzero(maps[0] < n_own)[0]  # owned nodes (collapsed-space dofs)
        if top is None:  # the node: the position among the first field's owned dofs
            pos = np.searchsorted(first.getIndices() - w0, maps[0][own])
        else:  # the node: the collapsed space's local dof (the interpolation's local row)
            pos = own
        n_rows = len(group)
        node_of_row = np.full(n_rows, -1, dtype=np.int64)
        field_of_row = np.zeros(n_rows, dtype=np.int64)
        for k in range(nf):
            if np.any(maps[k][own] >= n_own):
                raise ValueError("MembraneMG: a node's fields are owned by different processes")
            r = np.searchsorted(group, maps[k][own])
            node_of_row[r] = pos
            field_of_row[r] = k
        if np.any(node_of_row < 0):
            raise ValueError("MembraneMG: the system has dofs outside its fields' nodes")
        # MPC slaves (identity rows of the system) get no coarse part
        slave = space.is_slave_owned()[group] if space.mpc is not None else np.zeros(n_rows, dtype=bool)
        n_global = comm.allreduce(n_rows)
        self.P = []
        for level, Pl in enumerate(coarse):
            (m_loc, _), (c_loc, C) = Pl.getSizes()
            drop = None
            if level == len(coarse) - 1:  # the finest: the system's (group's) layout
                nodes, kinds, rsizes, drop = node_of_row, field_of_row, (n_rows, n_global), slave
            else:  # coarse to coarse, interlaced on both sides
                nodes = np.repeat(np.arange(m_loc, dtype=np.int64), nf)
                kinds = np.tile(np.arange(nf, dtype=np.int64), m_loc)
                rsizes = (nf * m_loc, nf * Pl.getSizes()[0][1])
            self.P.append(_expand(Pl, nodes, kinds, nf, rsizes, (nf * c_loc, nf * C), comm, drop))
        for Pl in coarse:  # the expanded copies are kept (top among them, when there is one)
            Pl.destroy()
        scalar.destroy()

    def configure(self, ksp: PETSc.KSP) -> None:
        """Make ``ksp``'s PC the multigrid on these interpolations (levels from the KSP's options)."""
        from femvesicle.solvers import set_default

        pc = ksp.getPC()
        if self.degree > 1:  # ILU(0) of a P2 matrix (positive off-diagonals) is unstable: ILU(1)
            # as a default of the KSP's (solvers.make_ksp): a later P1 system of this prefix,
            # whose finest level may have this number, must not inherit it
            set_default(ksp.getOptionsPrefix() or "", f"mg_levels_{self.levels - 1}_sub_pc_factor_levels", 1)
        pc.setType(PETSc.PC.Type.MG)
        pc.setMGLevels(self.levels)
        for level, P in enumerate(self.P, start=1):
            pc.setMGInterpolation(level, P)
        ksp.setFromOptions()

    def destroy(self) -> None:
        for P in self.P:
            P.destroy()
        self.P = []


#: the coupled step's multigrid (CoupledMG) under FGMRES: as MG, with ILU(1) on every level
#: (ILU(0) of the full coupled matrix did not converge: 2D ε = h = 0.05, Ca = 36, Δt = 0.02) and
#: four smoothing iterations (2D h = ε/2: 40 outer iterations against 78 with two)
COUPLED_MG = {**MG, "mg_levels_ksp_max_it": 4, "mg_levels_sub_pc_factor_levels": 1}
#: the same on the P1–P1 system (mesh.velocity_degree = 1): eight smoothing iterations (3D small
#: box, h = 0.25–0.125: 12–57 outer iterations, against 23 to more than 300 with four; at
#: h = 0.1 < ε, and in 2D, the ILU smoother diverges either way)
COUPLED_MG_P1 = {**COUPLED_MG, "mg_levels_ksp_max_it": 8}


class CoupledMG:
    """The interpolations of a monolithic multigrid for a mixed system whose sub-spaces live on
    one mesh: the coupled step's (u, p̂, φ, ω, g, λ̂, c, ω_c, b̃) on P2ᵈ × P1 × Pk⁷
    (docs/implicit.md, "The whole coupled system by multigrid").

    Levels, finest first:

    - the system's own space;
    - the *node level*: every field, each component of a vector field, as a P1 function on the
      vertices (the nodes of the scalar sub-space ``node_sub``), the fields interlaced node by
      node. The transfer T to the finest level injects the fields on the node element and
      interpolates the others (P1 → P2: dolfinx's interpolation matrix, exact for P1);
    - smoothed aggregation (GAMG) of the scalar K + M of the node sub-space, each prolongation
      P acting on all fields alike, P ⊗ I_nf, as in MembraneMG.

    With every field on the node element (u in P1, mesh.velocity_degree = 1) T is a square
    renumbering: it is composed into the next prolongation, and there is no node level. A square
    prolongation gets its transpose as the restriction (PETSc restricts by a square P itself).

    T keeps the Dirichlet and MPC slave rows (identity rows of the system): with them dropped,
    coarse dofs without fine rows made PETSc's Galerkin product fail on 2 ranks. Coarse operators are Galerkin (Tᵀ J T ...). With ILU smoothing on every level (COUPLED_MG)
    the Galerkin node-level operator, an equal-order P1 velocity–pressure system, needed no
    stabilization at Ca ≥ 0.1 (docs/implicit.md); at Ca = 0.01 the method does not converge
    (Δt = 0.002–0.02 measured, 2D ε = h = 0.05).

    Args:
        space: the ConstrainedSpace of the system (its layout, MPC or not).
        node_sub: the index of a scalar sub-space whose element defines the nodes (P1).
        prefix: options prefix of the hierarchy's GAMG (defaults HIERARCHY).
    """

    def __init__(self, space, node_sub: int, prefix: str):
        import dolfinx.cpp.fem.petsc as cpp_petsc

        from femvesicle.solvers import field_index_sets

        W = space.V
        comm = W.mesh.comm
        if W.dofmap.index_map_bs != 1:
            raise ValueError("CoupledMG: the system's space must be a mixed space (block size 1)")
        imap = W.dofmap.index_map
        n_own, w0 = imap.size_local, imap.local_range[0]
        element = W.sub(node_sub).ufl_element()
        Vn, m_node = W.sub(node_sub).collapse()
        m_node = np.asarray(m_node, dtype=np.int64)
        nmap = Vn.dofmap.index_map
        nn_own, n0 = nmap.size_local, nmap.local_range[0]
        if np.any(m_node[:nn_own] >= n_own):
            raise ValueError("CoupledMG: a node's dof is owned by another process than the node")
        # the node numbering: a node-sub dof's position among the node field's owned dofs of W
        first = field_index_sets(W)[node_sub]
        pos = np.searchsorted(first.getIndices() - w0, m_node[:nn_own])
        offset = comm.exscan(nn_own) or 0
        n_nodes = comm.allreduce(nn_own)
        node = fem.Function(Vn)  # its global node number, ghosts included
        node.x.array[:nn_own] = offset + pos
        node.x.scatter_forward()
        node_of = np.rint(node.x.array).astype(np.int64)
        ghosts = np.asarray(nmap.ghosts, dtype=np.int64)
        g_order = np.argsort(ghosts)

        def local_node_dof(g):  # Vn's global dof numbers → local (owned or ghost)
            out = g - n0
            off = (g < n0) | (g >= n0 + nn_own)
            out[off] = nn_own + g_order[np.searchsorted(ghosts, g[off], sorter=g_order)]
            return out

        X = Vn.tabulate_dof_coordinates()
        components = []  # the scalar sub-spaces, vector fields by component: the node level's fields
        for k in range(W.num_sub_spaces):
            sub = W.sub(k)
            n_comp = sub.num_sub_spaces
            components += [sub.sub(j) for j in range(n_comp)] if n_comp else [sub]
        nf = len(components)
        rows, cols, vals = [], [], []
        for f, sub in enumerate(components):
            Vf, mf = sub.collapse()
            mf = np.asarray(mf, dtype=np.int64)
            n_f = Vf.dofmap.index_map.size_local
            if np.any(mf[:n_f] >= n_own):
                raise ValueError("CoupledMG: a field's dof is owned by another process than in the system")
            if sub.ufl_element() == element:
                if Vf.dofmap.index_map.size_local != nn_own or not np.allclose(Vf.tabulate_dof_coordinates(), X):
                    raise ValueError("CoupledMG: a field on the node element is numbered unlike the nodes")
                rows.append(mf[:nn_own])
                cols.append(nf * node_of[:nn_own] + f)
                vals.append(np.ones(nn_own))
            else:  # interpolated from the nodes (exact for P1)
                I_f = cpp_petsc.interpolation_matrix(Vn._cpp_object, Vf._cpp_object)
                I_f.assemble()
                ip, jp, vp = I_f.getValuesCSR()
                I_f.destroy()
                rows.append(np.repeat(mf[:n_f], np.diff(ip)))
                cols.append(nf * node_of[local_node_dof(np.asarray(jp, dtype=np.int64))] + f)
                vals.append(vp)
        rows, cols, vals = (np.concatenate(a) for a in (rows, cols, vals))
        keep = np.abs(vals) > 1e-14
        rows, cols, vals = rows[keep], cols[keep], vals[keep]
        order = np.lexsort((cols, rows))
        rows, cols, vals = rows[order], cols[order], vals[order]
        indptr = np.searchsorted(rows, np.arange(n_own + 1)).astype(PETSc.IntType)
        T = PETSc.Mat().createAIJ(((n_own, imap.size_global), (nf * nn_own, nf * n_nodes)),
                                  csr=(indptr, cols.astype(PETSc.IntType), vals), comm=comm)
        # the scalar hierarchy on the node field, in the system's layout (MPC slaves: identity rows)
        u_n, v_n = ufl.TrialFunctions(W)[node_sub], ufl.TestFunctions(W)[node_sub]
        big = space.matrix(fem.form((ufl.inner(ufl.grad(u_n), ufl.grad(v_n)) + u_n * v_n) * ufl.dx))
        scalar = big.createSubMatrix(first, first)
        big.destroy()
        coarse = scalar_hierarchy(comm, prefix, scalar)
        self.P = []
        for Pl in coarse:
            (m_loc, M), (c_loc, C) = Pl.getSizes()
            nodes = np.repeat(np.arange(m_loc, dtype=np.int64), nf)
            kinds = np.tile(np.arange(nf, dtype=np.int64), m_loc)
            self.P.append(_expand(Pl, nodes, kinds, nf, (nf * m_loc, nf * M), (nf * c_loc, nf * C), comm))
        if T.getSize()[0] == T.getSize()[1] and self.P:
            # every field on the node element (P1–P1): T only renumbers, and a node level would
            # repeat the finest one; compose it into the last prolongation
            self.P[-1] = T.matMult(self.P[-1])
            T.destroy()
        else:
            self.P.append(T)
        self.levels = len(self.P) + 1
        # PETSc restricts by a square P itself, not by Pᵀ (MatRestrict goes by shape): give
        # such a level its transpose
        self._R = [_transposed(P) if P.getSize()[0] == P.getSize()[1] else None for P in self.P]
        self.fields = nf
        for Pl in coarse:
            Pl.destroy()
        scalar.destroy()

    def configure(self, ksp: PETSc.KSP) -> None:
        """Make ``ksp``'s PC the multigrid on these interpolations (levels from the KSP's options)."""
        pc = ksp.getPC()
        pc.setType(PETSc.PC.Type.MG)
        pc.setMGLevels(self.levels)
        for level, (P, R) in enumerate(zip(self.P, self._R), start=1):
            pc.setMGInterpolation(level, P)
            if R is not None:
                pc.setMGRestriction(level, R)
        ksp.setFromOptions()

    def destroy(self) -> None:
        for P in self.P + [R for R in self._R if R is not None]:
            P.destroy()
        self.P, self._R = [], []


def _transposed(P: PETSc.Mat) -> PETSc.Mat:
    R = P.copy()
    R.transpose()
    return R
