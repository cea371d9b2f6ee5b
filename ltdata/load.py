"""`ltdata.load(path)`: one object for notebooks over an ltdata store or a LeRobot v3.0 dataset.

    >>> ds = ltdata.load("demo_out/store")     # or a published dataset folder
    >>> ds.kind, len(ds), ds.fps, ds.cameras
    >>> ep = ds[0]; ep.instruction, ep.length
    >>> ep.columns["observation.state"]        # (length, 2) numpy
    >>> ep.frames("rgb")[10]                   # decoded on access (HxWx3 uint8)
    >>> ds.to_pandas()                         # one row per step, vectors split into components
    >>> ds.torch()                             # a torch Dataset of steps (LeRobot-style dicts)

Episodes are the unit: for a store, one per labeled segment when segments exist, else one per
synced run; for a LeRobot dataset, its episodes. Frames are lazy: nothing is decoded until
indexed. Column names are LeRobot's in both cases (``schema`` maps them), so code written
against one works on the other. In a notebook, datasets and episodes show as a table with a
thumbnail strip; their plain reprs stay one line.
"""

from __future__ import annotations

import base64
import html
import io
import sys
import types
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from . import schema
from .errors import InputError, LtdataError
from .formats import lerobot as lerobot_fmt
from .frames import Resize, read_frames
from .store import Store

THUMBNAILS = 6  # frames in an episode's thumbnail strip
HTML_ROWS = 20  # episodes listed in a dataset's table


class LazyFrames(Sequence[np.ndarray]):
    """Frames decoded on access: ``frames[i]``, ``frames[a:b]`` (clamped like a list slice) or ``frames.all()``."""

    def __init__(self, n: int, fetch: Callable[[list[int]], np.ndarray], shape: tuple[int, int, int] | None = None):
        self._n, self._fetch, self.shape = n, fetch, shape

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return self.take(list(range(*i.indices(self._n))))
        if not -self._n <= i < self._n:
            raise IndexError(f"frame {i} of an episode with {self._n} frames")
        return self._fetch([i % self._n])[0]

    def take(self, ks: list[int]) -> np.ndarray:
        """Frames at the given indices, in the order asked ((0, H, W, 3) for none)."""
        if ks:
            return self._fetch(ks)
        return np.zeros((0, *(self.shape or (0, 0, 3))), np.uint8)

    def all(self) -> np.ndarray:
        return self.take(list(range(self._n)))

    def __repr__(self) -> str:
        size = "x".join(map(str, self.shape)) if self.shape else "?"
        return f"<LazyFrames {self._n} frames of {size} uint8, decoded on access>"


@dataclass
class Episode:
    """One episode: its instruction, numeric columns (LeRobot names) and lazy frames per camera."""

    index: int
    instruction: str
    length: int
    columns: dict[str, np.ndarray]
    info: dict[str, Any]
    _frames: dict[str, Callable[[], LazyFrames]]

    @property
    def cameras(self) -> list[str]:
        return list(self._frames)

    def frames(self, camera: str | None = None) -> LazyFrames:
        if not self._frames:
            raise LtdataError(f"episode {self.index} has no camera (no video or image feature)")
        camera = camera or self.cameras[0]
        if camera not in self._frames:
            raise LtdataError(f"no camera {camera!r}; this episode has {self.cameras}")
        return self._frames[camera]()

    def to_pandas(self):
        """The episode's steps as a DataFrame: frame_index, instruction and one column per vector component."""
        import pandas as pd

        cols: dict[str, Any] = {"episode_index": np.full(self.length, self.index),
                                "frame_index": np.arange(self.length),
                                "instruction": [self.instruction] * self.length}
        for key, values in self.columns.items():
            if values.ndim == 1:
                cols[key] = values
            else:
                for j in range(values.shape[1]):
                    cols[f"{key}[{j}]"] = values[:, j]
        return pd.DataFrame(cols)

    def __repr__(self) -> str:
        return f"<Episode {self.index}: {self.instruction!r:.60} {self.length} steps, cameras {self.cameras}>"

    def _repr_html_(self) -> str:
        rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{v.shape}</td><td>{v.dtype}</td></tr>"
                       for k, v in self.columns.items())
        strip = ""
        if self._frames and self.length:
            frames = self.frames()
            ks = sorted(set(np.linspace(0, self.length - 1, min(THUMBNAILS, self.length)).round().astype(int).tolist()))
            strip = "".join(_img_tag(f, 120) for f in frames.take(ks))
        return (f"<div><b>episode {self.index}</b>: {html.escape(self.instruction) or '<i>(no instruction)</i>'} "
                f"&middot; {self.length} steps &middot; cameras {html.escape(str(self.cameras))}"
                f"<div>{strip}</div><table><tr><th>column</th><th>shape</th><th>dtype</th></tr>{rows}</table></div>")


