"""The split-step loop: one ``advance(dt)`` per time step, in the order of the scheme.

    coupled         Steps 1–4: membrane, composition, fluid (projection), inextensibility λ
                    (physics.flow = "shear" or "quiescent")
    no-flow         Step 1 membrane (φ, ω, g), Step 2 composition (c, ω_c); u ≡ 0
    fixed-membrane  Step 2 only, φ held and ω from the initial profile (paper section 3.1)

Each step owns its forms, matrices and KSP; a stepper is rebuilt (``make``)
when the State is rebuilt on a new mesh.

``history()`` of a stepper: the Functions beyond the State that its next step reads
(previous-step copies, the last tentative velocity). They are restored with the State
when an adaptive step is rejected (timestep.Snapshot) and stored in checkpoints
(femvesicle.run); :func:`restore_history` puts them back into a rebuilt stepper.
"""
from __future__ import annotations

from femvesicle.io import logger
from femvesicle.solvers import Record


def capillary_dt(cfg) -> float:
    """Largest Δt for the explicit surface-tension force: 0.5 min(μ) h / (Cs max σ).

    The membrane force enters the momentum equation explicitly (Fⁿ), so a
    capillary wave of length h must not be amplified in one viscous step
    (Δt ≲ μh/σ). Measured (2D ellipse, h = 0.05, default physics, quiescent):
    energy decreasing at Δt = 5·10⁻⁴, a bump at 10⁻³, growth at 5·10⁻³
    (μh/σ = 1.9·10⁻³)."""
    p = cfg.physics
    sigma_max = max(1.0, p.sigma_S)
    if p.Cs == 0:
        return float("inf")
    return 0.5 * min(1.0, p.mu_ratio) * cfg.mesh.h_membrane / (p.Cs * sigma_max)


class Coupled:
    """The full split-step scheme with the fluid (MODEL.md Steps 1–4)."""

    def __init__(self, state, cfg):
        from femvesicle.composition import CompositionStep
        from femvesicle.fluid import FluidStep, InextensibilityStep
        from femvesicle.membrane import AreaFeedback, MembraneStep

        p = cfg.physics
        self.state = state
        self.membrane = MembraneStep(state, cfg)
        self.composition = CompositionStep(state, cfg)
        self.fluid = FluidStep(state, cfg)
        self.inextensibility = (InextensibilityStep(state, cfg, boundary=self.fluid.boundary)
                                if p.inextensibility else None)
        self.feedback = AreaFeedback(cfg)
        logger.info("inextensibility %s", f"on (xi = {p.xi:g})" if p.inextensibility else "off (lambda = 0)")
        dt_max = capillary_dt(cfg)
        if cfg.time.auto or cfg.time.dt > dt_max:
            logger.warning("time.dt = %s exceeds the explicit membrane-force limit %.2g of the split scheme "
                           "(0.5 min(mu) h_membrane / (Cs max(sigma)), docs/coupled.md): the energy may grow; "
                           "solver.coupling = \"implicit\" has no such limit", cfg.time.dt, dt_max)

    def advance(self, dt: float) -> Record:
        S_old = self.membrane.area()
        rec = self.membrane.advance(dt)       # (φ, ω, g)ⁿ⁺¹, advected by uⁿ
        self.feedback.check(self.state, S_old, self.membrane.area(), dt)
        rec += self.composition.advance(dt)   # (c, ω_c)ⁿ⁺¹ with ζ(φⁿ⁺¹), ωⁿ⁺¹
        rec += self.fluid.advance(dt)         # uⁿ⁺¹, pⁿ⁺¹ with Fⁿ and ∇·(ζPλⁿ)
        if self.inextensibility is not None:
            rec += self.inextensibility.advance()  # λⁿ⁺¹ from P:∇uⁿ⁺¹
        return rec

    def history(self) -> list:
        """φⁿ of the fluid step's Pⁿ, φⁿ of the composition step, and ũ (the initial guess of
        the next tentative-velocity solve, solver.fluid = "iterative")."""
        return [self.fluid.phi_P, self.composition.phi_n, self.fluid.u_tilde]

    def restored(self) -> None:
        """After restore_history: ũ back into the velocity KSP's vector (its "previous" guess)."""
        v = self.fluid.velocity
        if v.guess == "previous":
            v.gather()
            v._w_to_x()


