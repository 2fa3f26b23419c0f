"""femvesicle.regimes on synthetic diagnostics series, one per regime, and near-misses.

Time in shear times (γ = 1), t ∈ [0, 40] every 0.1 unless said; θ in degrees as the
diagnostics give it (wrapped into (−90, 90]). The domain columns are those of
femvesicle.surface: 3D defaults describe two l_d caps at the tips of a steadily
inclined prolate vesicle.
"""
import numpy as np

from femvesicle import regimes
from femvesicle.io import read_csv

T = np.round(np.arange(0, 40.0001, 0.1), 10)


def wrap180(a):
    return (np.asarray(a) + 90.0) % 180.0 - 90.0


def series(theta, t=T, **cols):
    """A diagnostics table: θ and any surface columns given, the rest at their two-caps values."""
    n = len(t)
    d = {"t": t, "theta_deg": wrap180(theta), "a_ld": np.full(n, 0.4), "n_ld_domains": np.full(n, 2.0),
         "n_lo_domains": np.ones(n), "ld_angle_deg": np.full(n, np.nan),
         "n_ld_surface": np.full(n, 2.0), "n_lo_surface": np.ones(n), "n_ld_rings": np.zeros(n),
         "ld_largest_fraction": np.full(n, 0.2), "ld_tip_fraction": np.full(n, 0.9),
         "ld_axis_deg": wrap180(theta), "ld_planarity": np.full(n, 0.1),
         "ring_axis_vorticity_cos": np.full(n, np.nan), "ring_axis_long_cos": np.full(n, np.nan),
         "shape_prolateness": np.full(n, 0.9), "n_membranes": np.ones(n)}
    d.update({k: np.broadcast_to(np.asarray(v, dtype=float), (n,)).copy() for k, v in cols.items()})
    return d


def steady(t=T, mean=25.0):
    return mean - 8 * np.exp(-t)  # settles within the 2-shear-time transient


def rings(on, vort, long, t=T, **cols):
    """Ring columns: a ring wherever ``on`` (one domain), two broken pieces elsewhere."""
    on = np.asarray(on, dtype=bool)
    base = dict(n_ld_rings=on.astype(float), n_ld_surface=np.where(on, 1.0, 2.0), ring_axis_vorticity_cos=vort,
                ring_axis_long_cos=long, ld_planarity=0.9, ld_tip_fraction=0.4)
    return series(steady(t), t, **{**base, **cols})


def check(d, regime, **kw):
    c = regimes.classify(d, **kw)
    text = regimes.format_classification(c)
    assert c.regime == regime, text
    assert not c.undecided and 0.5 <= c.confidence <= 1, text
    assert c.rule and c.evidence, text
    return c


# ------------------------------------------------------------ single-component motions
def test_tank_treading_with_a_marker():
    d = series(steady(), ld_angle_deg=(25 - np.degrees(0.5 * T) + 180) % 360 - 180)
    c = check(d, "tank treading", multicomponent=False, dim=2)
    assert any("marker" in e and "-0.5" in e for e in c.evidence)


def test_noise_on_theta_is_not_swinging():
    rng = np.random.default_rng(1)
    check(series(steady() + rng.normal(0, 0.4, T.size)), "tank treading", multicomponent=False)


def test_swinging_amplitude_and_period():
    c = check(series(25 + 6 * np.sin(2 * np.pi * T / 5)), "swinging", multicomponent=False)
    assert any("swinging period 5" in e for e in c.evidence), c.evidence


def test_noisy_swinging_is_swinging():
    rng = np.random.default_rng(2)
    check(series(25 + 4 * np.sin(2 * np.pi * T / 5) + rng.normal(0, 0.5, T.size)), "swinging",
          multicomponent=False)


def test_swinging_below_the_amplitude_threshold_is_tank_treading():
    check(series(25 + 1.2 * np.sin(2 * np.pi * T / 5)), "tank treading", multicomponent=False)


def test_damped_swinging_is_tank_treading():
    check(series(25 + 8 * np.exp(-T / 4) * np.sin(2 * np.pi * T / 5)), "tank treading", multicomponent=False)


def test_tumbling():
    c = check(series(45 - 20 * T), "tumbling", multicomponent=False)
    assert any("a half-turn every 9" in e for e in c.evidence), c.evidence


def test_tumbling_cut_before_a_half_turn_is_undecided():
    t = T[T <= 7]
    c = regimes.classify(series(45 - 20 * t, t), multicomponent=False)
    assert c.undecided and c.regime == "undecided"
    assert "half-turn" in c.reason and "run longer" in c.reason


