"""Run configuration: a grouped TOML file loaded into frozen, typed, validated objects.

Sections and keys (defaults follow ../shared/MODEL.md, case V2, unless noted)::

    [mesh]        dim, half_lengths, h_membrane, h_bulk, band_width, refine, adapt,
                  remesher, remesh_every, phi_transfer, degree
    [vesicle]     shape, radius, axes, center, angle_deg, profile
    [composition] init, a_ld, seed, caps, n_domains
    [physics]     Re, Ca, Pe, Pe_Gamma, Cn, Cs, kappa_B, sigma_S, M_s, xi, gamma,
                  mu_ratio, flow, fix_membrane
    [interface]   eps_phi, eps_c, delta_zeta
    [time]        dt, t_end
    [output]      every, xdmf
    [solver]      membrane, composition

Every key is documented in docs/configuration.md. Unknown keys, wrong types and
out-of-range values raise :class:`ConfigError` naming the key and the allowed
range; nothing is written before validation passes.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, get_args, get_origin


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type or out of range."""


# ---------------------------------------------------------------- sections
@dataclass(frozen=True)
class MeshConfig:
    dim: int = 2  # 2 or 3
    half_lengths: tuple[float, ...] | None = None  # Omega = prod [-L_i, L_i]; default 2 per axis
    h_membrane: float = 0.025  # cell size in the band around the membrane
    h_bulk: float = 0.25  # cell size far from the membrane
    band_width: float | None = None  # half-width of the refined band; default 6 eps_phi
    refine: str = "band"  # "band" (refined shell) or "uniform" (h_membrane everywhere)
    adapt: bool = False  # re-mesh around the current membrane when it nears the band's edge
    remesher: str = "gmsh"  # with adapt: "gmsh" (graded band mesh) or "refine" (Plaza-refined structured box)
    remesh_every: int = 0  # with adapt: also re-mesh every this many steps (0: only on the band check)
    phi_transfer: str = "profile"  # with adapt: "profile" (interpolate atanh phi) or "nodal" (phi itself)
    degree: int = 1  # Lagrange degree of the scalar phase-field fields (phi, omega, g, c, omega_c, lam)


@dataclass(frozen=True)
class VesicleConfig:
    shape: str | None = None  # circle, ellipse (2D); sphere, ellipsoid (3D); default ellipse/ellipsoid
    radius: float = 1.0  # circle / sphere
    axes: tuple[float, ...] | None = None  # semi-axes d1, d2(, d3); default (1, 0.7(, 0.7))
    center: tuple[float, ...] | None = None  # default origin
    angle_deg: float = 0.0  # rotation of the long axis from x toward the shear direction (y in 2D, z in 3D)
    profile: str = "equilibrium"  # tanh(r/(sqrt2 eps)); "paper": tanh(r/(2 sqrt2 eps))


@dataclass(frozen=True)
class CompositionConfig:
    init: str = "caps"  # uniform, random, caps, domains
    a_ld: float = 0.5  # l_d area fraction (domains: a_lo = 1 - a_ld)
    seed: int = 0  # random init
    caps: int = 1  # caps init: 1 (+x tip) or 2 (both tips)
    n_domains: int = 6  # domains init: number of l_o domains


@dataclass(frozen=True)
class PhysicsConfig:
    Re: float = 3e-4
    Ca: float = 36.0
    Pe: float = 1000.0
    Pe_Gamma: float = 10.0
    Cn: float = 0.2
    Cs: float = 27.0
    kappa_B: float = 1.0
    sigma_S: float = 1.0
    M_s: float = 2000.0
    xi: float = 1.0  # not given in the paper: docs/choices.md
    gamma: float = 1.0
    mu_ratio: float = 1.0  # mu_in / mu_out
    flow: str = "none"  # none (u ≡ 0, no fluid solve), quiescent (fluid solved, walls at rest), shear
    boundary: str = "box_shear"  # box_shear (shear on the whole box boundary) or walls_periodic (paper)
    inextensibility: bool = True  # solve Step 4 for λ (false: λ ≡ 0, for comparison)
    fix_membrane: bool = False


@dataclass(frozen=True)
class InterfaceConfig:
    eps_phi: float = 0.05
    eps_c: float = 0.05
    delta_zeta: float = 1e-6  # regularization of zeta where it multiplies unknowns


@dataclass(frozen=True)
class TimeConfig:
    dt: float = 1e-3
    t_end: float = 0.0  # 0: set up and write diagnostics only


@dataclass(frozen=True)
class OutputConfig:
    every: int = 10  # write fields and diagnostics every this many steps
    xdmf: bool = True


