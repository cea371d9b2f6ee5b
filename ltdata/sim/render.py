"""Camera images of the simulator.

"reference" renders the whole scene with PyBullet's TinyRenderer every frame, as the public
reference does. "fast" gives the same picture for less: the static scene (floor, board) is
rendered once and cached with its depth; each frame renders only the moving bodies in a mirror
scene (a second, visual-only PyBullet client) and composites them by depth; arm links outside the
view are dropped from the mirror, and the arm's meshes are drawn with nearby vertices merged
(`simplified_mesh`). (Drawing the arm with its collision meshes was measured too: faster, but
~26 dB against the reference frame, so it is not used.)
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..extras import pybullet as p
from . import constants as C
from .blocks import create_visual
from .scene import add_static_scene, head_visual, tip_visual

RENDER_MODES = ("fast", "reference", "none")


@dataclass(frozen=True)
class Camera:
    """The fixed scene camera, scaled to `height`: pose and intrinsics (focal 0.803 x 320 = 256.96 px at 180x320)
    as CAMERA_POSE, CAMERA_ORIENTATION and CAMERA_INTRINSICS in the public Language-Table environment
    (google-research/language-table, language_table/environments/constants.py)."""

    height: int
    width: int
    view: tuple[float, ...]
    proj: tuple[float, ...]

    @functools.cached_property
    def _world_to_clip(self) -> np.ndarray:
        v = np.asarray(self.view).reshape(4, 4).T  # PyBullet matrices are column-major
        pr = np.asarray(self.proj).reshape(4, 4).T
        return (pr @ v).T

    def to_pixels(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (n, 3) -> pixel (col, row) and whether each lies in front of the camera."""
        hom = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ self._world_to_clip
        w = hom[:, 3]
        ndc = hom[:, :2] / np.where(np.abs(w) < 1e-9, 1e-9, w)[:, None]
        cols = (ndc[:, 0] + 1) * 0.5 * self.width
        rows = (1 - ndc[:, 1]) * 0.5 * self.height
        return np.stack([cols, rows], axis=1), w > 0


def camera(size: tuple[int, int] = (C.IMAGE_HEIGHT, C.IMAGE_WIDTH)) -> Camera:
    h, w = size
    orn = p.getQuaternionFromEuler(C.CAMERA_EULER)
    rot = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
    pos = np.array(C.CAMERA_POSITION)
    look_at = pos + rot @ np.array([0.0, 0.0, 1.0])
    up = -(rot @ np.array([0.0, 1.0, 0.0]))
    view = p.computeViewMatrix(pos.tolist(), look_at.tolist(), up.tolist())
    focal = C.CAMERA_FOCAL_PX * h / C.IMAGE_HEIGHT
    fov_deg = math.degrees(2 * math.atan(h / 2 / focal))
    proj = p.computeProjectionMatrixFOV(fov_deg, w / h, C.CAMERA_NEAR, C.CAMERA_FAR)
    return Camera(h, w, tuple(view), tuple(proj))


