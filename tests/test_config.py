"""Configuration: defaults, overrides, the resolved file, and clear errors for bad input."""
import pytest

from femvesicle import config
from femvesicle.config import ConfigError


def test_defaults_match_model():
    cfg = config.load()
    p = cfg.physics
    # MODEL.md case V2
    assert (p.Re, p.Ca, p.Pe, p.Pe_Gamma, p.Cs, p.M_s, p.gamma, p.mu_ratio) == (3e-4, 36, 1000, 10, 27, 2000, 1, 1)
    assert cfg.interface.eps_phi == cfg.interface.eps_c == 0.05
    assert cfg.mesh.dim == 2 and cfg.vesicle.shape == "ellipse" and cfg.mesh.half_lengths == (2.0, 2.0)
    assert cfg.mesh.band_width == pytest.approx(6 * 0.05)


def test_dimension_dependent_defaults():
    cfg = config.load(overrides=["mesh.dim=3"])
    assert cfg.vesicle.shape == "ellipsoid" and cfg.vesicle.axes == (1.0, 0.7, 0.7)
    assert cfg.mesh.half_lengths == (2.0, 2.0, 2.0) and cfg.vesicle.center == (0.0, 0.0, 0.0)
    # 3D-sized cells unless given (2 eps_phi, the coarsest allowed; h_bulk 0.4), stated for the log
    assert (cfg.mesh.h_membrane, cfg.mesh.h_bulk) == (0.1, 0.4)
    assert config.applied_defaults(cfg) == ("mesh.h_membrane = 0.1 (3D default: 2 interface.eps_phi)",
                                            "mesh.h_bulk = 0.4 (3D default)",
                                            'solver.membrane = "mg" (3D P1 default)')
    c2 = config.load(overrides=["mesh.dim=3", "interface.eps_phi=0.08", "mesh.h_bulk=0.5", "solver.membrane='direct'"])
    assert (c2.mesh.h_membrane, c2.mesh.h_bulk) == (0.16, 0.5) and len(config.applied_defaults(c2)) == 1
    # the membrane multigrid is the 3D default with P1 only (docs/implicit.md); 2D keeps MUMPS
    assert cfg.solver.membrane == "mg"
    assert config.load(overrides=["mesh.dim=3", "mesh.degree=2"]).solver.membrane == "direct"
    two = config.load()
    assert (two.mesh.h_membrane, two.mesh.h_bulk) == (0.025, 0.25) and config.applied_defaults(two) == ()
    assert two.solver.membrane == "direct"
    # the resolved file gives every key: no defaults are applied when it is loaded again
    assert config.applied_defaults(config.from_dict(cfg.to_dict())) == ()
    assert config.from_dict(cfg.to_dict()) == cfg


def test_sphere_and_circle_ignore_axes():
    """A sphere has no axes to give: vesicle.axes of the wrong length (the built-in default
    run's 2D file with --set mesh.dim=3) is ignored, not an error."""
    cfg = config.load(config.DEFAULT_RUN, ["mesh.dim=3", "vesicle.shape=sphere"])
    assert cfg.vesicle.shape == "sphere" and cfg.mesh.dim == 3 and cfg.mesh.h_membrane == 0.1
    cfg = config.load(overrides=["mesh.dim=3", "vesicle.shape=sphere", "vesicle.axes=[1.0, 0.7]"])
    assert config.vesicle_extent(cfg) == (1.0, 1.0, 1.0)
    config.load(overrides=["vesicle.shape=circle", "vesicle.axes=[3.0, 2.0, 1.0]"])
    with pytest.raises(ConfigError, match="vesicle.axes has 2 entries; mesh.dim = 3 needs 3"):
        config.load(overrides=["mesh.dim=3", "vesicle.axes=[1.0, 0.7]"])  # an ellipsoid needs them


def test_t_end_default_runs_and_setup_only_is_explicit():
    from femvesicle.run import run_mode

    assert config.load().time.t_end == 0.1 and run_mode(config.load()) == "no-flow"
    assert run_mode(config.load(overrides=["time.t_end=0"])) == "setup"
    assert config.load(config.DEFAULT_RUN).time.t_end == 0.5


def test_checkpoint_key_and_config_estimate_line(capsys):
    from femvesicle.cli import main

    assert config.load().output.checkpoint_every == 0
    assert config.load(overrides=["output.checkpoint_every=50"]).output.checkpoint_every == 50
    with pytest.raises(ConfigError, match="output.checkpoint_every"):
        config.load(overrides=["output.checkpoint_every=-1"])
    assert main(["config", "--set", "mesh.dim=3", "--set", "vesicle.shape=sphere"]) == 0
    out = capsys.readouterr().out
    import re
    import tomllib

    m = re.search(r"^# estimate: (\d+) cells, (\d+) P1 dofs, about ([\d.]+) GB", out, flags=re.M)
    assert m and 1e5 < int(m.group(1)) < 3e5 and int(m.group(2)) > 1e4, out
    assert tomllib.loads(out)["mesh"]["h_membrane"] == 0.1  # the output is still TOML


