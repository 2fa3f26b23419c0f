"""femvesicle: phase-field FEM solver for multicomponent vesicles in shear flow (dolfinx 0.5.2)."""
import os

# SCOTCH 7 (dolfinx's graph partitioner) runs several threads by default, and with them it
# does not partition the same mesh the same way twice (6 builds of one 2D mesh on 2 ranks gave
# 4 different partitions; with one thread all 6 were the same): one thread makes the partition,
# and so the dof numbering, repeat on K ranks. SCOTCH reads the variable at each partition, so
# it also holds after an earlier dolfinx import.
os.environ.setdefault("SCOTCH_PTHREAD_NUMBER", "1")

from femvesicle.config import Config, ConfigError, load as load_config  # noqa: E402

__all__ = ["Config", "ConfigError", "load_config"]
__version__ = "0.1.0"
