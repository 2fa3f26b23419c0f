"""The split-step loop: one ``advance(dt)`` per time step, in the order of the scheme.

    no-flow         Step 1 membrane (φ, ω, g), Step 2 composition (c, ω_c); u ≡ 0
    fixed-membrane  Step 2 only, φ held and ω its projection (paper section 3.1)

Each step owns its forms, matrices and KSP; a stepper is rebuilt (``make``)
when the State is rebuilt on a new mesh.
"""
from __future__ import annotations

from femvesicle.io import logger


class NoFlow:
    """Membrane relaxation with composition, u ≡ 0."""

    def __init__(self, state, cfg):
        from femvesicle.composition import CompositionStep
        from femvesicle.membrane import MembraneStep

        self.membrane = MembraneStep(state, cfg)
        self.composition = CompositionStep(state, cfg)

    def advance(self, dt: float) -> None:
        self.membrane.advance(dt)      # (φ, ω, g)ⁿ⁺¹ from φⁿ, cⁿ, uⁿ
        self.composition.advance(dt)   # (c, ω_c)ⁿ⁺¹ with ζ(φⁿ⁺¹), ωⁿ⁺¹


class FixedMembrane:
    """Phase separation on a fixed membrane (φ held, u ≡ 0)."""

    def __init__(self, state, cfg):
        from femvesicle.composition import FixedMembraneComposition

        self.composition = FixedMembraneComposition(state, cfg)

    def advance(self, dt: float) -> None:
        self.composition.advance(dt)


def make(state, cfg, mode: str):
    cls = {"no-flow": NoFlow, "fixed-membrane": FixedMembrane}[mode]
    logger.info("stepper: %s (%s)", mode, cls.__doc__.strip().splitlines()[0])
    return cls(state, cfg)