def test_too_short_is_undecided():
    t = T[T <= 2.5]
    c = regimes.classify(series(steady(t), t), multicomponent=False)
    assert c.undecided and "too short" in c.reason


def test_reversed_shear_turns_the_other_way():
    check(series(-45 + 20 * T), "tumbling", multicomponent=False, gamma=-1.0)
    c = regimes.classify(series(-45 + 20 * T), multicomponent=False)  # against the shear: not tumbling
    assert c.regime != "tumbling"


# ------------------------------------------------------------ multicomponent regimes
def test_III_tank_treading_with_ld_at_the_tips():
    check(series(steady()), "III", multicomponent=True)


def test_VI_phase_treading():
    th = steady()
    rel = -np.degrees(0.3 * T)  # the cap pair migrates tip to tip every ~10 shear times
    tip = 0.6 + 0.35 * np.cos(np.radians(2 * rel))
    c = check(series(th, ld_axis_deg=wrap180(th + rel), ld_tip_fraction=tip), "VI", multicomponent=True)
    assert any("net -6" in e for e in c.evidence), c.evidence


def test_VIII_tumbling_with_ld_at_the_tips():
    th = 45 - 20 * T
    check(series(th, ld_axis_deg=wrap180(th)), "VIII", multicomponent=True)


def test_Vc_stable_vertical_ring():
    c = check(rings(T >= 15, 0.97, 0.05), "Vc", multicomponent=True)
    assert any("formed at t = 15" in e for e in c.evidence)


def test_Vb_cyclic_vertical_ring():
    on = (T >= 10) & (((T - 10) % 8) < 5)
    c = check(rings(on, 0.95, 0.1), "Vb", multicomponent=True)
    assert any("ruptured at t = 15, 23, 31, 39" in e for e in c.evidence), c.evidence


def test_Va_temporary_vertical_ring():
    on = (T >= 8) & (T < 14)
    check(rings(on, 0.95, 0.1), "Va", multicomponent=True)


def test_ring_rupture_not_yet_settled_is_undecided():
    """The paper's κ_B = 0.65 case V: ring from 15 to 32, run to 38: broken for 6 after a
    ring that lived 17 — not shown to stay broken."""
    t = T[T <= 38]
    c = regimes.classify(rings((t >= 15) & (t < 32), 0.95, 0.1, t), multicomponent=True)
    assert c.undecided and "not settled" in c.reason


def test_one_row_flicker_is_not_a_rupture():
    on = T >= 15
    on[np.flatnonzero(T >= 30)[0]] = False
    c = check(rings(on, 0.95, 0.1), "Vc", multicomponent=True)
    assert any("ruptured at t = –" in e for e in c.evidence), c.evidence


def test_I_lateral_ring_on_an_oblate_vesicle():
    check(rings(T >= 5, 0.05, 0.1, shape_prolateness=0.15), "I", multicomponent=True)


def test_II_and_IV_broken_rings():
    never = np.zeros(T.size, dtype=bool)
    check(rings(never, 0.05, 0.1), "II", multicomponent=True)
    check(rings(never, 0.96, 0.1), "IV", multicomponent=True)


def test_a_ring_with_a_gap_is_a_broken_ring_not_a_ring():
    """One slender domain around the vesicle with a gap (surface: n_ld = 1, not a ring)."""
    d = rings(np.zeros(T.size, dtype=bool), 0.96, 0.1, n_ld_surface=1.0)
    check(d, "IV", multicomponent=True)


def test_VII_swinging_with_cyclic_ring_rupture():
    on = (T >= 6) & (((T - 6) % 6) < 3)
    d = rings(on, 0.95, 0.1)
    d["theta_deg"] = 25 + 4 * np.sin(2 * np.pi * T / 6)
    check(d, "VII", multicomponent=True)
    d["n_ld_rings"][:] = 0  # swinging without the ring cycles is not VII
    check(d, "swinging", multicomponent=True)


def test_waist_ring_is_undecided():
    c = regimes.classify(rings(T >= 5, 0.05, 0.97), multicomponent=True)
    assert c.undecided and "waist" in c.reason


def test_without_surface_columns_the_motion_only_with_less_confidence():
    d = {k: v for k, v in series(steady()).items() if k in ("t", "theta_deg", "a_ld", "n_ld_domains",
                                                             "ld_angle_deg")}
    c = check(d, "tank treading", multicomponent=True)
    assert c.confidence <= regimes.Thresholds().fallback_confidence
    assert any("surface columns absent" in e for e in c.evidence)
    d["ld_angle_deg"] = (25 - np.degrees(0.3 * T) + 180) % 360 - 180  # one cap migrating
    check(d, "VI", multicomponent=True)


