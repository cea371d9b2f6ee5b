"""The simulator's full state: every block's xy and yaw, the measured effector and its commanded target."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SimState:
    blocks: tuple[str, ...]  # blocks in play, in a fixed order
    block_xy: np.ndarray  # (n, 2) float64, metres
    block_yaw: np.ndarray  # (n,) radians
    effector_xy: np.ndarray  # (2,) measured
    target_xy: np.ndarray  # (2,) commanded
    time_s: float = 0.0

    def xy(self, block: str) -> np.ndarray:
        return self.block_xy[self.blocks.index(block)]

    def vector(self) -> np.ndarray:
        """The paper's flat state: (x, y, yaw) per block, then the effector xy."""
        per_block = np.concatenate([self.block_xy, self.block_yaw[:, None]], axis=1).ravel()
        return np.concatenate([per_block, self.effector_xy]).astype(np.float32)