def test_overrides_and_roundtrip(tmp_path):
    cfg = config.load(overrides=["physics.Ca=0.03", "vesicle.shape=circle", "composition.init='random'",
                                 "time.dt=5e-4", "physics.fix_membrane=true"])
    assert cfg.physics.Ca == 0.03 and cfg.vesicle.shape == "circle" and cfg.physics.fix_membrane
    f = tmp_path / "c.toml"
    f.write_text(cfg.to_toml())
    assert config.load(f) == cfg  # the resolved config reproduces the run
    assert cfg.replace(time={"dt": 1e-2}).time.dt == 1e-2


def test_int_accepted_for_float_and_frozen():
    cfg = config.load(overrides=["physics.Ca=36"])
    assert isinstance(cfg.physics.Ca, float)
    with pytest.raises(Exception):
        cfg.physics.Ca = 1.0


BAD = [
    # (file text or override list, words the message must contain)
    ("[mesh]\ndimm = 2\n", ["mesh.dimm", "known keys"]),
    ("[meshes]\ndim = 2\n", ["[meshes]", "known sections"]),
    ("[interface]\neps_phi = 0.0\n", ["interface.eps_phi", "> 0"]),
    ("[interface]\neps_phi = -0.05\n", ["interface.eps_phi", "> 0"]),
    ("[composition]\na_ld = 1.5\n", ["composition.a_ld", "[0, 1]"]),
    ("[composition]\na_ld = -0.1\n", ["composition.a_ld", "[0, 1]"]),
    ("[time]\ndt = 0\n", ["time.dt", "> 0"]),
    ("[time]\ndt = \"small\"\n", ["time.dt", "number"]),
    ("[vesicle]\naxes = [1.9, 0.7]\n", ["does not fit the box", "mesh.half_lengths[0]"]),
    ("[mesh]\ndim = 3\n[vesicle]\naxes = [1.0, 0.7, 1.8]\n", ["does not fit the box"]),
    ("[vesicle]\nshape = \"cube\"\n", ["vesicle.shape", "circle", "ellipsoid"]),
    ("[vesicle]\nshape = \"sphere\"\n", ["vesicle.shape", "mesh.dim = 3"]),
    ("[mesh]\ndim = 4\n", ["mesh.dim", "2 or 3"]),
    ("[mesh]\nh_membrane = 0.2\n", ["mesh.h_membrane", "eps_phi"]),
    ("[physics]\nflow = \"poiseuille\"\n", ["physics.flow", "shear"]),
    ("[mesh]\nremesher = \"delaunay\"\n", ["mesh.remesher", "'delaunay'", "gmsh, refine"]),
    ("[physics]\nfix_membrane = 1\n", ["physics.fix_membrane", "true or false"]),
    ("[physics]\nCa = -1\n", ["physics.Ca", "> 0"]),
    ("[output]\nevery = 0\n", ["output.every", ">= 1"]),
    ("[output]\nevery = 2.5\n", ["output.every", "integer"]),
    ("[vesicle]\naxes = [1.0]\n", ["vesicle.axes", "2"]),
    ("[mesh]\nvelocity_degree = 1\n", ["mesh.velocity_degree = 1", "solver.coupling"]),
    ("[mesh]\nvelocity_degree = 3\n", ["mesh.velocity_degree", "1 or 2"]),
    ("[physics]\nc_potential = \"log\"\n", ["physics.c_potential = 'log'", "interface.c_well = \"implicit\""]),
    ("[interface]\nc_well = \"implicit\"\n", ["interface.c_well = \"implicit\"", "coupling = 'split'"]),
    ("[interface]\nc_well = \"implicit\"\n[solver]\ncoupling = \"implicit\"\n",
     ["interface.c_well = \"implicit\"", "flow = 'none'"]),
    ("[physics]\nc_log_theta = 1.0\n", ["physics.c_log_theta", "(0, 1)"]),
    ("mesh = 3\n", ["[mesh]", "table"]),
    ("[mesh\n", ["not valid TOML"]),
]


@pytest.mark.parametrize("text, words", BAD, ids=[b[1][0] for b in BAD])
def test_bad_config_named_clearly(tmp_path, text, words):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        config.load(f)
    msg = str(e.value)
    for w in words:
        assert w in msg, msg
    assert "\n" not in msg  # one message


def test_bad_override():
    with pytest.raises(ConfigError, match="section.key=value"):
        config.load(overrides=["Ca=3"])
    with pytest.raises(ConfigError, match="physics.Caa"):
        config.load(overrides=["physics.Caa=3"])


def test_missing_file():
    with pytest.raises(ConfigError, match="does not exist"):
        config.load("/nonexistent/x.toml")


def test_shipped_configs_load():
    """Every configuration in configs/ and the built-in default is valid."""
    from pathlib import Path

    files = sorted((Path(__file__).parents[1] / "configs").glob("*.toml")) + [config.DEFAULT_RUN]
    assert len(files) >= 9
    for f in files:
        config.load(f)


