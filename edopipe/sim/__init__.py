"""Cloth simulation in pybullet: meshes and scenes, the three environments and sample grids."""

from edopipe.sim.envs import GRIPPERS, EnvResult, run_bandage, run_env, run_lift, run_pull
from edopipe.sim.grid import BUILTIN_GRIDS, Grid, Sample, SimConfig, load_grid

__all__ = [
    "BUILTIN_GRIDS",
    "GRIPPERS",
    "EnvResult",
    "Grid",
    "Sample",
    "SimConfig",
    "load_grid",
    "run_bandage",
    "run_env",
    "run_lift",
    "run_pull",
]