@dataclass(frozen=True)
class SolverConfig:
    membrane: str = "direct"  # direct (MUMPS) or iterative
    composition: str = "direct"
    pressure_update: str = "incremental"  # the paper's p += p~, or "rotational" (docs/fluid.md)
    fluid: str = "iterative"  # tentative velocity: CG + BoomerAMG, or "direct" (MUMPS, reused)
    lam_update: str = "accumulate"  # lam += increment (Uzawa), or "paper": lam = increment (docs/fluid.md)


@dataclass(frozen=True)
class Config:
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

CHOICES = {
    ("mesh", "refine"): ("band", "uniform"),
    ("mesh", "remesher"): ("gmsh", "refine"),
    ("mesh", "phi_transfer"): ("profile", "nodal"),
    ("vesicle", "shape"): ("circle", "ellipse", "sphere", "ellipsoid"),
    ("vesicle", "profile"): ("equilibrium", "paper"),
    ("composition", "init"): ("uniform", "random", "caps", "domains"),
    ("physics", "flow"): ("none", "quiescent", "shear"),
    ("physics", "boundary"): ("box_shear", "walls_periodic"),
    ("solver", "pressure_update"): ("incremental", "rotational"),
    ("solver", "lam_update"): ("accumulate", "paper"),
    ("solver", "fluid"): ("iterative", "direct"),
    ("solver", "membrane"): ("direct", "iterative"),
    ("solver", "composition"): ("direct", "iterative"),
}


# ---------------------------------------------------------------- parsing
def _base_type(tp):
    """(scalar type, is_tuple, optional) for an annotation string resolved by dataclasses."""
    if isinstance(tp, str):
        tp = eval(tp, {"tuple": tuple, "float": float, "int": int, "str": str, "bool": bool})
    optional = False
    args = get_args(tp)
    if args and type(None) in args:
        optional = True
        tp = next(a for a in args if a is not type(None))
    if get_origin(tp) is tuple:
        return get_args(tp)[0], True, optional
    return tp, False, optional


def _coerce(name: str, value: Any, tp) -> Any:
    scalar, is_tuple, optional = _base_type(tp)
    if value is None:
        if optional:
            return None
        raise ConfigError(f"config: {name} must be set")

    def one(v, label):
        if scalar is bool:
            if not isinstance(v, bool):
                raise ConfigError(f"config: {label} = {v!r} must be true or false")
            return v
        if scalar is int:
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"config: {label} = {v!r} must be an integer")
            return v
        if scalar is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"config: {label} = {v!r} must be a number")
            if not math.isfinite(v):
                raise ConfigError(f"config: {label} = {v!r} must be finite")
            return float(v)
        if scalar is str:
            if not isinstance(v, str):
                raise ConfigError(f"config: {label} = {v!r} must be a string")
            return v
        raise TypeError(scalar)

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
        for key, v in value.items():
            if key not in known:
                raise ConfigError(f"config: unknown key {sec}.{key}; known keys in [{sec}]: {', '.join(known)}")
            sec_kwargs[key] = _coerce(f"{sec}.{key}", v, known[key].type)
        kwargs[sec] = cls(**sec_kwargs)
    cfg = Config(**kwargs)
    cfg = _resolve(cfg)
    validate(cfg)
    return cfg


def _resolve(cfg: Config) -> Config:
    """Fill the dimension-dependent defaults so the written config is explicit."""
    dim = cfg.mesh.dim
    if dim not in (2, 3):
        raise ConfigError(f"config: mesh.dim = {dim} must be 2 or 3")
    m, v = cfg.mesh, cfg.vesicle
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
    return dataclasses.replace(cfg, mesh=m, vesicle=v)


def _check(ok: bool, msg: str) -> None:
    if not ok:
        raise ConfigError("config: " + msg)


