"""The static scene (floor and board): built the same way in the physics client and in the fast
renderer's mirror, so the cached background is the very picture of the physics scene."""

from __future__ import annotations

import pybullet as p
import pybullet_data

from ..workspace import BOARD_CENTER, BOARD_SIZE
from . import constants as C


def add_static_scene(client: int) -> tuple[int, int]:
    """Floor plane (with collisions) and the visual-only board; returns their body ids."""
    p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
    plane = p.loadURDF(C.PLANE_URDF, [0, 0, C.PLANE_Z], physicsClientId=client)
    half = [BOARD_SIZE[0] / 2, BOARD_SIZE[1] / 2, C.BOARD_THICKNESS / 2]
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=C.BOARD_RGBA, physicsClientId=client)
    board = p.createMultiBody(0, -1, vis, basePosition=[*BOARD_CENTER, -C.BOARD_THICKNESS / 2], physicsClientId=client)
    return plane, board
