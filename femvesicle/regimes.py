"""The dynamical regime of a shear run from its diagnostics time series (docs/regimes.md).

``classify(run_dir | csv path | table)`` reads the columns of ``diagnostics.csv``
(femvesicle.analysis.read_csv) and, when the run folder has one, ``config.toml`` (shear rate
γ, κ_B, σ_S, Cn, a_ld, dimension). It decides first whether the vesicle has divided
(fission, from ``n_membranes``), then the motion of the shape from θ(t), then, for a
multicomponent vesicle (the domains act on the shape: κ_B ≠ 1, σ_S ≠ 1 or Cn ≥ 0.1), the
arrangement of the l_d domains from the surface columns of femvesicle.surface (rings,
their axis, tips), and returns a Classification with the rule that decided and the
numbers behind it. Rules and thresholds (``Thresholds``) are in docs/regimes.md; in short:

- time: rows with t < t_0 + t_skip/|γ| are an initial transient and are discarded; the
  *post-transient span* [t_s, t_end] is where rotations, oscillations and ring events are
  counted; its second half, the *window* [t_w, t_end], is where steady-state measures
  (mean θ, amplitude, drift, medians of the domain columns) are taken;
- motion: tumbling if the unwrapped axis angle has turned by ≥ 180° in the shear sense
  and is still turning; swinging if θ − (linear trend) oscillates with amplitude
  ≥ A_min and ≥ 2 full periods; steady (tank treading) if amplitude < A_min and drift
  < drift_tol over the window; anything else is undecided;
- domains (multicomponent): rings (n_ld_rings ≥ 1, debounced) with their orientation,
  rupture / reconnection times and whether the final state has settled → I, II, Va, Vb,
  Vc, VII; phase treading (the l_d axis turns ≥ 180° relative to the long axis) → VI;
  broken rings (never a ring; l_d on a plane, off the tips) → II, IV; l_d at the tips
  → III; tumbling → VIII.

Never a guess: a run too short, or one that matches no rule, is ``undecided`` with the
reason.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from femvesicle.analysis import RING_ORIENTATION, hysteresis_flips, material_rate, read_csv, unwrap_axis_deg, unwrap_deg

REGIMES = {
    "I": "lateral ring banding", "II": "lateral broken-ring banding",
    "III": "tank treading with l_d at the tips", "IV": "vertical broken-ring banding",
    "Va": "vertical ring, temporary", "Vb": "vertical ring, cyclic rupture and reconnection",
    "Vc": "vertical ring, stable", "VI": "phase treading (l_d migrates tip to tip)",
    "VII": "swinging with cyclic ring rupture", "VIII": "tumbling with l_d anchored at the tips",
    "tank treading": "steady inclination", "swinging": "θ oscillates about a steady mean",
    "tumbling": "the long axis turns over", "fission": "the vesicle divided into separate vesicles",
    "undecided": "undecided",
}
SURFACE_NEEDED = ("n_ld_surface", "n_ld_rings", "ld_tip_fraction", "ld_axis_deg", "ld_planarity",
                  "ring_axis_vorticity_cos", "ring_axis_long_cos")


@dataclass(frozen=True)
class Thresholds:
    """Thresholds of the rules (docs/regimes.md gives the reason for each)."""
    t_skip: float = 2.0  # initial transient, in shear times 1/|γ|
    min_rows: int = 10  # rows in the window
    min_window: float = 1.0  # window length, in shear times
    swing_amplitude: float = 2.0  # A_min (deg): half the peak-to-peak of θ − trend
    min_periods: float = 2.0  # full oscillations in the post-transient span
    drift_tol: float = 5.0  # deg: steady if θ drifts less over the window
    half_turn: float = 180.0  # deg: tumbling (the axis is defined modulo 180°)
    tip_fraction: float = 0.6  # l_d at the tips when ld_tip_fraction ≥ this
    planarity: float = 0.6  # l_d lies on a plane (ring or broken ring) when ld_planarity ≥ this
    ring_rows: int = 2  # a ring state (on / off) must last this many rows to count
    min_hold: float = 5.0  # shear times: the final ring state is settled when it has lasted this long
    hold_factor: float = 1.0  # ... and at least this times the longest earlier interval between ring events
    phase_turn: float = 180.0  # deg: phase treading (l_d axis relative to the long axis)
    fallback_confidence: float = 0.6  # factor when the surface columns are absent
    line_tension: float = 0.1  # Cn (line tension / viscous stress) at which the domains act on the shape
    fission_rows: int = 3  # rows with n_membranes ≥ 2 in a row that make a fission


@dataclass
class Classification:
    """``regime`` is a key of REGIMES ("undecided" when ``undecided``); ``evidence`` lists
    the facts (with numbers) the rule used; ``rule`` states it."""
    regime: str
    confidence: float
    evidence: list[str] = field(default_factory=list)
    rule: str = ""
    undecided: bool = False
    reason: str = ""
    window: tuple[float, float] = (math.nan, math.nan)
    multicomponent: bool = False
    dim: int | None = None

    @property
    def name(self) -> str:
        return REGIMES.get(self.regime, self.regime)


# ---------------------------------------------------------------- input
def _load(source):
    """(table, run config dict or {}) from a run folder, a CSV path or a table."""
    if isinstance(source, dict):
        return {k: np.asarray(v, dtype=float) for k, v in source.items()}, {}
    p = Path(source)
    csv, cfg_path = (p / "diagnostics.csv", p / "config.toml") if p.is_dir() else (p, p.parent / "config.toml")
    if not csv.is_file():
        raise FileNotFoundError(f"no diagnostics table at {csv}")
    cfg = tomllib.loads(cfg_path.read_text()) if cfg_path.exists() else {}
    return read_csv(csv), cfg


def _finite(a):
    a = np.asarray(a, dtype=float)
    return a[np.isfinite(a)]


def _median(a):
    a = _finite(a)
    return float(np.median(a)) if a.size else math.nan


def _debounce(on: np.ndarray, k: int) -> np.ndarray:
    """Boolean series with inner runs shorter than k rows flipped (one-row flickers of the
    ring state at a rupture are not events)."""
    x = on.copy()
    changed = True
    while changed and len(x):
        changed = False
        edges = np.flatnonzero(np.diff(x.astype(int))) + 1
        starts, ends = np.r_[0, edges], np.r_[edges, len(x)]
        for s, e in zip(starts[1:-1], ends[1:-1]):
            if e - s < k:
                x[s:e] = ~x[s:e]
                changed = True
                break
    return x


def _score(*margins) -> float:
    """0.5 + 0.5 × the smallest normalised margin (each clipped to [0, 1])."""
    m = min(max(0.0, min(1.0, x)) for x in margins) if margins else 1.0
    return 0.5 + 0.5 * m


# ---------------------------------------------------------------- motion of the shape
@dataclass
class _Motion:
    kind: str  # tumbling | swinging | steady | undecided
    score: float
    evidence: list[str]
    rule: str
    reason: str = ""


def _motion(t, th, ts, tw, sense, T: Thresholds) -> _Motion:
    thu = unwrap_axis_deg(th)
    ok = np.isfinite(thu)
    span, win = ok & (t >= ts), ok & (t >= tw)
    ev = []
    # rotation in the shear sense (θ decreases for γ > 0), over the whole record: no
    # transient of a tank-treading or swinging vesicle turns its axis through 180°
    i0, i1 = np.flatnonzero(ok)[[0, -1]]
    turned = sense * (thu[i1] - thu[i0])
    Tw = t[win][-1] - t[win][0]
    slope = float(np.polyfit(t[win], thu[win], 1)[0])
    drift = sense * slope * Tw
    ev.append(f"axis turned {turned:.0f}° in the shear sense over [{t[i0]:g}, {t[i1]:g}] "
              f"(unwrapped θ {thu[i0]:.1f}° → {thu[i1]:.1f}°); θ drifts {slope * Tw:+.1f}° over the window "
              f"(least squares)")
    if turned >= T.half_turn and drift >= T.drift_tol:
        ev.append(f"a half-turn every {T.half_turn / abs(slope):.3g} time units (rate {slope:.3g}°/t in the window)")
        return _Motion("tumbling", _score(turned / T.half_turn - 1, drift / T.drift_tol - 1), ev,
                       f"tumbling: the axis turned ≥ {T.half_turn:g}° in the shear sense and still turns "
                       f"(≥ {T.drift_tol:g}° over the window)")
    if turned >= T.half_turn:
        return _Motion("undecided", 0, ev, "", f"the axis turned {turned:.0f}° and then stopped "
                       f"(θ drifts {slope * Tw:+.1f}° over the window): neither tumbling nor steady")
    # oscillation about the linear trend of the post-transient span
    fit = np.polyfit(t[span], thu[span], 1)
    s = thu - np.polyval(fit, t)
    A = float(np.diff(np.percentile(s[win], [2.5, 97.5]))[0] / 2)
    noise = float(np.std(np.diff(s[span], 2)) / math.sqrt(6))  # white noise: var(Δ²s) = 6σ²
    fl = hysteresis_flips(t[span], s[span], max(0.5 * A, 3 * noise))
    periods = (len(fl) - 1) / 2 if len(fl) > 1 else 0.0
    mean, spread = float(np.mean(th[win])), float(np.ptp(th[win]))
    ev.append(f"window [{tw:g}, {t[-1]:g}]: mean θ {mean:.2f}°, spread {spread:.2f}°, "
              f"amplitude about the trend {A:.2f}° (A_min {T.swing_amplitude:g}°), "
              f"{periods:.1f} oscillations in [{ts:g}, {t[-1]:g}]")
    if A >= T.swing_amplitude and periods >= T.min_periods:
        period = 2 * float(np.median(np.diff(fl)))
        ev.append(f"swinging period {period:.3g}, amplitude {A:.2f}° about θ = {mean:.2f}°")
        return _Motion("swinging", _score(A / T.swing_amplitude - 1, periods / T.min_periods - 1,
                                          1 - abs(drift) / max(A, 1e-12)), ev,
                       f"swinging: amplitude ≥ {T.swing_amplitude:g}° with ≥ {T.min_periods:g} full periods")
    if abs(drift) >= T.drift_tol:
        what = (f"θ still turns in the shear sense ({turned:.0f}° so far, a half-turn is {T.half_turn:g}°)"
                if drift > 0 else "θ still drifts")
        return _Motion("undecided", 0, ev, "", f"{what}: θ drifts {slope * Tw:+.1f}° over the window "
                       f"(steady needs less than {T.drift_tol:g}°); run longer")
    if A >= T.swing_amplitude:
        return _Motion("undecided", 0, ev, "", f"θ varies by ±{A:.1f}° but with only {periods:.1f} "
                       f"oscillations (swinging needs {T.min_periods:g}); run longer")
    return _Motion("steady", _score(1 - A / T.swing_amplitude, 1 - abs(drift) / T.drift_tol), ev,
                   f"steady inclination: amplitude < {T.swing_amplitude:g}° and drift < {T.drift_tol:g}° "
                   f"over the window")


# ---------------------------------------------------------------- l_d domains
@dataclass
class _Rings:
    seen: bool
    final: bool  # ring present at t_end
    settled: bool  # the final state has lasted the hold time
    formed: list
    ruptured: list
    orientation: str | None
    evidence: list[str]


def _orientation(vort, long):
    """The name (surface.RING_ORIENTATION: vertical / lateral / waist) of the body direction
    e_y, n or ℓ closest to the ring axis, from its |cos| with e_y and ℓ."""
    if not (math.isfinite(vort) and math.isfinite(long)):
        return None
    comp = {"long": long, "vorticity": vort, "normal": math.sqrt(max(0.0, 1 - vort**2 - long**2))}
    return RING_ORIENTATION[max(comp, key=comp.get)]


def _rings(d, t, ts, tw, gamma, T: Thresholds) -> _Rings:
    span = t >= ts
    on = _debounce(np.nan_to_num(d["n_ld_rings"][span]) >= 1, T.ring_rows)
    tt = t[span]
    change = np.flatnonzero(np.diff(on.astype(int))) + 1
    formed = [float(tt[i]) for i in change if on[i]] + ([float(tt[0])] if on.size and on[0] else [])
    ruptured = [float(tt[i]) for i in change if not on[i]]
    formed.sort()
    rows = span.copy()
    rows[span] = on
    if not rows.any():  # orientation of the broken ring (the plane the l_d lies on)
        rows = t >= tw
    vort, long = _median(d["ring_axis_vorticity_cos"][rows]), _median(d["ring_axis_long_cos"][rows])
    orient = _orientation(vort, long)
    # the final state is settled when it has lasted min_hold and the longest earlier
    # interval between events (a ring that lived 17 time units is not shown to stay
    # broken by 6 broken ones)
    events = sorted(formed + ruptured)
    last = events[-1] if events else float(tt[0])
    longest = max(np.diff([float(tt[0])] + events), default=0.0)
    hold = max(T.min_hold / abs(gamma), T.hold_factor * longest)
    final, settled = bool(on[-1]) if on.size else False, float(tt[-1]) - last >= hold
    ev = []
    if on.any():
        ev.append(f"ring present in {100 * on.mean():.0f}% of [{ts:g}, {t[-1]:g}]; formed at t = {_times(formed)}; "
                  f"ruptured at t = {_times(ruptured)}; final state ({'ring' if final else 'no ring'}) since "
                  f"t = {last:g}, {'settled' if settled else 'not settled'} (hold {hold:.3g})")
    if orient:
        ev.append(f"ring axis ({'ring rows' if on.any() else 'l_d plane, window'}): |cos| with vorticity "
                  f"{vort:.2f}, with long axis {long:.2f} → {orient}")
    return _Rings(bool(on.any()), final, settled, formed, ruptured, orient, ev)


def _times(ts):
    return ", ".join(f"{x:g}" for x in ts) if ts else "–"


def _domains(d, t, ts, tw, motion: _Motion, dim, gamma, T: Thresholds):
    """Regime from the surface columns given the motion: (label, score, evidence, rule) or
    (None, 0, evidence, reason) when undecided."""
    win = t >= tw
    ev = []
    tip, plan = _median(d["ld_tip_fraction"][win]), _median(d["ld_planarity"][win])
    n_ld = _median(d["n_ld_surface"][win])
    rel = unwrap_deg(np.asarray(d["ld_axis_deg"]) - np.asarray(d["theta_deg"]), period=180.0)
    okr = np.isfinite(rel) & (t >= ts)
    # the range, not the net turn: a migration that goes tip to tip and back counts too
    rel_turn = float(np.ptp(rel[okr])) if okr.sum() >= 2 else math.nan
    net = float(rel[okr][-1] - rel[okr][0]) if okr.sum() >= 2 else math.nan
    ev.append(f"window medians: {n_ld:g} l_d domains on the surface, tip fraction {tip:.2f} "
              f"(tips ≥ {T.tip_fraction:g}), planarity {plan:.2f} (plane ≥ {T.planarity:g}); "
              f"l_d axis relative to the long axis: range {rel_turn:.0f}°, net {net:+.0f}° over [{ts:g}, {t[-1]:g}]")
    rings = _rings(d, t, ts, tw, gamma, T) if dim == 3 else None
    if rings:
        ev += rings.evidence
    if motion.kind == "tumbling":
        return "VIII", _score((tip - T.tip_fraction) / (1 - T.tip_fraction)) if math.isfinite(tip) else 0.5, ev, \
            f"VIII: tumbling of a multicomponent vesicle (l_d at the tips: tip fraction {tip:.2f})"
    if motion.kind == "swinging":
        if rings and len(rings.ruptured) >= 1 and len(rings.formed) >= 2:
            return "VII", 1.0, ev, "VII: swinging with ≥ 1 ring rupture followed by a reconnection"
        return "swinging", 1.0, ev, "swinging without cyclic ring rupture (not VII)"
    # steady inclination
    if rings and rings.seen:
        o, nr, nf = rings.orientation, len(rings.ruptured), len(rings.formed)
        shape = _median(d["shape_prolateness"][win]) if "shape_prolateness" in d else math.nan
        if o == "vertical":
            if rings.final and rings.settled:
                return "Vc", 1.0, ev, f"Vc: a vertical ring that has settled intact ({nr} earlier ruptures)"
            if nr >= 2 and nf >= 2 and not rings.settled:
                return "Vb", _score(nr / 2 - 0.5), ev, \
                    "Vb: vertical ring ruptured and reconnected, ≥ 2 ruptures, still cycling"
            if not rings.final and rings.settled:
                return "Va", 1.0, ev, "Va: a vertical ring formed, ruptured and has settled broken"
        elif o == "lateral":
            ev.append(f"shape prolateness {shape:.2f} (oblate < 0.5)")
            if rings.final and rings.settled:
                return "I", _score(1 - shape if math.isfinite(shape) else 0.0), ev, \
                    "I: a lateral ring that has settled intact"
            if not rings.final and rings.settled:
                return "II", 0.75, ev, "II: a lateral ring formed, ruptured and has settled broken"
        return None, 0, ev, (f"the {o} ring's state has not settled ({nr} ruptures, {nf} formations): "
                             f"no rule of I/II/V decides; run longer" if o != "waist" else
                             "a ring around the long axis (waist) matches none of I–VIII")
    if math.isfinite(rel_turn) and rel_turn >= T.phase_turn:
        return "VI", _score(rel_turn / T.phase_turn - 1), ev, \
            f"VI: steady θ while the l_d axis turned through ≥ {T.phase_turn:g}° relative to the long axis"
    if dim == 3 and plan >= T.planarity and tip < T.tip_fraction and rings:
        label = {"lateral": "II", "vertical": "IV"}.get(rings.orientation)
        if label:
            return label, _score((plan - T.planarity) / (1 - T.planarity), (T.tip_fraction - tip) / T.tip_fraction), \
                ev, f"{label}: never a ring; the l_d lies on a {rings.orientation} plane, off the tips"
    if tip >= T.tip_fraction and (not math.isfinite(rel_turn) or rel_turn < T.phase_turn / 2):
        return "III", _score((tip - T.tip_fraction) / (1 - T.tip_fraction)), ev, \
            f"III: steady θ, l_d at the tips (tip fraction ≥ {T.tip_fraction:g}), not migrating"
    return None, 0, ev, "steady θ, but the l_d arrangement matches none of II, III, IV, VI"


def _fallback(d, t, ts, tw, motion: _Motion, T: Thresholds):
    """Without the surface columns: the motion, and VI from ld_angle_deg (the centroid of
    all l_d, NaN for symmetric patterns) when it is finite."""
    ev = ["surface columns absent: rings, tips and ring axes unknown (I–V not separable)"]
    if "n_ld_domains" in d:
        ev.append(f"volumetric l_d count (band |φ| < 0.8), window median: {_median(d['n_ld_domains'][t >= tw]):g}")
    if motion.kind == "tumbling":
        return "VIII", 1.0, ev, "VIII: tumbling of a multicomponent vesicle (tips not checked)"
    if motion.kind == "swinging":
        return "swinging", 1.0, ev, "swinging (VII needs the ring columns)"
    rel = unwrap_deg(np.asarray(d.get("ld_angle_deg", np.full_like(t, np.nan))) - np.asarray(d["theta_deg"]))
    ok = np.isfinite(rel) & (t >= ts)
    if ok.sum() >= 3 and np.ptp(rel[ok]) >= T.phase_turn:
        ev.append(f"l_d centroid (ld_angle_deg) turned through {np.ptp(rel[ok]):.0f}° relative to the long axis")
        return "VI", 1.0, ev, f"VI (fallback): steady θ, the l_d centroid turned ≥ {T.phase_turn:g}° relative " \
            "to the axis"
    return "tank treading", 1.0, ev, "steady inclination (domain regime not testable without the surface columns)"


# ---------------------------------------------------------------- entry points
def _acts_on_shape(phys: dict, comp: dict, a_ld: float, T: Thresholds) -> tuple[bool, str]:
    """Whether the l_d domains act on the shape (multicomponent labels) or are a passive
    marker (single-component labels), with the evidence line. They act when the membrane
    is phase separated (0.01 < a_ld < 0.99, init ≠ uniform) and the phases differ in
    bending (κ_B ≠ 1) or tension (σ_S ≠ 1), or their boundary carries a line tension
    Cn ≥ ``line_tension``. Keys absent from the config take the code's defaults."""
    from femvesicle.config import CompositionConfig, PhysicsConfig

    P, C = PhysicsConfig(), CompositionConfig()
    kB, sS, Cn = (float(phys.get(k, getattr(P, k))) for k in ("kappa_B", "sigma_S", "Cn"))
    init = comp.get("init", C.init)
    separated = 0.01 < a_ld < 0.99 and init != "uniform"
    causes = [f"κ_B = {kB:g} ≠ 1"] * (kB != 1.0) + [f"σ_S = {sS:g} ≠ 1"] * (sS != 1.0) + \
        [f"Cn = {Cn:g} ≥ {T.line_tension:g}"] * (Cn >= T.line_tension)
    active = separated and bool(causes)
    if active:
        verdict = f"multicomponent ({', '.join(causes)})"
    elif not separated:
        verdict = "single-component (no phase-separated l_d)"
    else:
        verdict = (f"single-component: l_d is a passive marker (κ_B = σ_S = 1, line tension Cn = {Cn:g} "
                   f"< {T.line_tension:g})")
    return active, f"config: κ_B = {kB:g}, σ_S = {sS:g}, Cn = {Cn:g}, a_ld = {a_ld:g}, init {init} → {verdict}"


