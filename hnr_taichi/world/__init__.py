"""The synthetic 3-D world: procedural houses, mesh loading, RGB-D panoramas, navigability.

Quick start::

    from hnr_taichi.world import World
    world = World.from_seed(0, n_rooms=6)
    start = world.sample_navigable_point(numpy.random.default_rng(0))[0]
    pano = world.render_panorama(start, heading=0.0)  # rgb [12, 224, 224, 3], depth [12, 224, 224]
"""

from hnr_taichi.assets import assets_dir
from hnr_taichi.world.body import Action, Agent, AgentState, StepResult
from hnr_taichi.world.catalog import ROOM_TYPES, Catalog, Category, load_catalog
from hnr_taichi.world.houses import (
    Door,
    HouseObject,
    HouseSpec,
    Room,
    build_house_mesh,
    cached_house,
    generate_house,
    load_house_spec,
    save_house,
    validate_spec,
)
from hnr_taichi.world.mesh import MeshData, load_mesh, mesh_data_from_trimesh
from hnr_taichi.world.navigation import OccupancyGrid, estimate_floor_height
from hnr_taichi.world.raycast import Renderer, RenderResult
from hnr_taichi.world.up_axis import (
    UP_AXES,
    UpAxisChoice,
    detect_up_axis,
    floor_footprints,
    parse_up,
    rotate_mesh,
    up_rotation,
)
from hnr_taichi.world.world import World

__all__ = [
    "ROOM_TYPES",
    "UP_AXES",
    "Action",
    "Agent",
    "AgentState",
    "Catalog",
    "Category",
    "Door",
    "HouseObject",
    "HouseSpec",
    "MeshData",
    "OccupancyGrid",
    "RenderResult",
    "Renderer",
    "Room",
    "StepResult",
    "UpAxisChoice",
    "World",
    "assets_dir",
    "build_house_mesh",
    "cached_house",
    "detect_up_axis",
    "estimate_floor_height",
    "floor_footprints",
    "generate_house",
    "load_catalog",
    "load_house_spec",
    "load_mesh",
    "mesh_data_from_trimesh",
    "parse_up",
    "rotate_mesh",
    "save_house",
    "up_rotation",
    "validate_spec",
]