class NoFlow:
    """Membrane relaxation with composition, u ≡ 0."""

    def __init__(self, state, cfg):
        from femvesicle.composition import CompositionStep
        from femvesicle.membrane import AreaFeedback, MembraneStep

        self.state = state
        self.membrane = MembraneStep(state, cfg)
        self.composition = CompositionStep(state, cfg)
        self.feedback = AreaFeedback(cfg)

    def advance(self, dt: float) -> Record:
        S_old = self.membrane.area()
        rec = self.membrane.advance(dt)       # (φ, ω, g)ⁿ⁺¹ from φⁿ, cⁿ, uⁿ
        self.feedback.check(self.state, S_old, self.membrane.area(), dt)
        return rec + self.composition.advance(dt)   # (c, ω_c)ⁿ⁺¹ with ζ(φⁿ⁺¹), ωⁿ⁺¹

    def history(self) -> list:
        """φⁿ of the composition step."""
        return [self.composition.phi_n]


class FixedMembrane:
    """Phase separation on a fixed membrane (φ held, u ≡ 0)."""

    def __init__(self, state, cfg):
        from femvesicle.composition import FixedMembraneComposition

        self.composition = FixedMembraneComposition(state, cfg)

    def advance(self, dt: float) -> Record:
        return self.composition.advance(dt)

    def history(self) -> list:
        """φⁿ of the composition step (φ is held: equal to the State's φ)."""
        return [self.composition.composition.phi_n]


def make(state, cfg, mode: str):
    cls = {"coupled": Coupled, "no-flow": NoFlow, "fixed-membrane": FixedMembrane}[mode]
    if mode == "coupled" and cfg.solver.coupling == "implicit":
        from femvesicle.coupled import ImplicitCoupled as cls
    logger.info("stepper: %s (%s)", mode, cls.__doc__.strip().splitlines()[0])
    return cls(state, cfg)


def history(stepper) -> list:
    """The stepper's ``history()`` Functions ([] for a stepper without one)."""
    return list(getattr(stepper, "history", lambda: [])())


def restore_history(stepper, values) -> None:
    """Put stored ``history()`` values back (``values``: Functions on the same spaces, or
    arrays of the local dofs, in the order of ``history()``) into a freshly built stepper."""
    funcs = history(stepper)
    if len(values) != len(funcs):
        raise ValueError(f"restore_history: {type(stepper).__name__} keeps {len(funcs)} history "
                         f"fields, {len(values)} given")
    for f, v in zip(funcs, values):
        f.x.array[:] = getattr(getattr(v, "x", None), "array", v)
        f.x.scatter_forward()
    hook = getattr(stepper, "restored", None)
    if hook is not None:
        hook()


def linear_systems(stepper) -> list:
    """Every solvers.LinearSystem the stepper owns (its steps' systems, one level down)."""
    from femvesicle.solvers import LinearSystem

    found, seen = [], set()

    def walk(obj, depth):
        if id(obj) in seen or depth > 3:
            return
        seen.add(id(obj))
        if isinstance(obj, LinearSystem):
            found.append(obj)
            return
        if not type(obj).__module__.startswith("femvesicle"):
            return
        for v in vars(obj).values():
            if isinstance(v, (list, tuple)):
                for w in v:
                    walk(w, depth + 1)
            elif hasattr(v, "__dict__"):
                walk(v, depth + 1)

    walk(stepper, 0)
    return found


def fresh_preconditioners(stepper) -> int:
    """Rebuild every lagged preconditioner at its next solve (solvers.PCLag.force), as a newly
    built stepper does. Called after each checkpoint, so that a run resumed from it and the
    unbroken run take the same steps with the same preconditioners. Returns the count."""
    systems = linear_systems(stepper)
    for s in systems:
        s.lag.force()
    forget = getattr(stepper, "forget_jacobian", None)  # a kept Jacobian (coupled anderson) too
    if forget is not None:
        forget()
    return len(systems)
