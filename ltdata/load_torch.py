"""A torch view of :func:`ltdata.load`: one item per step, shaped like LeRobotDataset's items.

Kept apart from ``load.py`` so that ``import ltdata`` and ``ltdata.load`` never import torch.
"""

from __future__ import annotations

import bisect
from typing import Any

import numpy as np

from .errors import LtdataError
from .extras import require_extra
from .schema import lerobot_image_key

torch = require_extra("torch", "train", "ds.torch()")


class StepDataset(torch.utils.data.Dataset):
    """``ds.torch()``: item i is a dict with the step's numeric columns as float32 tensors, the camera
    frame as a (3, H, W) float tensor in [0, 1] (LeRobot's convention), ``task`` (the instruction),
    ``episode_index`` and ``frame_index``. The last episode read is cached, so sequential access
    (one episode at a time, or shuffle=False) reads and decodes each episode once."""

    def __init__(self, dataset: Any, camera: str | None = None, *, images: bool = True):
        if camera is not None and camera not in dataset.cameras:
            raise LtdataError(f"no camera {camera!r}; the dataset has {dataset.cameras}")
        self.dataset, self.images = dataset, images and bool(dataset.cameras)
        self.camera = camera or (dataset.cameras[0] if dataset.cameras else None)
        self._starts = np.concatenate([[0], np.cumsum(dataset.lengths)]).astype(int).tolist()
        self._cached: tuple[int, Any, np.ndarray | None] | None = None

    def __len__(self) -> int:
        return self._starts[-1]

    def _episode(self, e: int) -> tuple[Any, np.ndarray | None]:
        if self._cached is None or self._cached[0] != e:
            ep = self.dataset[e]
            self._cached = (e, ep, ep.frames(self.camera).all() if self.images else None)
        return self._cached[1], self._cached[2]

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"step {i} of {len(self)}")
        i %= len(self)
        e = bisect.bisect_right(self._starts, i) - 1
        k = i - self._starts[e]
        ep, frames = self._episode(e)
        item: dict[str, Any] = {key: torch.as_tensor(np.asarray(v[k], np.float32)) for key, v in ep.columns.items()}
        if frames is not None:
            item[lerobot_image_key(self.camera)] = torch.from_numpy(frames[k]).permute(2, 0, 1).float() / 255.0
        item.update(task=ep.instruction, episode_index=e, frame_index=k)
        return item

    def __repr__(self) -> str:
        return f"<ltdata StepDataset: {len(self)} steps of {len(self.dataset)} episodes, camera {self.camera!r}>"