def _fission(d, t, T: Thresholds) -> str | None:
    """The evidence line when the run ends divided: ``n_membranes`` ≥ 2 in the last
    ``fission_rows`` rows and more (None without the column or without a fission)."""
    if "n_membranes" not in d:
        return None
    n = np.asarray(d["n_membranes"], dtype=float)
    split = np.nan_to_num(n) >= 2
    if split.size < T.fission_rows or not split[-T.fission_rows:].all():
        return None
    i = len(split) - int(np.argmin(split[::-1])) if not split.all() else 0  # start of the final run
    first = np.flatnonzero(split)[0]
    since = f"since t = {t[i]:g}"
    if i > 0 and not np.isfinite(n[i - 1]):  # rows before it lack the column (an older version)
        since = f"since t = {t[i]:g} at the latest (the rows before have no n_membranes)"
    return (f"{int(n[-1])} separate membranes at t = {t[-1]:g}; divided {since} "
            f"({len(split) - i} rows; first row with ≥ 2 membranes at t = {t[first]:g})")


def classify(source, *, multicomponent: bool | None = None, dim: int | None = None, gamma: float | None = None,
             thresholds: Thresholds = Thresholds()) -> Classification:
    """Regime of a run: ``source`` is a run folder (diagnostics.csv and config.toml), a
    CSV path or a table (dict name → array, as femvesicle.io.read_csv). ``multicomponent``,
    ``dim`` and ``gamma`` override what config.toml says (without it: multicomponent when
    0.01 < median a_ld < 0.99, dim 3 when ld_planarity is ever finite, γ = 1)."""
    T = thresholds
    d, cfg = _load(source)
    phys, comp = cfg.get("physics", {}), cfg.get("composition", {})
    ev = []
    if gamma is None:
        gamma = float(phys.get("gamma", 1.0))
    if dim is None:
        dim = cfg.get("mesh", {}).get("dim")
        if dim is None and "ld_planarity" in d:
            dim = 3 if np.isfinite(d["ld_planarity"]).any() else 2
    if multicomponent is None:
        a_ld = float(comp.get("a_ld", _median(d.get("a_ld", [math.nan]))))
        if cfg:
            multicomponent, why = _acts_on_shape(phys, comp, a_ld, T)
            ev.append(why)
        else:
            multicomponent = 0.01 < a_ld < 0.99
            ev.append(f"no config: a_ld = {a_ld:.3g} → assumed {'multi' if multicomponent else 'single'}-component")
    out = Classification("undecided", 0.0, ev, multicomponent=bool(multicomponent), dim=dim)

    def undecided(reason):
        out.undecided, out.reason, out.regime, out.confidence = True, reason, "undecided", 0.0
        return out

    if gamma == 0:
        return undecided("no shear (γ = 0)")
    if "t" not in d or "theta_deg" not in d or len(d["t"]) == 0:
        return undecided("the table has no t / theta_deg rows")
    t = np.asarray(d["t"], dtype=float)
    th = np.asarray(d["theta_deg"], dtype=float)
    split = _fission(d, t, T)
    if split is not None:  # θ of two vesicles is no shape's inclination: decided before the motion
        ev.append(split)
        out.regime, out.confidence = "fission", 1.0
        out.rule = (f"fission: ≥ 2 separate membranes (n_membranes) in ≥ {T.fission_rows} rows in a row, "
                    f"to the end of the run")
        out.window = (float(t[0]), float(t[-1]))
        return out
    ts = t[0] + T.t_skip / abs(gamma)
    tw = max(ts, 0.5 * (ts + t[-1]))
    out.window = (tw, float(t[-1]))
    ev.append(f"transient t < {ts:g} discarded ({T.t_skip:g}/|γ|); window [{tw:g}, {t[-1]:g}] "
              f"({int((t >= tw).sum())} rows)")
    if t[-1] - tw < T.min_window / abs(gamma) or (t >= tw).sum() < T.min_rows:
        return undecided(f"run too short: t_end = {t[-1]:g} leaves a window of {max(t[-1] - tw, 0):g} "
                         f"(needs {T.min_window / abs(gamma):g} and {T.min_rows} rows after the transient)")
    fin = np.isfinite(th[t >= tw]).mean()
    if fin < 0.8:
        return undecided(f"θ is NaN in {100 * (1 - fin):.0f}% of the window: no long axis (isotropic shape)")
    m = _motion(t, th, ts, tw, -math.copysign(1.0, gamma), T)
    ev += m.evidence
    if m.kind == "undecided":
        return undecided(m.reason)
    if m.kind == "steady" and "ld_angle_deg" in d:
        try:
            rate = material_rate(t, th, d["ld_angle_deg"], tw)
            ev.append(f"membrane marker (ld_angle_deg) turns at {rate:.3g} rad/t relative to the long axis")
        except ValueError:
            pass
    if not multicomponent:
        out.regime = {"steady": "tank treading", "swinging": "swinging", "tumbling": "tumbling"}[m.kind]
        out.rule, out.confidence = m.rule, m.score
        return out
    surface = all(k in d for k in SURFACE_NEEDED)
    if surface:
        label, score, dev, rule = _domains(d, t, ts, tw, m, dim, gamma, T)
    else:
        label, score, dev, rule = _fallback(d, t, ts, tw, m, T)
        score *= T.fallback_confidence
    ev += dev
    if label is None:
        return undecided(rule)
    out.regime, out.rule = label, f"{m.rule}; {rule}"
    out.confidence = round(float(m.score * score), 3)
    return out


def format_classification(c: Classification) -> str:
    """Human-readable report: regime, confidence, rule, evidence."""
    head = (f"regime: undecided — {c.reason}" if c.undecided else
            f"regime: {c.regime} ({c.name}), confidence {c.confidence:.2f}")
    lines = [head]
    if not c.undecided:
        lines.append(f"rule: {c.rule}")
    lines.append(f"({'multi' if c.multicomponent else 'single'}-component, dim {c.dim if c.dim else '?'}, "
                 f"window t ∈ [{c.window[0]:g}, {c.window[1]:g}])")
    lines += ["evidence:"] + [f"  - {e}" for e in c.evidence]
    return "\n".join(lines)


__all__ = ["REGIMES", "Thresholds", "Classification", "classify", "format_classification"]
