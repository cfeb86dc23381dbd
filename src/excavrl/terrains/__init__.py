"""Terrain specs (data) and the particle shapes they describe."""

from .catalog import (
    HELD_OUT_TERRAINS,
    TRAINING_TERRAINS,
    get_terrain,
    register,
    terrain_names,
)
from .spec import TerrainSpec

__all__ = [
    "HELD_OUT_TERRAINS",
    "TRAINING_TERRAINS",
    "TerrainSpec",
    "get_terrain",
    "register",
    "terrain_names",
]
