"""Run configuration: a grouped TOML file loaded into frozen, typed, validated objects.

Each key is declared once, as a field of a section dataclass with :func:`key` (type, default, allowed values
or range, help text); loading, the per-key checks of :func:`validate`, :func:`describe_keys` and the key reference
docs/configuration.md derive from it. Adding a key is one line, e.g. ``checkpoint_every: int = key(0, "write
a checkpoint every this many steps (0: never)", ge=0)``; then ``python -m femvesicle.config --docs >
docs/configuration.md`` (a test fails while the reference is stale). Checks between keys are explicit in
:func:`validate`. Errors (:class:`ConfigError`) name the key and the allowed range; nothing is written
before validation passes.
"""
import dataclasses
import math
import operator
import sys
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import UnionType
from typing import Any, NamedTuple, Union, get_args, get_origin


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type or out of range."""


def key(default, help, *, choices=None, gt=None, ge=None, lt=None, le=None, default_doc=None, doc_range=None):
    """A key's declaration. Bounds (gt: >, ge: >=, ...) and choices apply to each entry of a tuple key; in a
    ``float | str`` key bounds apply to numbers, string choices to strings. default_doc: how the docs show a
    default None (derived when loading); doc_range: constraints with other keys (checked in validate())."""
    assert help and (gt is None or ge is None) and (lt is None or le is None), "one lower, one upper bound"
    meta = dict(help=help, choices=choices, gt=gt, ge=ge, lt=lt, le=le, default_doc=default_doc, doc_range=doc_range)
    if isinstance(default, (list, dict, set)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


# ---------------------------------------------------------------- sections
@dataclass(frozen=True)
class MeshConfig:
    """The box Ω and its mesh, refined in a band around the membrane."""
    dim: int = key(2, "space dimension", choices=(2, 3))
    half_lengths: tuple[float, ...] | None = key(None, "Ω = Π[−L_i, L_i]", gt=0, default_doc="[2, 2(, 2)]",
                                                 doc_range="dim entries")
    h_membrane: float | None = key(None, "cell size in the band around the membrane (3D: actual edge length)", gt=0,
                                   default_doc="0.025 (2D) / 2 eps_phi (3D)", doc_range="≤ 2 eps_phi")
    h_bulk: float | None = key(None, "cell size far from the membrane", gt=0, default_doc="0.25 (2D) / 0.4 (3D)",
                               doc_range="≥ h_membrane")
    band_width: float | None = key(None, "half-width of the refined band (distance to the initial membrane)",
                                   gt=0, default_doc="6 eps_phi")
    refine: str = key("band", "band: the refined shell; uniform: h_membrane everywhere", choices=("band", "uniform"))
    adapt: bool = key(False, "re-mesh around the current membrane when it nears the band's edge (docs/adaptivity.md)")
    remesher: str = key("gmsh", "with adapt: how the new mesh is made. gmsh: the graded gmsh band mesh (as the initial "
                        "mesh) sized by the distance to the current φ = 0 set; refine: a structured box Plaza-refined "
                        "around it (docs/adaptivity.md)", choices=("gmsh", "refine"))
    remesh_every: int = key(0, "with adapt: also re-mesh every this many steps (0: only on the band check)", ge=0)
    phi_transfer: str = key("profile", "with adapt: how φ moves to the new mesh. profile: ψ = atanh φ is interpolated "
                            "and φ = tanh ψ (the tanh profile is nearly linear in ψ; 5–30× smaller E_bend jump after "
                            "a re-mesh); nodal: φ itself (docs/adaptivity.md)", choices=("profile", "nodal"))
    degree: int = key(1, "Lagrange degree of φ, ω, g, c, ω_c, λ (the membrane and composition systems); p stays P1 "
                      "and u is P<velocity_degree>. 2 makes the discrete curvature ω converge on unstructured meshes "
                      "(docs/choices.md); XDMF output holds P1 interpolants", choices=(1, 2))
    velocity_degree: int = key(2, "Lagrange degree of u. 2: Taylor–Hood P2–P1; 1: equal-order P1–P1 with the "
                               "Brezzi–Pitkäranta pressure stabilization (forms/coupled.py; solver.coupling = "
                               "\"implicit\" only): 1.6× cheaper steps in 2D, 5× cheaper factorizations in 3D, θ within "
                               "0.12° of Taylor–Hood's in tank treading and shear_2d (docs/implicit.md, \"The P1–P1 velocity\")",
                               choices=(1, 2))


@dataclass(frozen=True)
class VesicleConfig:
    """The initial membrane. The vesicle plus max(band_width, 4 eps_phi) must fit inside the box."""
    shape: str | None = key(None, "initial membrane: circle, ellipse in 2D; sphere, ellipsoid in 3D", choices=(
        "circle", "ellipse", "sphere", "ellipsoid"), default_doc="ellipse (2D) / ellipsoid (3D)")
    radius: float = key(1.0, "radius of the circle / sphere", gt=0)
    axes: tuple[float, ...] | None = key(None, "semi-axes d1, d2(, d3) of the ellipse / ellipsoid (d1 along x before "
                                         "rotation); ignored by circle and sphere", gt=0,
                                         default_doc="[1, 0.7(, 0.7)]", doc_range="dim entries")
    center: tuple[float, ...] | None = key(None, "center of the vesicle", default_doc="origin", doc_range="dim entries")
    angle_deg: float = key(0.0, "rotation of d1 from x toward y (2D) / z (3D), the shear plane", ge=-90, le=90)
    profile: str = key("equilibrium", "equilibrium: φ = tanh(−d/(√2ε)); paper: the paper's tanh(−d/(2√2ε))",
                       choices=("equilibrium", "paper"))


@dataclass(frozen=True)
class CompositionConfig:
    """The initial lipid composition c on the membrane (+1 = l_d, −1 = l_o)."""
    init: str = key("caps", "uniform: c ≡ 2 a_ld − 1; random: each vertex +1 with probability a_ld, else −1; caps: "
                    "l_d caps at the tips; domains: symmetric l_o domains (femvesicle/initial.py)",
                    choices=("uniform", "random", "caps", "domains"))
    a_ld: float = key(0.5, "l_d area fraction ∫ζ(1+c)/2 / ∫ζ (domains: a_lo = 1 − a_ld)", ge=0, le=1,
                      doc_range="(0, 1) unless uniform")
    seed: int = key(0, "random init: seed (rank-independent)", ge=0)
    caps: int = key(1, "caps init: one cap at +x (1), or caps at both tips (2)", choices=(1, 2))
    n_domains: int = key(6, "domains init: number of symmetric l_o domains", ge=1, doc_range="6 or 12 in 3D")


@dataclass(frozen=True)
class PhysicsConfig:
    """Dimensionless parameters (docs/model.md); the defaults are its case V2."""
    Re: float = key(3e-4, "Reynolds number", gt=0)
    Ca: float = key(36.0, "bending capillary number μUL²/κ_lo", gt=0)
    Pe: float = key(1000.0, "Péclet number of the membrane φ (Step 1)", gt=0)
    Pe_Gamma: float = key(10.0, "Péclet number Pe_Γ of the composition c (Step 2)", gt=0)
    Cn: float = key(0.2, "line tension / viscous (Cn_Γ)", ge=0)
    Cs: float = key(27.0, "surface tension / viscous (Cs_Γ)", ge=0)
    kappa_B: float = key(1.0, "bending rigidity ratio κ_B = κ_ld/κ_lo", gt=0)
    sigma_S: float = key(1.0, "surface tension ratio σ_S = σ_ld/σ_lo", gt=0)
    c_saturation: float = key(0.0, "κ(c) and σ(c) read c on [−1, 1] and saturate it outside, within 1 + "
                              "c_saturation (forms/energy.py saturate; docs/choices.md); 0: the paper's linear laws "
                              "extrapolated", ge=0)
    c_potential: str = key("quartic", "the composition's well f(c) in ζ_c: quartic, the paper's (1 − c²)²/4; log, a "
                           "logarithmic (Flory–Huggins) well with minima at ±1 and the same line tension, singular at "
                           "±1/c* (1.044 at c_log_theta = 0.5), which keeps c in range where the bending drive pushes "
                           "it out (forms/energy.py f_log; docs/choices.md)", choices=("quartic", "log"))
    c_log_theta: float = key(0.5, "c_potential = log: the temperature ratio θ/θ_c; smaller is a deeper, stiffer well "
                             "with a bound 1/c* nearer 1 (0.3: 1.0026, 0.5: 1.044, 0.7: 1.21)", gt=0, lt=1)
    M_s: float = key(2000.0, "area penalty (M_s/2)(S − S₀)²/S₀", ge=0)
    xi: float = key(1.0, "inextensibility regularization ξ; not given in the paper: docs/choices.md", gt=0)
    gamma: float = key(1.0, "shear rate γ")
    mu_ratio: float = key(1.0, "viscosity ratio μ_in/μ_out", gt=0)
    flow: str = key("none", "none: u ≡ 0, no fluid solve; quiescent: Steps 1–4, walls at rest; shear: Steps 1–4, "
                    "walls at ±γH", choices=("none", "quiescent", "shear"))
    boundary: str = key("box_shear", "box_shear: the shear velocity on the whole box boundary; walls_periodic: the "
                        "paper's walls at y = ±H / z = ±H, periodic elsewhere (docs/fluid.md; docs/coupled.md for "
                        "what is periodic so far)", choices=("box_shear", "walls_periodic"))
    inextensibility: bool = key(True, "solve Step 4 for λ (false: λ ≡ 0, for comparison)")
    fix_membrane: bool = key(False, "hold φ fixed and u ≡ 0 (section 3.1)")


@dataclass(frozen=True)
class InterfaceConfig:
    """Widths of the diffuse interfaces."""
    eps_phi: float = key(0.05, "interface width ε_φ of the membrane φ", gt=0)
    eps_c: float = key(0.05, "interface width ε_c of the l_o/l_d line in c", gt=0)
    delta_zeta: float = key(1e-6, "the constant added to ζ where it multiplies the unknowns of the composition step",
                            gt=0, lt=1)
    c_well: str = key("taylor", "the double well's f'(c) in each composition step (split and implicit): taylor "
                      "(the paper's f'(cⁿ) + f''(cⁿ)(c − cⁿ)) or stabilized (f'(cⁿ) + (c − cⁿ): a slope 1 = max f''/2 "
                      "in place of f''(cⁿ), negative in the spinodal range |cⁿ| < 1/√3, so that the c system stays "
                      "positive definite; docs/composition.md) or implicit (f'(c) at the new c, solved by the coupled step's "
                      "Newton iteration: solver.coupling = implicit only; needed by physics.c_potential = log)",
                      choices=("taylor", "stabilized", "implicit"))
    reinit_every: float = key(0.0, "reset the profile tails of φ (|φ| > 0.9) to the equilibrium profile of its "
                              "φ = 0 set every this much time; ∫φ, ∫ζ_φ c kept (femvesicle/reinit.py, "
                              "docs/implicit.md); 0: never", ge=0)


@dataclass(frozen=True)
class TimeConfig:
    """Time stepping. With `dt = "auto"` each step is accepted or rejected by an accuracy estimate of φ and u
    (femvesicle/timestep.py, docs/coupled.md); a rejected step leaves no trace in the output."""
    dt: float | str = key(1e-3, "time step Δt, or \"auto\": chosen per step by the accuracy estimate (tol) "
                          "between dt_min and dt_max", gt=0, choices=("auto",))
    t_end: float = key(0.1, "end time (the default: 100 steps of the default dt); 0 is the set-up-only mode: "
                       "the vesicle is set up and its diagnostics and fields at t = 0 are written, no step is taken",
                       ge=0)
    dt_min: float = key(1e-5, "with dt = \"auto\": the first and the smallest step", gt=0)
    dt_max: float = key(0.05, "with dt = \"auto\": the largest step", gt=0)
    tol: float = key(1e-3, "with dt = \"auto\": the accepted local error per step, max |φ error|, "
                     "max |(1 − φ²)² c error| and (Re ≥ 0.01) max |u error| / (γ H) (docs/implicit.md)", gt=0)

    @property
    def auto(self) -> bool:
        return self.dt == "auto"

    @property
    def first_dt(self) -> float:
        """Δt of the first step (dt, or dt_min with "auto")."""
        return self.dt_min if self.auto else self.dt


@dataclass(frozen=True)
class OutputConfig:
    """What the run folder gets, and how often."""
    every: int = key(10, "write fields and diagnostics every this many steps (time.dt a number)", ge=1)
    interval: float = key(0.05, "with time.dt = \"auto\": write fields and diagnostics at multiples of this "
                          "time (the steps before each are evened out to land on it)", gt=0)
    xdmf: bool = key(True, "write the fields to fields.xdmf (false: diagnostics only); the series continues in "
                     "fields_<k>.xdmf after every re-mesh and, with checkpoints, after every checkpoint (README, "
                     "\"Long runs\")")
    checkpoint_every: int = key(0, "write a checkpoint to checkpoints/ every this many steps, and at the end of the "
                                "run (0: only when a signal or a solver failure stops the run); the newest two are "
                                "kept; `femvesicle run --resume RUN_DIR` continues from the newest good one", ge=0)


@dataclass(frozen=True)
class SolverConfig:
    """Linear solvers and variants of the split steps. PETSc options with the step's prefix (`-membrane_ksp_type
    gmres`, `-composition_pc_type ...`) override the defaults, on the command line or in `PETSC_OPTIONS`."""
    membrane: str | None = key(None, "membrane step (φ, ω, g) of the split scheme: direct (MUMPS LU every step), "
                        "iterative (GMRES preconditioned by a kept MUMPS LU, refactored when GMRES needs many "
                        "iterations) or block (FGMRES with the O(N) block preconditioner femvesicle.precond."
                        "MembranePC; experimental: converges at Ca = 36, not at Ca = 0.01 on fine meshes, "
                        "docs/implicit.md) or mg (FGMRES with the monolithic multigrid femvesicle.precond."
                        "MembraneMG: mesh-independent iterations at Ca = 0.01 and 36 with P1, 26–36× faster "
                        "than MUMPS on a 109k-dof 3D mesh; with P2 it converges on coarse meshes only, "
                        "docs/implicit.md)",
                        choices=("direct", "iterative", "block", "mg"), default_doc="mg (3D, P1) / direct")
    composition: str = key("direct", "composition step (c, ω_c) of the split scheme and of fixed-membrane runs: "
                           "direct (MUMPS LU every step) or iterative (GMRES preconditioned by the MUMPS LU of an "
                           "earlier step) or mg (FGMRES with the monolithic multigrid femvesicle.precond."
                           "MembraneMG: 4–11 iterations on every mesh measured, docs/composition.md); the "
                           "implicit coupling has c, ω_c in its own system",
                           choices=("direct", "iterative", "mg"))
    pressure_update: str = key("incremental", "incremental: the paper's p += p̃; rotational: docs/fluid.md (the shear "
                               "configurations use it, docs/coupled.md)", choices=("incremental", "rotational"))
    fluid: str = key("iterative", "tentative velocity. iterative: CG + one BoomerAMG V-cycle per velocity component, "
                     "scales to 3D (docs/fluid.md); direct: one MUMPS factorization reused while the matrix is "
                     "constant, the cheaper choice in 2D", choices=("iterative", "direct"))
    coupling: str = key("split", "split: the paper's four steps, membrane force and transport explicit (Δt bounded "
                        "by the capillary and bending limits, docs/coupled.md); implicit: membrane, flow and "
                        "composition in one nonlinear system per step (Newton), energy-stable for any Δt "
                        "(docs/implicit.md)",
                        choices=("split", "implicit"))
    coupled: str = key("anderson", "coupling = implicit, how the nonlinear system is solved. anderson: a kept MUMPS "
                       "LU of an earlier Jacobian applied once per iteration, accelerated by Anderson mixing, the "
                       "Jacobian refactored when the iteration stalls (docs/implicit.md, \"Anderson\"); iterative: "
                       "Newton, GMRES preconditioned by a kept MUMPS LU, refactored when GMRES needs many "
                       "iterations; direct: Newton, MUMPS LU every iteration; mg: Newton, FGMRES with the "
                       "monolithic multigrid femvesicle.precond.CoupledMG on the whole system (bounded iterations and "
                       "memory on 3D meshes, but slow; fails at Ca = 0.01; with mesh.velocity_degree = 1 it "
                       "converges in 3D at h ≥ eps_phi but not at h < eps_phi, nor in 2D, where its ILU smoother "
                       "diverges; docs/implicit.md)",
                       choices=("anderson", "iterative", "direct", "mg"))
    newton_max: int = key(10, "coupling = implicit: Newton iterations per step at most; not converged by then "
                          "is a solver failure (1: one linearized step, accepted as it is); the first step of a run, "
                          "from the initial state, may take 3 times as many; with coupled = anderson, 4 iterations "
                          "(one LU application each) count as one", ge=1)
    newton_tol: float = key(1e-6, "coupling = implicit: the iteration stops when max(|δφ|, |(1 − φ²)² δc|) of an "
                            "update (c weighted by ζ(φ)/ζ(0)), or with Newton the error it leaves (estimated "
                            "from the contraction), is below this; ∫ζ(φ)c is then restored exactly", gt=0)
    area: str = key("multiplier", "coupling = implicit: multiplier (a global tension solved in the step holds "
                    "S = S₀ to first order; the penalty M_s stays) or penalty (M_s alone)",
                    choices=("multiplier", "penalty"))
    lam_update: str = key("accumulate", "accumulate: λⁿ⁺¹ = λⁿ + δλ, an Uzawa iteration; paper: λⁿ⁺¹ = δλ "
                          "(docs/coupled.md, \"Local inextensibility\")", choices=("accumulate", "paper"))


@dataclass(frozen=True)
class Config:
    """A TOML file with the sections below; every key is optional (the default is used). `femvesicle config FILE`
    prints the resolved configuration; the run folder's `config.toml` is that resolved file. Unknown sections or
    keys, wrong types and out-of-range values stop the run with one message naming the key. Overrides: `--set
    section.key=value` (value read as TOML; bare words as strings)."""
    mesh: MeshConfig = field(default_factory=MeshConfig)
    vesicle: VesicleConfig = field(default_factory=VesicleConfig)
    composition: CompositionConfig = field(default_factory=CompositionConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    interface: InterfaceConfig = field(default_factory=InterfaceConfig)
    time: TimeConfig = field(default_factory=TimeConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {f.name: dataclasses.asdict(getattr(self, f.name)) for f in fields(self)}

    def to_toml(self) -> str:
        return dumps_toml(self.to_dict())

    def replace(self, **sections: dict[str, Any]) -> "Config":
        """A new validated Config with some keys changed: ``cfg.replace(time={"dt": 1e-4})``."""
        d = self.to_dict()
        for sec, kv in sections.items():
            if sec not in d:
                raise ConfigError(f"unknown config section [{sec}]; known: {', '.join(d)}")
            d[sec].update(kv)
        return from_dict(d)


SECTIONS = {f.name: f.default_factory for f in fields(Config)}  # type: ignore[misc]


# ---------------------------------------------------------------- parsing
def _base_type(tp):
    """(scalar types, is_tuple, optional) of a key's annotation, e.g. int, float | str, tuple[float, ...] | None."""
    parts = get_args(tp) if get_origin(tp) in (Union, UnionType) else (tp,)
    scalars = tuple(a for a in parts if a is not type(None))
    if get_origin(scalars[0]) is tuple:
        return get_args(scalars[0])[:1], True, len(scalars) < len(parts)
    return scalars, False, len(scalars) < len(parts)


_KINDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


def _coerce(name: str, value: Any, tp) -> Any:
    scalars, is_tuple, optional = _base_type(tp)
    if value is None:
        if optional:
            return None
        raise ConfigError(f"config: {name} must be set")

    def one(v, label):
        number = isinstance(v, (int, float)) and not isinstance(v, bool)
        for s in scalars:
            if s is float and number:
                if not math.isfinite(v):
                    raise ConfigError(f"config: {label} = {v!r} must be finite")
                return float(v)
            if (s is int and number and isinstance(v, int)) or (s in (bool, str) and isinstance(v, s)):
                return v
        raise ConfigError(f"config: {label} = {v!r} must be {' or '.join(_KINDS[s] for s in scalars)}")

    if is_tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config: {name} = {value!r} must be a list of numbers")
        return tuple(one(v, f"{name}[{i}]") for i, v in enumerate(value))
    return one(value, name)


def from_dict(d: dict[str, Any]) -> Config:
    """Build, resolve defaults and validate a Config from nested dicts (TOML layout)."""
    if not isinstance(d, dict):
        raise ConfigError("config: top level must be a table of sections")
    kwargs = {}
    for sec, value in d.items():
        if sec not in SECTIONS:
            raise ConfigError(f"config: unknown section [{sec}]; known sections: {', '.join(SECTIONS)}")
        if not isinstance(value, dict):
            raise ConfigError(f"config: [{sec}] must be a table of keys")
        cls = SECTIONS[sec]
        known = {f.name: f for f in fields(cls)}
        sec_kwargs = {}
        for name, v in value.items():
            if name not in known:
                raise ConfigError(f"config: unknown key {sec}.{name}; known keys in [{sec}]: {', '.join(known)}")
            sec_kwargs[name] = _coerce(f"{sec}.{name}", v, known[name].type)
        kwargs[sec] = cls(**sec_kwargs)
    cfg = Config(**kwargs)
    _check_keys(cfg)  # the given values, before defaults are derived from them
    cfg = _resolve(cfg)
    validate(cfg)
    return cfg


#: cell sizes when mesh.h_membrane / mesh.h_bulk are not given: 2D as the paper's 2D cases; 3D sized to run
#: here in minutes (the default ellipsoid: ~1.2e5 cells, ~2e4 P1 dofs, meshes/box.py: estimate_size)
DEFAULT_H_MEMBRANE_2D, DEFAULT_H_BULK_2D = 0.025, 0.25
DEFAULT_H_MEMBRANE_3D_EPS, DEFAULT_H_BULK_3D = 2.0, 0.4


def _resolve(cfg: Config) -> Config:
    """Fill the dimension-dependent defaults so the written config is explicit."""
    m, v, dim = cfg.mesh, cfg.vesicle, cfg.mesh.dim
    notes = []
    if m.h_membrane is None:
        h = DEFAULT_H_MEMBRANE_2D if dim == 2 else DEFAULT_H_MEMBRANE_3D_EPS * cfg.interface.eps_phi
        m = dataclasses.replace(m, h_membrane=h)
        if dim == 3:
            notes.append(f"mesh.h_membrane = {h:g} (3D default: {DEFAULT_H_MEMBRANE_3D_EPS:g} interface.eps_phi)")
    if m.h_bulk is None:
        hb = DEFAULT_H_BULK_2D if dim == 2 else DEFAULT_H_BULK_3D
        m = dataclasses.replace(m, h_bulk=hb)
        if dim == 3:
            notes.append(f"mesh.h_bulk = {hb:g} (3D default)")
    if m.half_lengths is None:
        m = dataclasses.replace(m, half_lengths=(2.0,) * dim)
    if m.band_width is None:
        m = dataclasses.replace(m, band_width=6.0 * cfg.interface.eps_phi)
    if v.shape is None:
        v = dataclasses.replace(v, shape="ellipse" if dim == 2 else "ellipsoid")
    if v.axes is None:
        v = dataclasses.replace(v, axes=(1.0, 0.7, 0.7)[:dim])
    if v.center is None:
        v = dataclasses.replace(v, center=(0.0,) * dim)
    sv = cfg.solver
    if sv.membrane is None:
        # MUMPS is as fast in 2D; in 3D the multigrid is 26–36× faster with P1, but it does not
        # converge with P2 on fine meshes (docs/implicit.md)
        mg = dim == 3 and m.degree == 1
        sv = dataclasses.replace(sv, membrane="mg" if mg else "direct")
        if mg:
            notes.append('solver.membrane = "mg" (3D P1 default)')
    out = dataclasses.replace(cfg, mesh=m, vesicle=v, solver=sv)
    object.__setattr__(out, "_notes", tuple(notes))  # not a field: not in the TOML, not compared
    return out


def applied_defaults(cfg: Config) -> tuple[str, ...]:
    """The dimension-dependent defaults :func:`_resolve` filled in when ``cfg`` was loaded (for the
    log), e.g. ``("mesh.h_membrane = 0.1 (3D default: 2 interface.eps_phi)", ...)``; empty for a
    config whose keys were all given (a run folder's config.toml)."""
    return getattr(cfg, "_notes", ())


def _check(ok: bool, msg: str) -> None:
    if not ok:
        raise ConfigError("config: " + msg)


_BOUNDS = {"gt": (operator.gt, ">", ">"), "ge": (operator.ge, ">=", "≥"),
           "lt": (operator.lt, "<", "<"), "le": (operator.le, "<=", "≤")}


def _range_text(m, docs: bool = False) -> str | None:
    """A key's bounds as text: '> 0', 'in [0, 1]' (docs: '≥ 0', '[0, 1]'); None without bounds."""
    b = [k for k in _BOUNDS if m[k] is not None]
    if len(b) == 2:
        lo, hi = b
        s = f"{'(' if lo == 'gt' else '['}{m[lo]:g}, {m[hi]:g}{')' if hi == 'lt' else ']'}"
        return s if docs else "in " + s
    return f"{_BOUNDS[b[0]][2 if docs else 1]} {m[b[0]]:g}" if b else None


def _check_key(label: str, m, v):
    """Check one value (each entry of a tuple) against its key's choices and bounds; None is unset."""
    if isinstance(v, tuple):
        return [_check_key(f"{label}[{k}]", m, x) for k, x in enumerate(v)]
    ch = m["choices"]
    if ch and v is not None and isinstance(v, str) == isinstance(ch[0], str):
        allowed = "one of " + ", ".join(ch) if isinstance(v, str) else " or ".join(map(str, ch))
        if isinstance(v, str) and _range_text(m):  # a number-or-string key, e.g. time.dt
            allowed = f"a number {_range_text(m)} or {allowed}"
        _check(v in ch, f"{label} = {v!r} must be {allowed}")
    if v is not None and not isinstance(v, (str, bool)) and _range_text(m):
        _check(all(m[k] is None or op(v, m[k]) for k, (op, _, _) in _BOUNDS.items()),
               f"{label} = {v!r} must be {_range_text(m)}")


def _check_keys(cfg: Config) -> None:
    for s in fields(cfg):
        for f in fields(sec := getattr(cfg, s.name)):
            _check_key(f"{s.name}.{f.name}", f.metadata, getattr(sec, f.name))


def validate(cfg: Config) -> None:
    """Raise ConfigError on the first bad value (naming key and range): per key, then between keys."""
    _check_keys(cfg)
    m, v, c, i = cfg.mesh, cfg.vesicle, cfg.composition, cfg.interface
    dim = m.dim
    _check(len(m.half_lengths) == dim, f"mesh.half_lengths has {len(m.half_lengths)} entries; mesh.dim = {dim} needs {dim}")
    _check(m.h_bulk >= m.h_membrane, f"mesh.h_bulk = {m.h_bulk} must be >= mesh.h_membrane = {m.h_membrane}")
    _check(m.h_membrane <= 2 * i.eps_phi,
           f"mesh.h_membrane = {m.h_membrane} must be <= 2 * interface.eps_phi = {2 * i.eps_phi} to resolve the membrane")

    want = {"circle": 2, "ellipse": 2, "sphere": 3, "ellipsoid": 3}[v.shape]
    _check(want == dim, f"vesicle.shape = {v.shape!r} needs mesh.dim = {want}, got {dim}")
    if v.shape in ("ellipse", "ellipsoid"):  # a circle or sphere has no axes: vesicle.axes is ignored
        _check(len(v.axes) == dim, f"vesicle.axes has {len(v.axes)} entries; mesh.dim = {dim} needs {dim}")
    _check(len(v.center) == dim, f"vesicle.center has {len(v.center)} entries; mesh.dim = {dim} needs {dim}")
    ext = vesicle_extent(cfg)
    margin = max(m.band_width, 4 * i.eps_phi)
    for k in range(dim):
        lo, hi = v.center[k] - ext[k] - margin, v.center[k] + ext[k] + margin
        _check(-m.half_lengths[k] <= lo and hi <= m.half_lengths[k],
               f"vesicle ({v.shape}, extent {ext[k]:.3g} along axis {k} plus band margin {margin:.3g}) "
               f"does not fit the box: needs [{lo:.3g}, {hi:.3g}] inside "
               f"[-{m.half_lengths[k]}, {m.half_lengths[k]}] (mesh.half_lengths[{k}])")

    _check(m.velocity_degree == 2 or cfg.solver.coupling == "implicit",
           f"mesh.velocity_degree = 1 needs solver.coupling = \"implicit\" (got {cfg.solver.coupling!r}): the split "
           "scheme's projection step is written for Taylor–Hood")
    coupled_newton = (cfg.solver.coupling == "implicit" and cfg.physics.flow != "none"
                      and not cfg.physics.fix_membrane)
    _check(i.c_well != "implicit" or coupled_newton,
           "interface.c_well = \"implicit\" needs the coupled Newton step (solver.coupling = \"implicit\" with "
           f"physics.flow != \"none\" and not physics.fix_membrane; got coupling = {cfg.solver.coupling!r}, flow = "
           f"{cfg.physics.flow!r}, fix_membrane = {cfg.physics.fix_membrane}): the split composition step is one "
           "linear solve")
    _check(i.c_well == "implicit" or cfg.physics.c_potential == "quartic",
           f"physics.c_potential = {cfg.physics.c_potential!r} needs interface.c_well = \"implicit\" (got "
           f"{i.c_well!r}): a slope of f' taken at cⁿ does not see the log well's singularity, and the first "
           "step of the 2D V3 analogue at Ca = 0.1 diverged with it (docs/choices.md)")
    if c.init in ("random", "caps", "domains"):
        _check(0.0 < c.a_ld < 1.0, f"composition.a_ld = {c.a_ld} must be in (0, 1) for init = {c.init!r}")
    t = cfg.time
    if t.auto:
        _check(t.dt_min <= t.dt_max, f"time.dt_min = {t.dt_min} must be <= time.dt_max = {t.dt_max}")
    if c.init == "domains" and dim == 3:
        _check(c.n_domains in (6, 12), f"composition.n_domains = {c.n_domains} must be 6 or 12 in 3D (octahedron, icosahedron)")


#: Below these Ca a fixed mesh holds a shape near its initial angle (grid pinning, measured on
#: the 2D V3 analogue at ε = 0.1, docs/implicit.md "Grid pinning at low Ca"): the pinning
#: number P of benchmarks/grid_pinning.py is 0.375/Ca on the band mesh at h = ε and 0.069/Ca on
#: the uniform one, and the runs rotated freely only where P <= 2.
PINNING_CA = {"band": 0.2, "uniform": 0.035}


def advisories(cfg: Config) -> list[str]:
    """Warnings for a valid config whose results are likely wrong for a known, measured reason
    (logged at the start of a run; nothing is refused)."""
    m, ph = cfg.mesh, cfg.physics
    out = []
    moving = ph.flow != "none" and not ph.fix_membrane
    remeshed = m.adapt and m.remesh_every > 0
    where = "(docs/implicit.md, \"Grid pinning at low Ca\")"
    if not moving or remeshed:
        return out
    if m.dim == 3 and ph.Ca < PINNING_CA["band"]:
        out.append(
            f"grid pinning: at physics.Ca = {ph.Ca:g} (< {PINNING_CA['band']:g}) a fixed unstructured mesh holds the "
            "shape near its first angle (2D V3 analogue: theta = 0.33 deg on the band mesh against 19.8 deg on a "
            "lattice); no fixed 3D mesh here is known to be free of it (benchmarks/grid_pinning.py: P = 9.6/Ca on "
            f"v3_small's mesh, free runs had P <= 2): check this mesh with benchmarks/grid_pinning.py {where}")
    elif m.refine == "band" and ph.Ca < PINNING_CA["band"]:
        out.append(
            f"grid pinning: at physics.Ca = {ph.Ca:g} (< {PINNING_CA['band']:g}) a band mesh kept round one "
            "membrane position holds the shape there (2D V3 analogue, homogeneous, Ca = 0.035: theta = 0.33 deg on "
            "the fixed band mesh against 19.8 deg on a uniform one); use mesh.refine = \"uniform\" or re-mesh as "
            f"it moves (mesh.adapt = true, mesh.remesh_every = 50; each re-mesh kicks the shape at low Ca) {where}")
    elif m.refine == "uniform" and ph.Ca < PINNING_CA["uniform"] and m.h_membrane >= cfg.interface.eps_phi:
        out.append(
            f"grid pinning: at physics.Ca = {ph.Ca:g} (< {PINNING_CA['uniform']:g}) a uniform mesh with "
            f"h = {m.h_membrane:g} >= eps_phi holds the shape near its first angle (2D V3 analogue, homogeneous, "
            f"Ca = 0.01: theta = 1.86 deg against 19.8 deg at Ca = 0.035); refine to h <= eps_phi/2 {where}")
    return out


def vesicle_extent(cfg: Config) -> tuple[float, ...]:
    """Half-extent of the (rotated) vesicle along each box axis."""
    v, dim = cfg.vesicle, cfg.mesh.dim
    a = (v.radius,) * dim if v.shape in ("circle", "sphere") else v.axes
    th = math.radians(v.angle_deg)
    shear = 1 if dim == 2 else 2  # rotation is in the x-(y|z) shear plane
    ext = list(a)
    ext[0] = math.hypot(a[0] * math.cos(th), a[shear] * math.sin(th))
    ext[shear] = math.hypot(a[0] * math.sin(th), a[shear] * math.cos(th))
    return tuple(ext)


# ---------------------------------------------------------------- loading
def parse_override(text: str) -> tuple[str, str, Any]:
    """``section.key=value`` -> (section, key, value); value is read as TOML, else as a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    lhs, rhs = text.split("=", 1)
    if lhs.count(".") != 1:
        raise ConfigError(f"--set {text!r}: expected section.key=value (one dot)")
    sec, key = (s.strip() for s in lhs.split("."))
    rhs = rhs.strip()
    try:
        value = tomllib.loads(f"v = {rhs}")["v"]
    except tomllib.TOMLDecodeError:
        value = rhs
    return sec, key, value


DEFAULT_RUN = Path(__file__).with_name("configs") / "default.toml"


def load(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Load a TOML config (None: the built-in default) and apply ``section.key=value`` overrides."""
    d: dict[str, dict[str, Any]] = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file {path} does not exist")
        try:
            d = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"config file {path}: not valid TOML: {e}") from None
    for text in overrides:
        sec, key, value = parse_override(text)
        if not isinstance(d.setdefault(sec, {}), dict):
            raise ConfigError(f"config: [{sec}] must be a table of keys")
        d[sec][key] = value
    return from_dict(d)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")


def dumps_toml(d: dict[str, dict[str, Any]]) -> str:
    """Write the nested section dict as TOML (scalars and flat lists only)."""
    out = []
    for sec, kv in d.items():
        out.append(f"[{sec}]")
        out += [f"{k} = {_toml_value(v)}" for k, v in kv.items() if v is not None]
        out.append("")
    return "\n".join(out)


# ---------------------------------------------------------------- description
def choices(section: str, name: str) -> tuple:
    """The allowed values of a key, e.g. ``choices("physics", "boundary")``."""
    return next(f.metadata["choices"] for f in fields(SECTIONS[section]) if f.name == name)


class KeyInfo(NamedTuple):
    key: str
    type: str  # "float", "int", "bool", "str", "list[float]", "float | str", ...
    default: Any  # None: derived from other keys when the config is loaded (doc_default says how)
    allowed: str  # choices, bounds and constraints involving other keys, as text
    help: str
    doc_default: str  # the default as the docs show it


def describe_keys() -> dict[str, list[KeyInfo]]:
    """Per section, every key with its type, default, allowed values and help (from the declarations)."""
    out = {}
    for sec, cls in SECTIONS.items():
        out[sec] = []
        for f in fields(cls):
            m, (scalars, is_tuple, _) = f.metadata, _base_type(f.type)
            t = " | ".join(s.__name__ for s in scalars)
            allowed = ["true, false" if bool in scalars else None, ", ".join(map(str, m["choices"] or ())),
                       _range_text(m, docs=True), m["doc_range"]]
            default = getattr(cls(), f.name)
            out[sec].append(KeyInfo(f.name, f"list[{t}]" if is_tuple else t, default,
                                    "; ".join(a for a in allowed if a) or " or ".join(_KINDS[s] for s in scalars),
                                    m["help"], m["default_doc"] or _toml_value(default)))
    return out


def docs_markdown() -> str:
    """docs/configuration.md: the intro (Config's docstring), then per section its docstring and key table."""
    out = ["# Configuration", "", " ".join(Config.__doc__.split()), "", "This page is generated from the key "
           "declarations in `femvesicle/config.py`: edit those, then run `python -m femvesicle.config --docs > "
           "docs/configuration.md`.", ""]
    for sec, keys in describe_keys().items():
        out += [f"## [{sec}]", "", " ".join(SECTIONS[sec].__doc__.split()), "",
                "| key | default | allowed | meaning |", "|---|---|---|---|"]
        out += ["| " + " | ".join(s.replace("|", "\\|") for s in (k.key, k.doc_default, k.allowed, k.help)) + " |"
                for k in keys]
        out.append("")
    return "\n".join(out)


if __name__ == "__main__":
    if sys.argv[1:] != ["--docs"]:
        sys.exit("usage: python -m femvesicle.config --docs > docs/configuration.md")
    print(docs_markdown(), end="")