def validate(cfg: Config) -> None:
    """Raise ConfigError on the first out-of-range value (naming key and allowed range)."""
    for (sec, key), allowed in CHOICES.items():
        val = getattr(getattr(cfg, sec), key)
        _check(val in allowed, f"{sec}.{key} = {val!r} must be one of {', '.join(allowed)}")
    m, v, c, p, i, t, o = (cfg.mesh, cfg.vesicle, cfg.composition, cfg.physics,
                           cfg.interface, cfg.time, cfg.output)
    dim = m.dim
    _check(i.eps_phi > 0, f"interface.eps_phi = {i.eps_phi} must be > 0")
    _check(i.eps_c > 0, f"interface.eps_c = {i.eps_c} must be > 0")
    _check(0 < i.delta_zeta < 1, f"interface.delta_zeta = {i.delta_zeta} must be in (0, 1)")
    _check(len(m.half_lengths) == dim, f"mesh.half_lengths has {len(m.half_lengths)} entries; mesh.dim = {dim} needs {dim}")
    for k, L in enumerate(m.half_lengths):
        _check(L > 0, f"mesh.half_lengths[{k}] = {L} must be > 0")
    _check(m.h_membrane > 0, f"mesh.h_membrane = {m.h_membrane} must be > 0")
    _check(m.h_bulk >= m.h_membrane, f"mesh.h_bulk = {m.h_bulk} must be >= mesh.h_membrane = {m.h_membrane}")
    _check(m.band_width > 0, f"mesh.band_width = {m.band_width} must be > 0")
    _check(m.remesh_every >= 0, f"mesh.remesh_every = {m.remesh_every} must be >= 0")
    _check(m.degree in (1, 2), f"mesh.degree = {m.degree} must be 1 or 2")
    _check(m.h_membrane <= 2 * i.eps_phi,
           f"mesh.h_membrane = {m.h_membrane} must be <= 2 * interface.eps_phi = {2 * i.eps_phi} to resolve the membrane")

    want = {"circle": 2, "ellipse": 2, "sphere": 3, "ellipsoid": 3}[v.shape]
    _check(want == dim, f"vesicle.shape = {v.shape!r} needs mesh.dim = {want}, got {dim}")
    _check(v.radius > 0, f"vesicle.radius = {v.radius} must be > 0")
    _check(len(v.axes) == dim, f"vesicle.axes has {len(v.axes)} entries; mesh.dim = {dim} needs {dim}")
    for k, a in enumerate(v.axes):
        _check(a > 0, f"vesicle.axes[{k}] = {a} must be > 0")
    _check(len(v.center) == dim, f"vesicle.center has {len(v.center)} entries; mesh.dim = {dim} needs {dim}")
    _check(-90.0 <= v.angle_deg <= 90.0, f"vesicle.angle_deg = {v.angle_deg} must be in [-90, 90]")
    ext = vesicle_extent(cfg)
    margin = max(m.band_width, 4 * i.eps_phi)
    for k in range(dim):
        lo, hi = v.center[k] - ext[k] - margin, v.center[k] + ext[k] + margin
        _check(-m.half_lengths[k] <= lo and hi <= m.half_lengths[k],
               f"vesicle ({v.shape}, extent {ext[k]:.3g} along axis {k} plus band margin {margin:.3g}) "
               f"does not fit the box: needs [{lo:.3g}, {hi:.3g}] inside "
               f"[-{m.half_lengths[k]}, {m.half_lengths[k]}] (mesh.half_lengths[{k}])")

    _check(0.0 <= c.a_ld <= 1.0, f"composition.a_ld = {c.a_ld} must be in [0, 1]")
    if c.init in ("random", "caps", "domains"):
        _check(0.0 < c.a_ld < 1.0, f"composition.a_ld = {c.a_ld} must be in (0, 1) for init = {c.init!r}")
    _check(c.seed >= 0, f"composition.seed = {c.seed} must be >= 0")
    _check(c.caps in (1, 2), f"composition.caps = {c.caps} must be 1 or 2")
    _check(c.n_domains >= 1, f"composition.n_domains = {c.n_domains} must be >= 1")
    if c.init == "domains" and dim == 3:
        _check(c.n_domains in (6, 12), f"composition.n_domains = {c.n_domains} must be 6 or 12 in 3D (octahedron, icosahedron)")

    for key in ("Re", "Ca", "Pe", "Pe_Gamma", "kappa_B", "sigma_S", "xi", "mu_ratio"):
        val = getattr(p, key)
        _check(val > 0, f"physics.{key} = {val} must be > 0")
    for key in ("Cn", "Cs", "M_s"):
        val = getattr(p, key)
        _check(val >= 0, f"physics.{key} = {val} must be >= 0")

    _check(t.dt > 0, f"time.dt = {t.dt} must be > 0")
    _check(t.t_end >= 0, f"time.t_end = {t.t_end} must be >= 0")
    _check(o.every >= 1, f"output.every = {o.every} must be >= 1")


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


def dumps_toml(d: dict[str, dict[str, Any]]) -> str:
    """Write the nested section dict as TOML (scalars and flat lists only)."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        raise TypeError(f"cannot write {v!r} to TOML")

    out = []
    for sec, kv in d.items():
        out.append(f"[{sec}]")
        out += [f"{k} = {val(v)}" for k, v in kv.items() if v is not None]
        out.append("")
    return "\n".join(out)
