"""The building block of every step: one linear system with its forms, matrix,
vectors, KSP and preconditioner policy (:class:`LinearSystem`), and what an
``advance()`` returns (:class:`Record`).

KSPs have an options prefix per system; user options override the defaults
(``make_ksp``), and a converged reason <= 0 or a non-finite solution is an error
(``solve``, :class:`SolverError`), never a warning.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc


class SolverError(RuntimeError):
    """A linear solve did not converge (PETSc converged reason <= 0) or produced NaN."""


class StepInterrupted(Exception):
    """A stop signal arrived during a step: the step was abandoned with the State untouched
    (not a failure: the run checkpoints the last finished step and stops)."""


#: Set by femvesicle.run while its signal handlers are installed: returns True, the same on
#: every rank, once a stop signal was received (an allreduce). None outside a run.
_interrupt = None


def set_interrupt(check) -> None:
    """Install (or, with None, remove) the check :func:`check_interrupt` calls."""
    global _interrupt
    _interrupt = check


def check_interrupt(where: str) -> None:
    """Raise StepInterrupted if a stop signal was received (collective: every rank of the
    State's communicator must call it at the same point). The nonlinear iterations call it
    once an iteration, so that SIGTERM ends a step of minutes within one iteration."""
    if _interrupt is not None and _interrupt():
        raise StepInterrupted(f"stop signal during {where}")


REASONS = {v: k for k, v in vars(PETSc.KSP.ConvergedReason).items() if isinstance(v, int)}

@dataclass
class Record:
    """What one ``advance()`` did: Krylov iterations, preconditioner builds
    (factorizations or AMG set-ups) and wall seconds, summed over its solves."""

    iterations: int = 0
    factorizations: int = 0
    seconds: float = 0.0

    def __add__(self, other: "Record") -> "Record":
        return Record(self.iterations + other.iterations, self.factorizations + other.factorizations,
                      self.seconds + other.seconds)


#: MUMPS LU; icntl_14 raises the workspace (three-field systems failed to factor
#: without it, PLATFORM.md), icntl_24 detects null pivots.
DIRECT = {
    "ksp_type": "preonly",
    "pc_type": "lu",
    "pc_factor_mat_solver_type": "mumps",
    "mat_mumps_icntl_14": 200,
    "mat_mumps_icntl_24": 1,
}


def lagged_lu(rtol: float, atol: float) -> dict:
    """GMRES preconditioned by a MUMPS LU of an earlier step's matrix: with a PCLag that
    keeps the factorization while GMRES converges in few iterations, one LU serves
    many steps of a slowly changing matrix."""
    return dict(DIRECT, ksp_type="gmres", ksp_gmres_restart=60, ksp_max_it=60, ksp_rtol=rtol, ksp_atol=atol)


#: (prefix, key) -> value string of every option make_ksp set as a default.
_DEFAULTED: dict[tuple[str, str], str] = {}


def make_ksp(comm, prefix: str, defaults: dict, A: PETSc.Mat | None = None,
             P: PETSc.Mat | None = None) -> PETSc.KSP:
    """A KSP with options prefix ``prefix``; ``defaults`` are set only where the user
    gave no ``-<prefix>option`` on the command line or in PETSC_OPTIONS. ``A`` is the
    operator, ``P`` (default ``A``) the matrix the preconditioner is built from.

    The defaults stay in PETSc's options database (MUMPS and fieldsplit read theirs
    only when the preconditioner is set up), but they are remembered as ours: a
    later KSP with the same prefix replaces them, and drops those it does not set,
    instead of mistaking them for user options."""
    opts = PETSc.Options()
    for pk, value in list(_DEFAULTED.items()):
        if pk[0] != prefix:
            continue
        if opts.getString(pk[0] + pk[1], None) != value:
            del _DEFAULTED[pk]  # the user set it since: theirs now
        elif pk[1] not in defaults:
            opts.delValue(pk[0] + pk[1])
            del _DEFAULTED[pk]
    for key, value in defaults.items():
        set_default(prefix, key, value)
    ksp = PETSc.KSP().create(comm)
    ksp.setOptionsPrefix(prefix)
    if A is not None:
        ksp.setOperators(A, P)
    ksp.setFromOptions()
    return ksp


def set_default(prefix: str, key: str, value) -> None:
    """Set ``-<prefix><key>`` as a default of ours (make_ksp): unless the user set it; a later
    make_ksp with the same prefix drops it when its own defaults do not have it."""
    opts = PETSc.Options()
    pk = (prefix, key)
    if pk in _DEFAULTED and opts.getString(prefix + key, None) != _DEFAULTED[pk]:
        del _DEFAULTED[pk]  # the user set it since: theirs now
    if pk in _DEFAULTED or not opts.hasName(prefix + key):
        opts.setValue(prefix + key, value)
        _DEFAULTED[pk] = opts.getString(prefix + key)


def solve(ksp: PETSc.KSP, b: PETSc.Vec, x: PETSc.Vec, what: str) -> int:
    """Solve and check: raise SolverError on a non-positive converged reason or NaN."""
    ksp.solve(b, x)
    reason = ksp.getConvergedReason()
    if reason <= 0:
        raise SolverError(
            f"{what}: KSP '{ksp.getOptionsPrefix()}' did not converge "
            f"(reason {reason} {REASONS.get(reason, '')}, {ksp.getIterationNumber()} iterations); "
            f"tune it with -{ksp.getOptionsPrefix()}ksp_type/-pc_type or reduce time.dt")
    norm = x.norm()
    if norm != norm:  # NaN
        raise SolverError(f"{what}: KSP '{ksp.getOptionsPrefix()}' returned NaN")
    return ksp.getIterationNumber()


#: MUMPS INFOG(1) values that say a work array was too small (raising ICNTL(14) helps)
MUMPS_WORKSPACE = (-8, -9, -11, -12, -14, -15, -17, -20)


def _factor_info(ksp: PETSc.KSP) -> tuple[int | None, str]:
    """(MUMPS INFOG(1), a description) of a failed factorization; (None, ...) without MUMPS."""
    try:
        F = ksp.getPC().getFactorMatrix()
        code = int(F.getMumpsInfog(1))
        return code, f"MUMPS INFOG(1) = {code}, INFOG(2) = {F.getMumpsInfog(2)}"
    except Exception:  # not a MUMPS factorization
        return None, f"PC type {ksp.getPC().getType()}"


#: the cap of ICNTL(14) for those retries (percent over MUMPS's own estimate). Why: the retries
#: doubled it without bound, one doubling per failed factorization; a 2D run (V2, d2 = 0.25, ε =
#: 0.05, 135k dofs) reached 1600 after four failures and was killed by the OOM killer at 16 GB.
MUMPS_WORKSPACE_MAX = 800


def _raise_workspace(prefix: str) -> int | None:
    """Double MUMPS's workspace relaxation ICNTL(14) for the KSPs of ``prefix`` (kept as a
    default of ours, make_ksp), up to MUMPS_WORKSPACE_MAX; returns the new value, or None
    when it is at the cap already (it is left there)."""
    opts, key = PETSc.Options(), "mat_mumps_icntl_14"
    current = opts.getInt(prefix + key, 20)
    if current >= MUMPS_WORKSPACE_MAX:
        return None
    new = min(2 * current, MUMPS_WORKSPACE_MAX)
    opts.setValue(prefix + key, new)
    if (prefix, key) in _DEFAULTED:
        _DEFAULTED[(prefix, key)] = opts.getString(prefix + key)
    return new


class _Componentwise:
    """y = (I_bs ⊗ M_s) x on interleaved (blocked) vectors, M_s one scalar block."""

    def __init__(self, Ms: PETSc.Mat, bs: int):
        self.Ms, self.bs = Ms, bs
        self.xs, self.ys = Ms.createVecs()

    def mult(self, mat, x, y):
        xa = x.array_r
        with y as ya:
            for i in range(self.bs):
                with self.xs as a:
                    a[:] = xa[i::self.bs]
                self.Ms.mult(self.xs, self.ys)
                ya[i::self.bs] = self.ys.array_r

    def destroy(self, mat=None):
        for obj in (self.Ms, self.xs, self.ys):
            obj.destroy()


def componentwise(M: PETSc.Mat, bs: int) -> PETSc.Mat:
    """M as (I_bs ⊗ M_s) when that is exactly what it is, else M itself.

    A vector mass matrix of a blocked space is assembled with bs² entries per node
    pair of which only the bs diagonal ones are nonzero, and its diagonal blocks are
    equal (the Dirichlet and MPC slave rows are those of whole nodes). Multiplying
    with one scalar block instead reads 1/bs² of the stored entries (measured 4× in
    2D, 3.3× in 3D) and gives the same result bit for bit. Checked here with a
    random vector; a matrix that is not of that form is returned unchanged.
    Collective. The result is for the KSP operator only: build PCs from M."""
    if bs == 1:
        return M
    comm = M.getComm()
    r0, r1 = M.getOwnershipRange()
    if comm.tompi4py().allreduce(bool(r0 % bs or r1 % bs), op=MPI.LOR):  # not node-wise
        return M
    rows = PETSc.IS().createStride((r1 - r0) // bs, r0, bs, comm=comm)
    Ms = M.createSubMatrix(rows, rows)
    rows.destroy()
    ctx = _Componentwise(Ms, bs)
    S = PETSc.Mat().createPython(M.getSizes(), ctx, comm=comm)
    S.setUp()
    x, y = M.createVecs()
    z = y.duplicate()
    x.setRandom()
    M.mult(x, y)
    S.mult(x, z)
    z.axpy(-1.0, y)
    exact = z.norm() <= 1e-14 * y.norm()
    for v in (x, y, z):
        v.destroy()
    if not exact:
        S.destroy()
        return M
    return S


class PCLag:
    """Keep a KSP's preconditioner while its matrix is re-assembled with slowly changing
    coefficients (PCSetReusePreconditioner): the Krylov method still uses the new
    matrix, so the solution meets the same tolerance, only the iteration count can
    grow. The preconditioner is rebuilt (at the next solve) after ``max_age``
    re-assemblies, when the iterations exceed ``growth`` × those of the first solve
    with the current one or ``max_its``, on ``force()``, and for a KSP of type
    preonly (a stale factorization would be the solution operator) always.

    ``setups`` counts the preconditioner builds, as PETSc does them: a solve with a
    matrix whose state changed since the last build and reuse off."""

    def __init__(self, ksp: PETSc.KSP, max_age: int = 1, growth: float = float("inf"),
                 max_its: int | None = None):
        self.ksp, self.growth, self.max_its = ksp, growth, max_its
        self.max_age = 1 if ksp.getType() == PETSc.KSP.Type.PREONLY else max(1, max_age)
        self.setups = 0
        self._state = None  # matrix state at the last build
        self._seen = None  # matrix state at the last solve
        self._age = 0  # re-assemblies since the last build
        self._base = None  # iterations of the first successful solve after the last build
        self._last = 0
        self._force = False
        self.reused = False  # the last prepare() kept a stale preconditioner

    def force(self) -> None:
        self._force = True

    def forget(self) -> None:
        """The PC was reset: the next solve builds it (and counts the build) even with the
        matrix of the last build."""
        self._force, self._state = True, None

    def prepare(self) -> None:
        """Call right before the solve: decide reuse, count a build."""
        state = self.ksp.getOperators()[1].stateGet()
        if state == self._state:  # the matrix of the last build: PETSc keeps its PC anyway
            self.reused = False
            return
        if state != self._seen:
            self._age += 1  # re-assembled since the last solve
        self._seen = state
        stale = (self._base is not None and not self._force and self._age < self.max_age
                 and self._last <= self.growth * self._base
                 and (self.max_its is None or self._last <= self.max_its))
        self.ksp.getPC().setReusePreconditioner(stale)
        self.reused = stale
        if not stale:
            self.setups += 1
            self._state, self._age, self._base, self._force = state, 0, None, False

    def record(self, its: int) -> None:
        """Call after a successful solve with its iteration count."""
        self._last = its
        if self._base is None:
            self._base = its


def field_index_sets(W) -> list[PETSc.IS]:
    """One IS per sub-space of the mixed space W: its owned dofs, global numbering."""
    imap = W.dofmap.index_map
    n_own, start = imap.size_local, imap.local_range[0]
    out = []
    for k in range(W.num_sub_spaces):
        dofs = np.asarray(W.sub(k).collapse()[1], dtype=np.int64)
        dofs = np.sort(dofs[dofs < n_own]) + start
        out.append(PETSc.IS().createGeneral(dofs.astype(PETSc.IntType), comm=W.mesh.comm))
    return out


def sub_maps(W, fields) -> list[np.ndarray] | None:
    """For the i-th sub-space of W, the W-dof index of every (owned and ghost, unrolled)
    dof of ``fields[i]``'s space (scalar or blocked vector); None when W is the one
    field's own space."""
    if len(fields) == 1 and W.ufl_element() == fields[0].function_space.ufl_element():
        return None
    maps = []
    for i, f in enumerate(fields):
        V = f.function_space
        bs = V.dofmap.index_map_bs
        m = np.full((V.dofmap.index_map.size_local + V.dofmap.index_map.num_ghosts) * bs, -1, dtype=np.int64)
        parts = [W.sub(i).sub(j) for j in range(bs)] if bs > 1 else [W.sub(i)]
        for j, Wij in enumerate(parts):
            m[V.dofmap.list.array * bs + j] = Wij.dofmap.list.array
        assert (m >= 0).all(), "sub-space and field do not cover the same dofs"
        maps.append(m)
    return maps