def test_2d_has_no_ring_regimes():
    d = series(steady(), ld_planarity=np.nan, ring_axis_vorticity_cos=np.nan, shape_prolateness=np.nan)
    c = check(d, "III", multicomponent=True)
    assert c.dim == 2


def test_run_folder_with_config(tmp_path):
    """A run folder: diagnostics.csv (read with femvesicle.io.read_csv) and config.toml
    (κ_B = σ_S = 1 and a weak line tension: the l_d patch is a passive marker, so
    single-component labels)."""
    d = series(45 - 20 * T)
    cols = list(d)
    with open(tmp_path / "diagnostics.csv", "w") as f:
        f.write(",".join(cols) + "\n")
        for i in range(T.size):
            f.write(",".join(repr(float(d[k][i])) for k in cols) + "\n")
    (tmp_path / "config.toml").write_text("[mesh]\ndim = 3\n[physics]\nkappa_B = 1.0\nsigma_S = 1.0\n"
                                          "Cn = 0.01\ngamma = 1.0\n[composition]\na_ld = 0.4\n")
    assert read_csv(tmp_path / "diagnostics.csv")["t"].size == T.size
    c = check(tmp_path, "tumbling")
    assert not c.multicomponent and c.dim == 3
    (tmp_path / "config.toml").write_text("[physics]\nkappa_B = 0.65\nsigma_S = 0.85\n[composition]\na_ld = 0.4\n")
    check(tmp_path, "VIII")
    text = regimes.format_classification(regimes.classify(tmp_path))
    assert text.startswith("regime: VIII (tumbling with l_d anchored at the tips), confidence")


def _folder(tmp_path, d, config):
    cols = list(d)
    with open(tmp_path / "diagnostics.csv", "w") as f:
        f.write(",".join(cols) + "\n")
        for i in range(len(d["t"])):
            f.write(",".join(repr(float(d[k][i])) for k in cols) + "\n")
    (tmp_path / "config.toml").write_text(config)
    return tmp_path


def test_line_tension_makes_the_domains_active(tmp_path):
    """κ_B = σ_S = 1 but Cn = 2 (V2, d₂ = 0.35): the domains shape the vesicle, so the
    multicomponent rules apply (tumbling with caps at the tips: VIII). Cn = 0.01 (the
    tank-treading marker) and a config without Cn (the default 0.2) decide as the rule says."""
    d = series(45 - 20 * T)
    base = "[mesh]\ndim = 3\n[physics]\nkappa_B = 1.0\nsigma_S = 1.0\n{}[composition]\na_ld = 0.6\n"
    c = check(_folder(tmp_path, d, base.format("Cn = 2.0\n")), "VIII")
    assert c.multicomponent and any("Cn = 2 ≥ 0.1" in e for e in c.evidence)
    c = check(_folder(tmp_path, d, base.format("Cn = 0.01\n")), "tumbling")
    assert any("passive marker" in e for e in c.evidence)
    assert check(_folder(tmp_path, d, base.format("")), "VIII").multicomponent  # default Cn 0.2
    # uniform composition: no domains whatever the parameters
    c = check(_folder(tmp_path, d, base.format("Cn = 2.0\n").replace("a_ld = 0.6", "a_ld = 0.6\ninit = 'uniform'")),
              "tumbling")
    assert not c.multicomponent


def test_fission():
    """The vesicle divides at t = 1.8 and stays divided: fission, whatever θ does after."""
    t = np.round(np.arange(0, 3.30001, 0.1), 10)
    n = np.where(t >= 1.8, 2.0, 1.0)
    c = check(series(25 + 30 * np.sin(t), t, n_membranes=n), "fission")
    assert any("divided since t = 1.8" in e for e in c.evidence)


def test_a_membrane_split_that_heals_or_flickers_is_not_fission():
    # divided for two rows at the end (fewer than fission_rows = 3): not yet a fission
    n = np.where(T >= 39.85, 2.0, 1.0)
    assert regimes.classify(series(steady(), n_membranes=n), multicomponent=False).regime == "tank treading"
    # divided in the middle and joined again: the motion decides
    n = np.where((T > 10) & (T < 12), 2.0, 1.0)
    check(series(steady(), n_membranes=n), "tank treading", multicomponent=False)
