"""PETSc KSP set-up shared by the split steps: an options prefix per step, user
options override the defaults, and a converged reason <= 0 is an error."""
from __future__ import annotations

from mpi4py import MPI
from petsc4py import PETSc


class SolverError(RuntimeError):
    """A linear solve did not converge (PETSc converged reason <= 0) or produced NaN."""


REASONS = {v: k for k, v in vars(PETSc.KSP.ConvergedReason).items() if isinstance(v, int)}

#: MUMPS LU; icntl_14 raises the workspace (three-field systems failed to factor
#: without it, PLATFORM.md), icntl_24 detects null pivots.
DIRECT = {
    "ksp_type": "preonly",
    "pc_type": "lu",
    "pc_factor_mat_solver_type": "mumps",
    "mat_mumps_icntl_14": 200,
    "mat_mumps_icntl_24": 1,
}


def has_mumps() -> bool:
    return PETSc.Sys.hasExternalPackage("mumps")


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
        if (prefix, key) in _DEFAULTED or not opts.hasName(prefix + key):
            opts.setValue(prefix + key, value)
            _DEFAULTED[(prefix, key)] = opts.getString(prefix + key)
    ksp = PETSc.KSP().create(comm)
    ksp.setOptionsPrefix(prefix)
    if A is not None:
        ksp.setOperators(A, P)
    ksp.setFromOptions()
    return ksp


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
    with the current one, on ``force()``, and for a KSP of type preonly (a stale
    factorization would be the solution operator) always.

    ``setups`` counts the preconditioner builds, as PETSc does them: a solve with a
    matrix whose state changed since the last build and reuse off."""

    def __init__(self, ksp: PETSc.KSP, max_age: int, growth: float = 1.5):
        self.ksp, self.growth = ksp, growth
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

    def prepare(self) -> None:
        """Call right before the solve: decide reuse, count a build."""
        state = self.ksp.getOperators()[1].stateGet()
        if state == self._state:  # the matrix of the last build: PETSc keeps the PC anyway
            self.reused = False
            return
        if state != self._seen:
            self._age += 1  # re-assembled since the last solve
        self._seen = state
        stale = (self._base is not None and not self._force and self._age < self.max_age
                 and self._last <= self.growth * self._base)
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