class LinearSystem:
    """One linear system a(w, v) = L(v) of a step, the building block of every step.

    It owns the compiled forms ``a``, ``L`` on the space of ``space`` (a
    boundary.ConstrainedSpace: plain dolfinx or an MPC), the Mat ``A``, the vectors
    ``b`` and ``x``, the work Function ``w`` the solution lands in, the KSP (options
    prefix ``prefix``, ``defaults`` that user options override), the preconditioner
    policy (``lag``: PCLag keywords; None = a fresh preconditioner whenever the
    matrix changed), and the copy from and into ``fields``: the Functions (of the
    State) that the unknown's components are, one per sub-space of a mixed space.
    A solve writes ``fields`` only through ``store()`` after ``solve`` succeeded:
    a failed or non-finite solve never reaches the State.

    Args:
        a, L: compiled forms (fem.form).
        space: ConstrainedSpace of the unknown's space.
        prefix, defaults: the KSP's options prefix and default options.
        bcs: Dirichlet BCs (rows of A, lifting of b).
        fields: Functions the solution is copied into (``store``) and, with
            ``guess="fields"``, read from as the initial guess.
        constant: assemble A once here (``assemble_matrix`` re-assembles on demand).
        lag: PCLag keywords (max_age, growth, max_its), or None.
        guess: None (zero guess), "previous" (the last solution) or "fields".
        nullspace: True: the operator's null space is the constants (pure Neumann /
            periodic); or a PETSc.NullSpace.
        operator: a function A -> Mat to use as the KSP operator (solvers.componentwise).
        splits: names of the sub-spaces of a mixed space: with ``-<prefix>pc_type
            fieldsplit`` each sub-space is a split of that name (index sets per field).
    """

    def __init__(self, a, L, space, prefix: str, defaults: dict, *, bcs=(), fields=(),
                 constant: bool = False, lag: dict | None = None, guess: str | None = None,
                 nullspace=False, operator=None, splits: tuple[str, ...] = ()):
        self.a, self.L, self.space, self.bcs = a, L, space, list(bcs)
        self.w = fem.Function(space.V)
        self.A, self.b, self.x = space.system(a, L, self.w)
        self.fields = list(fields)
        self._maps = sub_maps(space.V, self.fields) if self.fields else None
        self.assemblies = 0
        if constant:
            self.assemble_matrix()
        self.op = operator(self.A) if operator is not None else None
        self.nullspace = space.constants() if nullspace is True else (nullspace or None)
        if self.nullspace is not None:
            self.A.setNullSpace(self.nullspace)
            self.A.setTransposeNullSpace(self.nullspace)
        self.ksp = make_ksp(space.V.mesh.comm, prefix, defaults, self.op if self.op is not None else self.A, self.A)
        if splits and self.ksp.getPC().getType() == PETSc.PC.Type.FIELDSPLIT:
            self.ksp.getPC().setFieldSplitIS(*zip(splits, field_index_sets(space.V)))
        self.guess = guess
        if self.ksp.getType() == PETSc.KSP.Type.PREONLY:
            self.guess = None  # PETSc refuses a guess with preonly
        self.ksp.setInitialGuessNonzero(self.guess is not None)
        self.lag = PCLag(self.ksp, **(lag or {}))
        self._slaves = space.is_slave_owned().nonzero()[0] if self.guess == "previous" else ()
        self.total = Record()  # over the lifetime
        #: called after the preconditioner was reset (to set up again what the reset freed)
        self.after_reset = None
        self.last = Record()  # of the last solve

    # ------------------------------------------------------------ assembly
    def assemble_matrix(self) -> None:
        self.space.matrix(self.a, self.bcs, A=self.A)
        self.assemblies += 1

    def assemble_rhs(self) -> PETSc.Vec:
        return self.space.rhs(self.L, self.b, self.a, self.bcs)

    # ------------------------------------------------------------ solve
    def load_guess(self) -> None:
        """The initial guess into x: the fields (``guess="fields"``) or the last
        solution with the MPC slaves zeroed (the reduced solution is 0 there)."""
        if self.guess == "fields":
            self.gather()
            self._w_to_x()
        elif self.guess == "previous" and len(self._slaves):
            with self.x.localForm() as loc:
                loc.array[self._slaves] = 0.0

    def _w_to_x(self) -> None:
        """``w`` as the initial guess: into the MPC-layout vector (slaves zero) if separate."""
        if self.x is self.w.vector:
            return
        n = self.space.V.dofmap.index_map.size_local * self.space.V.dofmap.index_map_bs
        with self.x.localForm() as loc:
            loc.array[:n] = self.w.x.array[:n]
            loc.array[self.space.is_slave_owned().nonzero()[0]] = 0.0
        self.x.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)

    def solve(self, what: str, guess: str | None = None) -> Record:
        """Solve A x = b (b assembled by the caller), retrying once with a fresh
        preconditioner when a stale one failed; then x into ``w`` (ghosts, MPC
        slaves) and a finiteness check on every rank. ``guess`` overrides the system's
        guess for this solve: "zero", or "w" (the current ``w``). Returns this solve's Record.
        Raises SolverError; ``fields`` are untouched either way."""
        t0 = time.perf_counter()
        builds = self.lag.setups
        fresh_analysis = False
        for attempt in range(3):
            if guess == "zero":
                with self.x.localForm() as loc:
                    loc.set(0.0)
            elif guess == "w":
                self._w_to_x()
            else:
                self.load_guess()
            self.lag.prepare()
            try:
                its = solve(self.ksp, self.b, self.x, what)
                break
            except SolverError:
                if self.guess == "previous":  # a failed Krylov solve leaves garbage in x
                    with self.x.localForm() as loc:
                        loc.set(0.0)
                if self.lag.reused and attempt == 0:
                    logging.getLogger("femvesicle").info("%s: failed with a lagged preconditioner, "
                                                         "rebuilding it", what)
                    self.lag.force()
                    continue
                if self.ksp.getConvergedReason() == PETSc.KSP.ConvergedReason.DIVERGED_PCSETUP_FAILED \
                        and not fresh_analysis:
                    # a factorization reuses the symbolic analysis (ordering, scaling) of the
                    # first matrix of this pattern; once the values have moved far from it the
                    # numerical factorization can fail where a fresh analysis succeeds (measured:
                    # Cn = 8 at t = 2.66, docs/implicit.md)
                    code, info = _factor_info(self.ksp)
                    more = ""
                    if code in MUMPS_WORKSPACE:
                        new = _raise_workspace(self.ksp.getOptionsPrefix())
                        more = (f", with ICNTL(14) = {new}" if new is not None
                                else f" (ICNTL(14) stays at its cap {MUMPS_WORKSPACE_MAX})")
                    logging.getLogger("femvesicle").info("%s: the preconditioner failed to build (%s); "
                                                         "redoing its analysis%s", what, info, more)
                    self._reset_pc()
                    fresh_analysis = True
                    continue
                raise
        self.lag.record(its)
        self.space.finish(self.x)
        if self.x is not self.w.vector:
            self.space.copy(self.x, self.w)
        self.w.x.scatter_forward()
        finite = bool(np.isfinite(self.w.x.array).all())
        if not self.space.V.mesh.comm.allreduce(finite, op=MPI.LAND):
            raise SolverError(f"{what}: non-finite solution; the state is left at the previous step")
        self.last = Record(its, self.lag.setups - builds, time.perf_counter() - t0)
        self.total = self.total + self.last
        return self.last

    def _reset_pc(self) -> None:
        """Free the preconditioner (a factorization: its symbolic analysis too), keeping
        its type and options; the next solve builds it from the current matrix."""
        A, P = self.ksp.getOperators()
        self.ksp.getPC().reset()
        self.ksp.setOperators(A, P)
        if self.after_reset is not None:  # e.g. a PCMG's interpolations, which the reset freed
            self.after_reset()
        self.lag.forget()

    def gather(self, w: fem.Function | None = None) -> None:
        """``fields`` into w (default: the work Function ``self.w``)."""
        w = self.w if w is None else w
        if self._maps is None:
            w.x.array[:] = self.fields[0].x.array
        else:
            for m, f in zip(self._maps, self.fields):
                w.x.array[m] = f.x.array

    def store(self, w: fem.Function | None = None) -> None:
        """w (default: the solution ``self.w``) into ``fields`` (the State)."""
        w = self.w if w is None else w
        if self._maps is None:
            self.fields[0].x.array[:] = w.x.array
        else:
            for m, f in zip(self._maps, self.fields):
                f.x.array[:] = w.x.array[m]

    def destroy(self) -> None:
        objs = [self.ksp, self.A, self.b] + ([self.x] if self.x is not self.w.vector else [])
        if self.op is not None and self.op is not self.A:
            objs.append(self.op)
        for obj in objs:
            obj.destroy()


class Projector(LinearSystem):
    """L² projection onto a scalar space: ∫ out v = ∫ rhs(v), mass matrix assembled
    once, CG + Jacobi (options prefix ``prefix``). ``space``: the ConstrainedSpace
    (periodic or plain) of V. ``out`` is ``self.w``."""

    def __init__(self, space, rhs, prefix: str, out: fem.Function | None = None):
        import ufl

        V = space.V
        u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
        dx = ufl.dx(domain=V.mesh)
        super().__init__(fem.form(ufl.inner(u, v) * dx), fem.form(rhs(v) * dx), space, prefix,
                         {"ksp_type": "cg", "pc_type": "jacobi", "ksp_rtol": 1e-12, "ksp_atol": 1e-14},
                         constant=True, fields=[out] if out is not None else ())

    @property
    def out(self) -> fem.Function:
        return self.w

    def __call__(self, what: str = "L2 projection") -> fem.Function:
        self.assemble_rhs()
        self.solve(what)
        if self.fields:
            self.store()
        return self.w