class Dataset(Sequence[Episode]):
    """What :func:`load` returns: ``kind`` ("store" | "lerobot"), ``fps``, ``cameras``,
    ``instructions`` and ``lengths`` (one per episode), and the episodes by index or iteration."""

    def __init__(self, kind: str, path: Path, fps: float, cameras: list[str], episodes: list[Callable[[], Episode]],
                 instructions: list[str], lengths: list[int]):
        self.kind, self.path, self.fps, self.cameras = kind, path, fps, cameras
        self._episodes = episodes
        self.instructions, self.lengths = instructions, lengths

    def __len__(self) -> int:
        return len(self._episodes)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self._episodes[k]() for k in range(*i.indices(len(self)))]
        return self._episodes[i]()

    def __iter__(self) -> Iterator[Episode]:
        return (make() for make in self._episodes)

    @property
    def n_steps(self) -> int:
        return sum(self.lengths)

    def to_pandas(self):
        """Every step of every episode as one DataFrame (see :meth:`Episode.to_pandas`)."""
        import pandas as pd

        return pd.concat([ep.to_pandas() for ep in self], ignore_index=True) if len(self) else pd.DataFrame()

    def torch(self, camera: str | None = None, *, images: bool = True):
        """A ``torch.utils.data.Dataset`` of steps (see :class:`ltdata.load_torch.StepDataset`)."""
        from .load_torch import StepDataset

        return StepDataset(self, camera=camera, images=images)

    def __repr__(self) -> str:
        return (f"<ltdata {self.kind} {self.path}: {len(self)} episodes, {self.n_steps} steps, "
                f"{len(set(self.instructions))} instructions, {self.fps:g} Hz, cameras {self.cameras}>")

    def _repr_html_(self) -> str:
        rows = []
        for i in range(min(len(self), HTML_ROWS)):
            thumb = ""
            if self.cameras and self.lengths[i] and i < THUMBNAILS:
                thumb = _img_tag(self[i].frames()[0], 80)
            rows.append(f"<tr><td>{i}</td><td>{thumb}</td><td>{html.escape(self.instructions[i])}</td>"
                        f"<td>{self.lengths[i]}</td></tr>")
        more = f"<p>... and {len(self) - HTML_ROWS} more episodes</p>" if len(self) > HTML_ROWS else ""
        return (f"<div><b>ltdata {self.kind}</b> {html.escape(str(self.path))}: {len(self)} episodes, "
                f"{self.n_steps} steps, {len(set(self.instructions))} instructions, {self.fps:g} Hz, "
                f"cameras {html.escape(str(self.cameras))}<table><tr><th>#</th><th>first frame</th>"
                f"<th>instruction</th><th>steps</th></tr>{''.join(rows)}</table>{more}</div>")


def _img_tag(rgb: np.ndarray, height: int) -> str:
    from PIL import Image

    img = Image.fromarray(rgb)
    img.thumbnail((height * 4, height))
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=80)
    return f'<img style="margin:1px" src="data:image/jpeg;base64,{base64.b64encode(buf.getvalue()).decode()}"/>'


def load(path: str | Path, *, image_size: tuple[int, int] | None = None) -> Dataset:
    """Open a store or a LeRobot v3.0 dataset (detected from its files).

    ``image_size=(width, height)`` resizes store frames (default: the pipeline's output size);
    LeRobot frames come as stored.
    """
    path = Path(path)
    if Store(path).exists():
        return _load_store(Store.open(path), image_size)
    if lerobot_fmt.is_lerobot_dataset(path):
        return _load_lerobot(path)
    raise InputError(f"{path}: neither an ltdata store (store.json) nor a LeRobot v3.0 dataset (meta/info.json)")


def _load_store(store: Store, image_size: tuple[int, int] | None) -> Dataset:
    info = store.info()
    out = info.pipeline.get("output", {})
    width, height = image_size or (out.get("image_width", 0), out.get("image_height", 0))
    resize = Resize(width, height)
    eps = {r["episode_id"]: r for r in store.episodes().to_pylist()}
    segments = store.segments()
    if segments is not None:
        items = [(s["episode_id"], s["run"], s["first_step"], s["last_step"], s["instruction"])
                 for s in segments.to_pylist()]
    else:
        items = [(r["episode_id"], r["run"], 0, r["n_steps"] - 1, "") for r in store.runs().to_pylist()]
    cameras = list(next(iter(eps.values()))["cameras"]) if eps else []

    def make(i: int) -> Callable[[], Episode]:
        eid, run, a, b, text = items[i]

        def build() -> Episode:
            steps = store.steps(eid).to_pandas()
            sel = steps[(steps["run"] == run) & (steps["step"] >= a) & (steps["step"] <= b)]
            cols = {f.lerobot: np.stack(sel[f.store].to_numpy()) for f in schema.VECTOR_FEATURES}
            for c in sel.columns:
                if c.startswith("extra."):
                    cols[schema.lerobot_extra_key(c[len("extra."):])] = sel[c].to_numpy()
            frames = {}
            for cam in eps[eid]["cameras"]:
                idx = sel[schema.frame_index_col(cam)].to_numpy()

                def lazy(idx=idx, cam=cam) -> LazyFrames:
                    src, table = store.frame_source(eid, cam), store.frames(eid, cam)
                    shape = (height, width, 3) if width and height else (src.height, src.width, 3)
                    return LazyFrames(len(idx), lambda ks: read_frames(src, table, idx[ks], resize), shape)

                frames[cam] = lazy
            where = {"episode_id": eid, "run": run, "first_step": a, "last_step": b}
            return Episode(i, text, len(sel), cols, where, frames)

        return build

    return Dataset("store", store.root, info.control_rate_hz, cameras, [make(i) for i in range(len(items))],
                   [it[4] for it in items], [it[3] - it[2] + 1 for it in items])