def _image(client: int, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """RGB and depth buffer (1.0 where nothing was drawn) from TinyRenderer."""
    _, _, rgba, depth, _ = p.getCameraImage(cam.width, cam.height, cam.view, cam.proj, renderer=p.ER_TINY_RENDERER,
                                            flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=client)
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(cam.height, cam.width, 4)[:, :, :3]
    return rgb, np.asarray(depth, dtype=np.float32).reshape(cam.height, cam.width)


@functools.lru_cache(maxsize=32)
def simplified_mesh(filename: str, grid: float) -> tuple[list, list, list] | None:
    """A binary STL's triangles with vertices merged per `grid`-sized cell (vertex clustering),
    degenerate triangles dropped, flat normals: (vertices, indices, normals) for createVisualShape,
    or None when the file is not a binary STL (the caller then loads it as it is)."""
    path = Path(filename)
    if path.suffix.lower() != ".stl" or not path.is_file():
        return None
    data = path.read_bytes()
    n = int.from_bytes(data[80:84], "little") if len(data) >= 84 else -1
    if n < 0 or len(data) != 84 + 50 * n:
        return None  # an ASCII STL
    record = np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    tris = np.frombuffer(data, dtype=record, count=n, offset=84)["v"].astype(np.float64)
    flat = tris.reshape(-1, 3)
    _, cell_of = np.unique(np.floor(flat / grid).astype(np.int64), axis=0, return_inverse=True)
    cell_of = cell_of.ravel()
    centre = np.zeros((cell_of.max() + 1, 3))
    np.add.at(centre, cell_of, flat)
    centre /= np.bincount(cell_of)[:, None]
    t = cell_of.reshape(-1, 3)
    kept = centre[t[(t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])]]
    normals = np.cross(kept[:, 1] - kept[:, 0], kept[:, 2] - kept[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    verts = kept.reshape(-1, 3)  # three vertices of its own per triangle: flat shading, as STL files load
    return verts.tolist(), list(range(len(verts))), np.repeat(normals, 3, axis=0).tolist()


class ReferenceRenderer:
    """TinyRenderer over the whole physics scene, every frame (the public reference's way)."""

    def __init__(self, client: int, scene: dict[str, Any], size: tuple[int, int]):
        self._client = client
        self.camera = camera(size)

    def render(self) -> np.ndarray:
        return _image(self._client, self.camera)[0].copy()

    def close(self) -> None:
        pass


_BOX_CORNERS = np.array(list(itertools.product((False, True), repeat=3)))  # (8, 3): take hi (True) or lo per axis


class FastRenderer:
    """Cached static background + a visual-only mirror of the moving bodies, composited by depth."""

    def __init__(self, client: int, scene: dict[str, Any], size: tuple[int, int]):
        self._src = client
        self.camera = camera(size)
        self._mirror = p.connect(p.DIRECT)
        m = self._mirror
        # 1. The static scene, rendered once in the mirror and then removed from it.
        static = add_static_scene(m)
        self._bg_rgb, self._bg_depth = _image(m, self.camera)
        for b in static:
            p.removeBody(b, physicsClientId=m)
        # 2. Mirrors of the moving bodies.
        self._blocks = {src: p.createMultiBody(0, -1, create_visual(p, m, name), physicsClientId=m)
                        for name, src in scene["blocks"].items()}
        self._effector_src = scene["effector"]
        self._head = p.createMultiBody(0, -1, head_visual(m), physicsClientId=m)
        self._tip = p.createMultiBody(0, -1, tip_visual(m), physicsClientId=m)
        self._arm = scene["arm"]
        self._links = self._arm_links()  # link index -> (visual shape, mirror body or None)
        self._link_ids = list(self._links)

    def _shape_from_data(self, geom: int, dims, filename: bytes, local_pos, local_orn, rgba) -> int:
        m = self._mirror
        kw = dict(rgbaColor=rgba, visualFramePosition=local_pos, visualFrameOrientation=local_orn, physicsClientId=m)
        if geom == p.GEOM_MESH:
            mesh = simplified_mesh(filename.decode(), C.ARM_RENDER_GRID_M / max(dims))
            if mesh is not None:
                verts, idx, normals = mesh
                return p.createVisualShape(p.GEOM_MESH, vertices=verts, indices=idx, normals=normals, meshScale=dims,
                                           **kw)
            return p.createVisualShape(p.GEOM_MESH, fileName=filename.decode(), meshScale=dims, **kw)
        raise ValueError(f"unsupported visual geometry {geom}")

    def _arm_links(self) -> dict[int, list]:
        links: dict[int, list] = {}
        visual = {v[1]: v for v in p.getVisualShapeData(self._arm, physicsClientId=self._src)}
        for link, v in visual.items():
            if link < 0:
                continue  # the URDF's world link has no visual
            links[link] = [self._shape_from_data(v[2], v[3], v[4], v[5], v[6], v[7]), None]
        return links

    def _sync(self) -> None:
        src, m = self._src, self._mirror
        for body, mirror in self._blocks.items():
            pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=src)
            p.resetBasePositionAndOrientation(mirror, pos, orn, physicsClientId=m)
        pos, orn = p.getBasePositionAndOrientation(self._effector_src, physicsClientId=src)
        p.resetBasePositionAndOrientation(self._head, pos, orn, physicsClientId=m)
        pos, orn = p.getLinkState(self._effector_src, 0, physicsClientId=src)[4:6]
        p.resetBasePositionAndOrientation(self._tip, pos, orn, physicsClientId=m)
        visible = self._in_view()
        for link, show in zip(self._link_ids, visible):
            entry = self._links[link]
            if show and entry[1] is None:
                entry[1] = p.createMultiBody(0, -1, entry[0], physicsClientId=m)
            elif not show and entry[1] is not None:
                p.removeBody(entry[1], physicsClientId=m)
                entry[1] = None
        shown = [link for link, show in zip(self._link_ids, visible) if show]
        if shown:
            for link, state in zip(shown, p.getLinkStates(self._arm, shown, physicsClientId=src)):
                p.resetBasePositionAndOrientation(self._links[link][1], state[4], state[5], physicsClientId=m)

    def _in_view(self) -> np.ndarray:
        """Per arm link: may any of it show? (its collision AABB, with a margin, against the image)."""
        boxes = np.array([p.getAABB(self._arm, link, physicsClientId=self._src) for link in self._link_ids])
        lo, hi = boxes[:, 0] - 0.01, boxes[:, 1] + 0.01  # (links, 3): a margin over the collision hull
        corners = np.where(_BOX_CORNERS[None], hi[:, None, :], lo[:, None, :])  # (links, 8, 3)
        px, front = self.camera.to_pixels(corners.reshape(-1, 3))
        px, front = px.reshape(len(lo), 8, 2), front.reshape(len(lo), 8)
        outside = ((px[:, :, 0].max(1) < 0) | (px[:, :, 0].min(1) > self.camera.width)
                   | (px[:, :, 1].max(1) < 0) | (px[:, :, 1].min(1) > self.camera.height))
        # behind the camera: hidden; straddling the camera plane: kept
        return front.any(1) & (~front.all(1) | ~outside)

    def render(self) -> np.ndarray:
        self._sync()
        rgb, depth = _image(self._mirror, self.camera)
        out = self._bg_rgb.copy()
        # empty pixels have depth 1.0, behind every background pixel
        np.copyto(out, rgb, where=(depth < self._bg_depth)[:, :, None])
        return out

    def close(self) -> None:
        if self._mirror is not None:
            p.disconnect(self._mirror)
            self._mirror = None


def make_renderer(mode: str, client: int, scene: dict[str, Any], size: tuple[int, int]):
    if mode == "none":
        return None
    if mode == "reference":
        return ReferenceRenderer(client, scene, size)
    return FastRenderer(client, scene, size)


def annotate(frame: np.ndarray, text: str, success: bool = False) -> np.ndarray:
    """Write the instruction (and a success mark) on a video frame."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    bar = max(14, frame.shape[0] // 14)
    draw.rectangle([0, 0, frame.shape[1], bar], fill=(0, 0, 0))
    draw.text((6, 2), text + ("   [success]" if success else ""), fill=(120, 255, 120) if success else (255, 255, 255))
    return np.asarray(img)
