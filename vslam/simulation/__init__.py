"""Synthetic stereo sequences: a seeded textured city-block world, a loop trajectory and a ray-casting renderer."""

from vslam.simulation.scene import CityBlockLayout, Plane, Scene, build_city_block, make_plane, wall
from vslam.simulation.texture import Texture
from vslam.simulation.trajectory import drive_loop, loop_path, relative_to_first
from vslam.simulation.render import RenderedView, apply_optics, render_stereo, render_view, right_camera_pose, to_uint8

__all__ = [
    "CityBlockLayout",
    "Plane",
    "Scene",
    "Texture",
    "build_city_block",
    "make_plane",
    "wall",
    "drive_loop",
    "loop_path",
    "relative_to_first",
    "RenderedView",
    "apply_optics",
    "render_stereo",
    "render_view",
    "right_camera_pose",
    "to_uint8",
]