def _camera_name(key: str) -> str:
    prefix = schema.lerobot_image_key("")
    return key[len(prefix):] if key.startswith(prefix) else key


def _hwc(feature: dict[str, Any]) -> tuple[int, int, int] | None:
    """LeRobot image/video shape as (H, W, C), whichever order info.json names."""
    shape, names = feature.get("shape"), feature.get("names") or []
    if not shape or len(shape) != 3:
        return None
    if list(names[:1]) == ["channels"] or shape[0] == 3 and shape[2] != 3:
        return int(shape[1]), int(shape[2]), int(shape[0])
    return int(shape[0]), int(shape[1]), int(shape[2])


def _load_lerobot(root: Path) -> Dataset:
    reader = lerobot_fmt.DatasetReader(root)
    fps = reader.fps
    eps = reader.episodes().to_pylist()
    data = reader.data()
    order = np.argsort(data.column("index").to_numpy(), kind="stable")
    feats = reader.features
    image_keys = [k for k, v in feats.items() if v["dtype"] in ("video", "image")]
    cameras = [_camera_name(k) for k in image_keys]
    value_keys = [k for k, v in feats.items() if v["dtype"] not in ("video", "image", "string")]

    def make(row: dict[str, Any]) -> Callable[[], Episode]:
        def build() -> Episode:
            sel = order[row["dataset_from_index"]:row["dataset_to_index"]]
            part = data.take(pa.array(sel, pa.int64()))
            cols = {}
            for k in value_keys:
                col = part.column(k)
                nested = pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type)
                cols[k] = np.stack(col.to_numpy(zero_copy_only=False)) if nested else col.to_numpy()
            frames = {cam: _lerobot_frames(reader, row, key, feats[key], part) for cam, key in zip(cameras, image_keys)}
            return Episode(row["episode_index"], row["tasks"][0] if row["tasks"] else "", row["length"], cols,
                           {k: v for k, v in row.items() if not k.startswith("stats/")}, frames)

        return build

    return Dataset("lerobot", root, fps, cameras, [make(r) for r in eps],
                   [r["tasks"][0] if r["tasks"] else "" for r in eps], [int(r["length"]) for r in eps])


def _lerobot_frames(reader: lerobot_fmt.DatasetReader, row: dict[str, Any], key: str, feature: dict[str, Any],
                    part: pa.Table) -> Callable[[], LazyFrames]:
    """Frames of one camera of one episode: video features by timestamp, image features from their bytes."""
    shape = _hwc(feature)
    root, fps = reader.root, reader.fps
    if feature["dtype"] == "image":
        cells = part.column(key).to_pylist()
        return lambda: LazyFrames(row["length"], lambda ks: np.stack([_decode_image(root, cells[k], key) for k in ks]),
                                  shape)
    path = reader.video_file(key, row)
    t0 = row[f"videos/{key}/from_timestamp"]
    return lambda: LazyFrames(row["length"], lambda ks: np.stack(_frames_at(path, [t0 + k / fps for k in ks])), shape)


def _decode_image(root: Path, cell: Any, key: str) -> np.ndarray:
    """One `image` feature cell (the datasets Image struct: bytes, or a path relative to the dataset)."""
    from PIL import Image

    data = cell.get("bytes") if isinstance(cell, dict) else cell
    if data is None and isinstance(cell, dict) and cell.get("path"):
        data = (root / cell["path"]).read_bytes()
    if not data:
        raise InputError(f"{root}: {key}: an image cell has neither bytes nor a readable path")
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def _frames_at(path: Path, times: list[float]) -> list[np.ndarray]:
    """Frames at the given times in any order (decoded in time order, returned as asked)."""
    uniq = sorted(set(times))
    got = dict(zip(uniq, lerobot_fmt.iter_video_frames(path, uniq)))
    return [got[t] for t in times]


class _CallableModule(types.ModuleType):
    """Importing the submodule makes it the package's `load` attribute; calling it must still load."""

    def __call__(self, path: str | Path, **kw: Any) -> Dataset:
        return load(path, **kw)


sys.modules[__name__].__class__ = _CallableModule