def test_docs_generated_from_declarations():
    """docs/configuration.md is what the key declarations generate."""
    from pathlib import Path

    doc = Path(__file__).parents[1] / "docs" / "configuration.md"
    assert doc.read_text() == config.docs_markdown(), (
        "docs/configuration.md is stale: regenerate it with "
        "`python -m femvesicle.config --docs > docs/configuration.md`")


def test_every_key_declared_with_help():
    keys = config.describe_keys()
    assert list(keys) == list(config.SECTIONS)
    for sec, infos in keys.items():
        cls = config.SECTIONS[sec]
        assert not cls.__doc__.startswith(cls.__name__ + "("), sec  # a written note, not dataclass's signature
        for k in infos:
            assert k.help.strip() and k.allowed and k.doc_default and k.type, (sec, k)
    mesh = {k.key: k for k in keys["mesh"]}
    assert mesh["remesher"].allowed == "gmsh, refine" and mesh["half_lengths"].type == "list[float]"
    assert mesh["band_width"].default is None and mesh["band_width"].doc_default == "6 eps_phi"


@pytest.mark.parametrize("override, words", [
    ("mesh.remesh_every=-1", ["mesh.remesh_every = -1", ">= 0"]),
    ("vesicle.angle_deg=95", ["vesicle.angle_deg = 95.0", "in [-90, 90]"]),
    ("interface.delta_zeta=1", ["interface.delta_zeta = 1.0", "in (0, 1)"]),
    ("physics.M_s=-2", ["physics.M_s = -2.0", ">= 0"]),
    ("composition.caps=3", ["composition.caps = 3", "1 or 2"]),
    ("solver.fluid='gmres'", ["solver.fluid = 'gmres'", "one of iterative, direct"]),
    ("mesh.half_lengths=[2.0, -1.0]", ["mesh.half_lengths[1] = -1.0", "> 0"]),
])
def test_range_from_declaration(override, words):
    with pytest.raises(ConfigError) as e:
        config.load(overrides=[override])
    for w in words:
        assert w in str(e.value), str(e.value)


def test_union_key_number_or_choice():
    """A ``float | str`` key (e.g. a future time.dt = "auto"): numbers get the bounds, strings the choices."""
    import dataclasses

    @dataclasses.dataclass(frozen=True)
    class T:
        dt: float | str = config.key(1e-3, "time step, or auto", choices=("auto",), gt=0)

    f = dataclasses.fields(T)[0]
    assert config._coerce("time.dt", 2, f.type) == 2.0 and config._coerce("time.dt", "auto", f.type) == "auto"
    with pytest.raises(ConfigError, match="must be a number or a string"):
        config._coerce("time.dt", True, f.type)
    for bad, words in ((-1.0, "> 0"), ("fast", "one of auto")):
        with pytest.raises(ConfigError, match=words):
            config._check_key("time.dt", f.metadata, bad)
    config._check_key("time.dt", f.metadata, "auto")


def test_grid_pinning_advisory():
    """Low Ca on a fixed band mesh, or a uniform one at h >= ε, warns (docs/implicit.md, "Grid
    pinning at low Ca"); re-meshing as the membrane moves, h = ε/2, a higher Ca or a fixed
    membrane do not."""
    low3 = config.load("configs/v3_small.toml", ["physics.Ca=0.035", "mesh.adapt=false"])
    notes = config.advisories(low3)  # 3D: no fixed mesh known to be free of it
    assert len(notes) == 1 and "no fixed 3D mesh" in notes[0] and "grid_pinning.py" in notes[0]
    assert len(config.advisories(low3.replace(mesh={"refine": "uniform"}))) == 1
    low = config.load("configs/v3_small.toml", ["physics.Ca=0.035", "mesh.adapt=false", "mesh.dim=2",
                                                 "mesh.half_lengths=[2.0, 2.0]", "vesicle.axes=[1.0, 0.565]",
                                                 "vesicle.shape=\"ellipse\""])
    notes = config.advisories(low)
    assert len(notes) == 1 and "grid pinning" in notes[0] and "mesh.remesh_every" in notes[0]
    assert config.advisories(low.replace(mesh={"adapt": True, "remesh_every": 50})) == []
    assert len(config.advisories(low.replace(mesh={"adapt": True, "remesh_every": 0}))) == 1
    assert config.advisories(low.replace(physics={"Ca": config.PINNING_CA["band"]})) == []
    assert config.advisories(low.replace(physics={"fix_membrane": True, "flow": "none"})) == []
    eps = low.interface.eps_phi
    uni = low.replace(mesh={"refine": "uniform", "h_membrane": eps, "h_bulk": eps})
    assert config.advisories(uni) == []  # Ca = 0.035 ran free on the uniform h = ε mesh
    assert len(config.advisories(uni.replace(physics={"Ca": 0.01}))) == 1
    assert config.advisories(uni.replace(physics={"Ca": 0.01}, mesh={"h_membrane": eps / 2})) == []
    assert config.advisories(config.load()) == []  # the default run (Ca = 36)
