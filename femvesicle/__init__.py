"""femvesicle: phase-field FEM solver for multicomponent vesicles in shear flow (dolfinx 0.5.2)."""
from femvesicle.config import Config, ConfigError, load as load_config

__all__ = ["Config", "ConfigError", "load_config"]
__version__ = "0.1.0"
