"""The simulator's state: what a task reads (`SimState`) and what it takes to put a world back
exactly as it was (`Layout`: full block poses, arm joints, effector pose, commanded target)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import LtdataError


@dataclass(frozen=True)
class SimState:
    blocks: tuple[str, ...]  # blocks in play, in a fixed order
    block_xy: np.ndarray  # (n, 2) float64, metres
    block_yaw: np.ndarray  # (n,) radians
    effector_xy: np.ndarray  # (2,) measured (link 6's centre of mass, as the public env reports it)
    target_xy: np.ndarray  # (2,) commanded
    time_s: float = 0.0

    def xy(self, block: str) -> np.ndarray:
        return self.block_xy[self.blocks.index(block)]

    def vector(self) -> np.ndarray:
        """The paper's flat state: (x, y, yaw) per block, then the effector xy."""
        per_block = np.concatenate([self.block_xy, self.block_yaw[:, None]], axis=1).ravel()
        return np.concatenate([per_block, self.effector_xy]).astype(np.float32)


@dataclass(frozen=True)
class Layout:
    """A world to reset to (e.g. a recorded episode's first frame, or another simulator's board).

    block_pose rows are (x, y, z, qx, qy, qz, qw) of each block's origin (the middle of its bottom
    face); joints are the arm's six joint angles; effector_pose is the effector body's base pose,
    None to put it where link 6 holds it.
    """

    blocks: tuple[str, ...]
    block_pose: np.ndarray  # (n, 7)
    target_xy: np.ndarray  # (2,)
    joints: np.ndarray  # (6,)
    effector_pose: np.ndarray | None = None  # (7,)

    def __post_init__(self) -> None:
        pose = np.asarray(self.block_pose, float)
        shapes = (pose.shape, np.asarray(self.joints).shape, np.asarray(self.target_xy).shape)
        if shapes != ((len(self.blocks), 7), (6,), (2,)):
            raise LtdataError(f"layout: expected {len(self.blocks)} block poses of 7 numbers, 6 joints and a 2-d "
                              "target,"
                              f" got shapes {shapes}")
        if self.effector_pose is not None and np.asarray(self.effector_pose).shape != (7,):
            raise LtdataError("layout: the effector pose has 7 numbers (x, y, z, qx, qy, qz, qw)")
