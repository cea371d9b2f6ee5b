"""A fast training loader for any local LeRobot v3.0 dataset: 4-frame windows, action, instruction.

Why it is fast: stock `LeRobotDataset` seeks and decodes every frame of every window for every
item; here each episode's frames are decoded once, sequentially, and every window of that
episode is cut from them (optionally kept in an on-disk cache of decoded frames). Items from
several episodes are mixed by a shuffle buffer, episodes are spread over DataLoader workers,
and everything random is drawn from (seed, epoch, worker), so a run is reproducible.
"""

from __future__ import annotations

import hashlib
import io
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from ..errors import InputError
from ..formats.lerobot import INFO_PATH, STATS_PATH, DatasetReader, split_indices
from ..schema import ACTION, lerobot_image_key
from ..store import atomic_write_bytes

VALIDATION_SPLITS = ("validation", "val")
STD_FLOOR = 1e-6  # a constant action axis must not divide by zero
RESIZE_BATCH = 64  # decoded frames resized at a time
CACHE_VERSION = 2  # 2: frames resized by resize_frames (1: by FFmpeg's scaler)


@dataclass
class LoaderConfig:
    """What the loader reads and how it mixes and augments (image size is the policy's input size)."""

    camera: str = ""  # "" = the dataset's only camera (observation.images.<camera>)
    num_workers: int = 2
    shuffle_buffer: int = 2048  # items kept for mixing across episodes
    augment: bool = True
    crop_fraction: float = 0.95  # random crop (shared by the window), resized back
    brightness: float = 0.1  # photometric jitter ranges (factor 1 +- x; hue shift +- x)
    contrast: float = 0.1
    saturation: float = 0.1
    hue: float = 0.02
    cache_dir: str = ""  # "" = no decoded-frame cache
    val_fraction: float = 0.05  # fallback split when the dataset records none
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class ActionStats:
    """Action z-scoring from the dataset's stats.json; the policy undoes it at inference."""

    mean: tuple[float, ...]
    std: tuple[float, ...]

    def normalize(self, action: np.ndarray) -> np.ndarray:
        return ((action - np.asarray(self.mean)) / self._std()).astype(np.float32)

    def denormalize(self, value: np.ndarray) -> np.ndarray:
        return (value * self._std() + np.asarray(self.mean)).astype(np.float32)

    def _std(self) -> np.ndarray:
        return np.maximum(np.asarray(self.std, dtype=np.float64), STD_FLOOR)

    def to_dict(self) -> dict[str, list[float]]:
        return {"mean": list(self.mean), "std": list(self.std)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ActionStats:
        return cls(tuple(float(v) for v in d["mean"]), tuple(float(v) for v in d["std"]))


@dataclass(frozen=True)
class Episode:
    index: int
    length: int
    from_index: int  # global row index of the first step
    video: Path
    from_timestamp: float


def window_indices(step: int, history: int) -> list[int]:
    """Frames of the window ending at `step`; the episode's first frame repeats before its start."""
    return [max(step - history + 1 + i, 0) for i in range(history)]


def _vectors(column: pa.ChunkedArray, width: int) -> np.ndarray:
    flat = pa.concat_arrays([c.flatten() for c in column.chunks]) if column.num_chunks else pa.array([], pa.float32())
    return np.asarray(flat.to_numpy(zero_copy_only=False), dtype=np.float32).reshape(-1, width)


class LeRobotDatasetInfo:
    """The parts of a LeRobot v3.0 dataset the policy needs: one camera, action, task, stats, split
    (read through the one LeRobot reader, ``ltdata.formats.lerobot.DatasetReader``)."""

    def __init__(self, root: str | Path, camera: str = ""):
        self.reader = DatasetReader(root)
        self.root = self.reader.root
        self.info = self.reader.info
        self.fps = float(self.reader.fps)
        features = self.reader.features
        where = self.root / INFO_PATH
        self.camera_key = self._camera_key(features, camera)
        if features[self.camera_key].get("dtype") != "video":
            raise InputError(f"{where}: feature {self.camera_key!r} is stored as "
                             f"{features[self.camera_key].get('dtype')!r}; only video cameras are read")
        self.action_key = ACTION.lerobot
        if self.action_key not in features:
            raise InputError(f"{where}: no {self.action_key!r} feature; features: {sorted(features)}")
        self.action_dim = int(np.prod(features[self.action_key]["shape"]))
        height, width = features[self.camera_key]["shape"][:2]
        self.video_size = (int(height), int(width))
        self.stats = self._action_stats()
        self.tasks = self._tasks()
        self.episodes = self._episodes()
        self._load_steps()

    def _camera_key(self, features: dict[str, Any], camera: str) -> str:
        prefix = lerobot_image_key("")
        cameras = sorted(k for k in features if k.startswith(prefix))
        where = self.root / INFO_PATH
        if camera:
            key = camera if camera.startswith(prefix) else lerobot_image_key(camera)
            if key not in features:
                raise InputError(f"{where}: no camera feature {key!r}; cameras: {cameras or 'none'}")
            return key
        if not cameras:
            raise InputError(f"{where}: no camera feature (observation.images.*)")
        if len(cameras) != 1:
            raise InputError(f"{where}: several cameras {cameras}; pick one with camera = NAME")
        return cameras[0]

    def _action_stats(self) -> ActionStats:
        path = self.root / STATS_PATH
        stats = self.reader.stats("the action normalization needs the dataset's statistics (meta/stats.json)")
        entry = stats.get(self.action_key, {})
        if not isinstance(entry, dict) or "mean" not in entry or "std" not in entry:
            raise InputError(f"{path}: no mean/std for {self.action_key!r}; recompute the dataset statistics")
        mean = np.asarray(entry["mean"], dtype=np.float64).reshape(-1)
        std = np.asarray(entry["std"], dtype=np.float64).reshape(-1)
        if mean.shape != (self.action_dim,) or std.shape != (self.action_dim,) or not np.all(np.isfinite([mean, std])):
            raise InputError(f"{path}: {self.action_key!r} mean/std must be {self.action_dim} finite numbers")
        return ActionStats(tuple(mean.tolist()), tuple(std.tolist()))

    def _tasks(self) -> list[str]:
        by_index = self.reader.tasks()
        tasks = [""] * (max(by_index) + 1 if by_index else 0)
        for i, name in by_index.items():
            tasks[i] = name
        return tasks

    def _episodes(self) -> list[Episode]:
        cam = self.camera_key
        cols = ["episode_index", "length", "dataset_from_index", f"videos/{cam}/chunk_index",
                f"videos/{cam}/file_index", f"videos/{cam}/from_timestamp"]
        return [Episode(int(row["episode_index"]), int(row["length"]), int(row["dataset_from_index"]),
                        self.reader.video_file(cam, row), float(row[f"videos/{cam}/from_timestamp"]))
                for row in self.reader.episodes(cols).to_pylist()]

    def _load_steps(self) -> None:
        """Actions and task indices of every step, in global `index` order."""
        table = self.reader.data(["index", "task_index", self.action_key])
        index = np.asarray(table.column("index").to_numpy())
        order = np.argsort(index, kind="stable")
        self._row_of_index = {int(v): i for i, v in enumerate(index[order])} if not np.array_equal(
            index[order], np.arange(len(index))) else None
        self.actions = _vectors(table.column(self.action_key), self.action_dim)[order]
        self.task_index = np.asarray(table.column("task_index").to_numpy(), dtype=np.int64)[order]
        if not np.all(np.isfinite(self.actions)):
            bad = int(index[order][np.flatnonzero(~np.isfinite(self.actions).all(1))[0]])
            raise InputError(f"{self.root / 'data'}: non-finite action at index {bad}")

    def rows(self, ep: Episode) -> slice:
        start = ep.from_index if self._row_of_index is None else self._row_of_index[ep.from_index]
        return slice(start, start + ep.length)

    def split(self, val_fraction: float) -> tuple[list[Episode], list[Episode]]:
        """(train, validation) episodes: the dataset's recorded split, else the last `val_fraction` of episodes.

        ltdata's publisher records `splits.validation` in info.json; datasets written by stock lerobot
        only have `train: 0:N`, which says nothing about validation, so the fallback holds out the
        last ceil(val_fraction * N) episodes (at least one when there are two or more).
        """
        splits: dict[str, str] = self.info.get("splits", {}) or {}
        by_index = {e.index: e for e in self.episodes}
        val_name = next((name for name in VALIDATION_SPLITS if name in splits), None)
        if val_name is not None:
            val_ids = self._range_ids(splits[val_name], val_name)
            train_ids = self._range_ids(splits["train"], "train") if "train" in splits else set(by_index) - val_ids
            return ([by_index[i] for i in sorted(train_ids) if i in by_index],
                    [by_index[i] for i in sorted(val_ids) if i in by_index])
        n = len(self.episodes)
        n_val = 0 if n < 2 else max(1, math.ceil(val_fraction * n))
        return self.episodes[: n - n_val], self.episodes[n - n_val:]

    def _range_ids(self, spec: str, name: str) -> set[int]:
        return set(split_indices(spec, f"{self.root / INFO_PATH}: splits.{name}"))

    def fingerprint(self) -> str:
        return hashlib.sha256((self.root / INFO_PATH).read_bytes()).hexdigest()[:16]


def resize_frames(frames: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(N, 3, H, W) uint8 -> (N, 3, height, width) uint8, bilinear with antialiasing.

    The one downscale between a camera frame and the policy's input: the loader applies it to the
    decoded dataset frames and a running policy (`LavaPolicy.act`) to its camera frames, so a
    policy sees at run time what it was trained on."""
    if tuple(frames.shape[-2:]) == tuple(size):
        return frames
    x = torch.nn.functional.interpolate(frames.float(), size=tuple(size), mode="bilinear", antialias=True,
                                        align_corners=False)
    return x.round_().clamp_(0, 255).to(torch.uint8)


def _resize_into(out: np.ndarray, ks: list[int], frames: list[np.ndarray]) -> None:
    batch = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2)
    out[ks] = resize_frames(batch, out.shape[1:3]).permute(0, 2, 3, 1).numpy()


def decode_episode(ds: LeRobotDatasetInfo, ep: Episode, height: int, width: int) -> np.ndarray:
    """All frames of one episode, decoded in one sequential pass at the video's size and brought to
    (height, width) by `resize_frames`: (length, height, width, 3) uint8."""
    import av

    from ..video import open_input  # the decode guard against FFmpeg's log callback (see there)

    out = np.empty((ep.length, height, width, 3), dtype=np.uint8)
    filled = np.zeros(ep.length, dtype=bool)
    half = 0.5 / ds.fps
    ks: list[int] = []
    pending: list[np.ndarray] = []
    try:
        with open_input(ep.video) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            tb = float(stream.time_base)
            container.seek(int(ep.from_timestamp / tb), stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = float(frame.pts * tb) - ep.from_timestamp
                k = round(t * ds.fps)
                if k < 0 or abs(t - k / ds.fps) > half:
                    continue
                if k >= ep.length:
                    break
                ks.append(k)
                pending.append(frame.to_ndarray(format="rgb24"))
                filled[k] = True
                if len(pending) == RESIZE_BATCH:
                    _resize_into(out, ks, pending)
                    ks, pending = [], []
    except (av.error.FFmpegError, OSError) as exc:
        raise InputError(f"{ep.video}: cannot decode episode {ep.index}: {exc}") from None
    if pending:
        _resize_into(out, ks, pending)
    if not filled.all():
        raise InputError(f"{ep.video}: episode {ep.index} has {int(filled.sum())} of {ep.length} frames from "
                          f"t={ep.from_timestamp:.3f} s")
    return out


class FrameCache:
    """Decoded episodes as .npy files (memory-mapped on read), keyed by dataset, camera and size."""

    def __init__(self, root: Path, ds: LeRobotDatasetInfo, height: int, width: int):
        key = f"v{CACHE_VERSION}-{ds.fingerprint()}-{ds.camera_key}-{height}x{width}"
        self.dir = root / key
        self.dir.mkdir(parents=True, exist_ok=True)

    def get(self, ep: Episode, decode: Any) -> np.ndarray:
        path = self.dir / f"episode_{ep.index:06d}.npy"
        if path.is_file():
            return np.load(path, mmap_mode="r")
        frames = decode()
        buf = io.BytesIO()
        np.save(buf, frames)
        atomic_write_bytes(path, buf.getvalue())
        return frames


class WindowStream(IterableDataset):
    """Yields {frames (T,3,H,W) uint8, action (A,) normalized, task (), episode, step} items.

    `image_size` (height, width) and `history` come from the model config (one place for them).
    """

    def __init__(self, ds: LeRobotDatasetInfo, episodes: list[Episode], cfg: LoaderConfig, train: bool,
                 image_size: tuple[int, int], history: int):
        super().__init__()
        if not episodes:
            raise InputError(f"{ds.root}: no episodes in the {'training' if train else 'validation'} split")
        self.ds, self.episodes, self.cfg, self.train = ds, episodes, cfg, train
        self.image_size, self.history = image_size, history
        self.epoch = 0
        self.cache = FrameCache(Path(cfg.cache_dir), ds, *image_size) if cfg.cache_dir else None

    def __len__(self) -> int:
        return sum(e.length for e in self.episodes)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def frames(self, ep: Episode) -> np.ndarray:
        decode = lambda: decode_episode(self.ds, ep, *self.image_size)  # noqa: E731
        return self.cache.get(ep, decode) if self.cache else decode()

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info else (0, 1)
        rng = np.random.default_rng([self.cfg.seed, self.epoch, wid])
        order = list(self.episodes)
        if self.train:
            perm = np.random.default_rng([self.cfg.seed, self.epoch]).permutation(len(order))
            order = [order[i] for i in perm]
        buffer: list[tuple[np.ndarray, Episode, int]] = []
        for ep in order[wid::nw]:
            frames = self.frames(ep)
            for step in range(ep.length):
                buffer.append((frames, ep, step))
                if not self.train:
                    yield self._item(*buffer.pop(), rng)
                elif len(buffer) >= self.cfg.shuffle_buffer:
                    j = int(rng.integers(len(buffer)))
                    buffer[j], buffer[-1] = buffer[-1], buffer[j]
                    yield self._item(*buffer.pop(), rng)
        while buffer:
            j = int(rng.integers(len(buffer)))
            buffer[j], buffer[-1] = buffer[-1], buffer[j]
            yield self._item(*buffer.pop(), rng)

    def _item(self, frames: np.ndarray, ep: Episode, step: int, rng: np.random.Generator) -> dict[str, Any]:
        window = torch.from_numpy(np.ascontiguousarray(frames[window_indices(step, self.history)]))
        window = window.permute(0, 3, 1, 2)  # (T, 3, H, W)
        if self.train and self.cfg.augment:
            window = augment_window(window, rng, self.cfg)
        row = self.ds.rows(ep).start + step
        return {
            "frames": window.contiguous(),
            "action": torch.from_numpy(self.ds.stats.normalize(self.ds.actions[row])),
            "task": torch.tensor(self.ds.task_index[row]),
            "episode": torch.tensor(ep.index),
            "step": torch.tensor(step),
        }


def augment_window(window: torch.Tensor, rng: np.random.Generator, cfg: LoaderConfig) -> torch.Tensor:
    """One random crop and one photometric jitter for the whole window (uint8 in, uint8 out)."""
    from torchvision.transforms.v2 import functional as F

    _, _, h, w = window.shape
    ch, cw = max(1, round(h * cfg.crop_fraction)), max(1, round(w * cfg.crop_fraction))
    y0, x0 = int(rng.integers(h - ch + 1)), int(rng.integers(w - cw + 1))
    x = window[:, :, y0:y0 + ch, x0:x0 + cw].float().div_(255.0)
    x = torch.nn.functional.interpolate(x, size=(h, w), mode="bilinear", align_corners=False)
    u = rng.uniform(-1.0, 1.0, size=4)
    x = F.adjust_brightness(x, 1.0 + cfg.brightness * u[0])
    x = F.adjust_contrast(x, 1.0 + cfg.contrast * u[1])
    x = F.adjust_saturation(x, 1.0 + cfg.saturation * u[2])
    if cfg.hue > 0:
        x = F.adjust_hue(x, cfg.hue * u[3])
    return x.clamp_(0.0, 1.0).mul_(255.0).round_().to(torch.uint8)


def make_loader(stream: WindowStream, batch_size: int, num_workers: int, pin_memory: bool = False) -> DataLoader:
    """A DataLoader over the stream; each worker decodes its own episodes (never the parent).

    Training drops each worker's last partial batch (a batch of one or two samples gives Adam a
    noisy step); which samples fall out changes with the epoch's shuffle. Validation keeps all.

    Its own generator keeps the loader from drawing on torch's global RNG (which dropout uses), so
    when an iterator starts does not change training and a resumed run matches an uninterrupted one.
    """
    return DataLoader(stream, batch_size=batch_size, num_workers=num_workers, pin_memory=pin_memory,
                      drop_last=stream.train, multiprocessing_context="fork" if num_workers else None,
                      generator=torch.Generator().manual_seed(stream.cfg.seed))
