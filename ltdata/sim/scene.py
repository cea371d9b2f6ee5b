"""What the scene is made of, built the same way in the physics client and in the fast renderer's
mirror (so the cached background is the very picture of the physics scene): the floor, the
visual-only board, and the end effector's shapes.

The board is a flat 0.4572 x 0.6096 m quad at z = 0, 0.2 grey, as the public env's workspace; the
effector is the public one's geometry: a dark 10 mm head fixed at link 6 and the grey pushing
cylinder further along link 6's axis.
"""

from __future__ import annotations

import math

import pybullet_data

from ..extras import pybullet as p
from ..workspace import BOARD_CENTER, BOARD_SIZE
from . import constants as C


def add_static_scene(client: int) -> tuple[int, int]:
    """Floor plane (with collisions) and the visual-only board; returns their body ids."""
    p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
    plane = p.loadURDF(C.PLANE_URDF, [0, 0, C.PLANE_Z], physicsClientId=client)
    hx, hy = BOARD_SIZE[0] / 2, BOARD_SIZE[1] / 2
    corners = [[hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0], [-hx, -hy, 0.0]]
    vis = p.createVisualShape(p.GEOM_MESH, vertices=corners, indices=[0, 1, 2, 0, 2, 3], normals=[[0, 0, 1]] * 4,
                              uvs=[[1, 0], [1, 1], [0, 1], [0, 0]], rgbaColor=C.BOARD_RGBA, physicsClientId=client)
    board = p.createMultiBody(0, -1, vis, basePosition=[*BOARD_CENTER, 0.0], physicsClientId=client)
    return plane, board


def _ring(radius: float, segments: int, z: float) -> list[list[float]]:
    return [[radius * math.cos(2 * math.pi * k / segments), radius * math.sin(2 * math.pi * k / segments), z]
            for k in range(segments)]


def head_visual(client: int) -> int:
    """The effector head: a flat-shaded 64-gon prism from link 6 along its +z."""
    n, r, h = C.HEAD_SEGMENTS, C.EFFECTOR_HEAD_RADIUS, C.EFFECTOR_HEAD_LENGTH
    verts, normals, idx = [], [], []
    for z, nz in ((0.0, -1.0), (h, 1.0)):  # caps
        base = len(verts)
        verts += _ring(r, n, z)
        normals += [[0.0, 0.0, nz]] * n
        for k in range(1, n - 1):
            idx += [base, base + k, base + k + 1] if nz > 0 else [base, base + k + 1, base + k]
    for k in range(n):  # sides
        a, b = 2 * math.pi * k / n, 2 * math.pi * (k + 1) / n
        mid = (a + b) / 2
        base = len(verts)
        verts += [[r * math.cos(a), r * math.sin(a), 0.0], [r * math.cos(b), r * math.sin(b), 0.0],
                  [r * math.cos(b), r * math.sin(b), h], [r * math.cos(a), r * math.sin(a), h]]
        normals += [[math.cos(mid), math.sin(mid), 0.0]] * 4
        idx += [base, base + 1, base + 2, base, base + 2, base + 3]
    return p.createVisualShape(p.GEOM_MESH, vertices=verts, indices=idx, normals=normals, uvs=[[0.0, 0.0]] * len(verts),
                               rgbaColor=C.EFFECTOR_HEAD_RGBA, physicsClientId=client)


def tip_visual(client: int) -> int:
    return p.createVisualShape(p.GEOM_CYLINDER, radius=C.EFFECTOR_RADIUS, length=C.EFFECTOR_LENGTH,
                               rgbaColor=C.EFFECTOR_RGBA, physicsClientId=client)


def add_effector(client: int, position, orientation) -> int:
    """The end effector body: the head as base, the pushing cylinder as a fixed link. Collisions
    are convex hulls of the head prism and of a 32-gon cylinder (what PyBullet's URDF importer
    builds for the public effector), inertia as PyBullet computes it, scaled x3."""
    head = p.createCollisionShape(p.GEOM_MESH, vertices=_ring(C.EFFECTOR_HEAD_RADIUS, C.HEAD_SEGMENTS, 0.0)
                                  + _ring(C.EFFECTOR_HEAD_RADIUS, C.HEAD_SEGMENTS, C.EFFECTOR_HEAD_LENGTH),
                                  physicsClientId=client)
    half = C.EFFECTOR_LENGTH / 2
    tip = p.createCollisionShape(p.GEOM_MESH, vertices=_ring(C.EFFECTOR_RADIUS, C.CYLINDER_HULL_SEGMENTS, -half)
                                 + _ring(C.EFFECTOR_RADIUS, C.CYLINDER_HULL_SEGMENTS, half), physicsClientId=client)
    body = p.createMultiBody(C.EFFECTOR_LINK_MASS, head, head_visual(client), basePosition=position,
                             baseOrientation=orientation, linkMasses=[C.EFFECTOR_LINK_MASS],
                             linkCollisionShapeIndices=[tip], linkVisualShapeIndices=[tip_visual(client)],
                             linkPositions=[[0, 0, C.EFFECTOR_TIP_OFFSET]], linkOrientations=[[0, 0, 0, 1]],
                             linkInertialFramePositions=[[0, 0, 0]], linkInertialFrameOrientations=[[0, 0, 0, 1]],
                             linkParentIndices=[0], linkJointTypes=[p.JOINT_FIXED], linkJointAxis=[[0, 0, 1]],
                             physicsClientId=client)
    for link in (-1, 0):
        inertia = p.getDynamicsInfo(body, link, physicsClientId=client)[2]
        p.changeDynamics(body, link, lateralFriction=C.EFFECTOR_FRICTION, rollingFriction=C.ROLLING_FRICTION,
                         localInertiaDiagonal=[C.EFFECTOR_INERTIA_SCALE * v for v in inertia], physicsClientId=client)
    return body
