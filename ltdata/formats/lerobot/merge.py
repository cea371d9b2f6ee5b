"""`ltdata merge`: LeRobot v3.0 datasets with the same features and fps, concatenated."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ...errors import InputError, LtdataError
from ...ids import check_id
from .layout import (
    DATA_PATH,
    EPISODES_PATH,
    INFO_PATH,
    VIDEO_PATH,
    DatasetSpec,
    FilePosition,
    split_indices,
    split_ranges_text,
)
from .reader import read_data, read_episodes, read_info, read_sidecar, read_tasks, spec_from_info
from .stats import aggregate_stats, vector_stats, write_stats
from .validate import validate
from .writer import write_info, write_sidecar, write_tasks


def merge(sources: list[Path], out_root: Path) -> dict[str, Any]:
    """Concatenate datasets with identical features and fps into `out_root` (a fresh folder).

    Every input is validated first (``validate``): a broken one is refused with its violations, never
    half-merged. Files are copied whole (episodes stay in their video files, so timestamps stay
    valid); only indices move: episode_index, index and task_index in data/, offsets and file
    positions in meta/episodes. Stats are recomputed; the ltdata sidecar is concatenated where every
    input has one. Splits are kept (each input's, shifted; a stock dataset's ``train: 0:N`` stays train),
    and so is the ``text_cleaning`` the inputs share. Phases: check the inputs, copy each one, write the meta files.
    """
    spec = _check_sources(sources)
    merged = _Merged(out_root, spec)
    for src in sources:
        merged.add(src)
    _write_merged_episodes(out_root, merged.rows)
    write_tasks(out_root, merged.tasks)
    splits = {k: split_ranges_text(v) for k, v in sorted(merged.splits.items(), key=lambda kv: kv[0] != "train")}
    cleanings = [read_info(p).get("text_cleaning") for p in sources]
    shared = {"text_cleaning": cleanings[0]} if cleanings[0] and cleanings.count(cleanings[0]) == len(sources) else {}
    write_info(out_root, spec, merged.episodes, merged.frames, len(merged.tasks), splits, shared)
    if len(merged.sides) == len(sources):
        write_sidecar(out_root, [], {"merged_from": [str(p) for p in sources], **shared,
                                     "splits": {k: sorted(v) for k, v in merged.splits.items()}},
                      pa.concat_tables(merged.sides, promote_options="default"))
    write_stats(out_root, aggregate_stats(out_root, spec))
    return {"episodes": merged.episodes, "frames": merged.frames, "tasks": len(merged.tasks)}


def _check_sources(sources: list[Path]) -> DatasetSpec:
    """Every input valid, with the first one's features and fps (whose video keys are safe folder names)."""
    for src in sources:
        problems = validate(src)
        if problems:
            more = f" (and {len(problems) - 1} more; see `ltdata validate {src}`)" if len(problems) > 1 else ""
            raise InputError(f"{src}: not a valid LeRobot v3.0 dataset, cannot merge it: {problems[0]}{more}")
    infos = [read_info(p) for p in sources]
    first = infos[0]
    for key, ft in first["features"].items():
        if ft["dtype"] == "video":  # video keys become folder names of the merged dataset
            try:
                check_id(key, "video feature")
            except LtdataError as exc:
                raise InputError(f"{sources[0]}: {exc}") from None
    for p, info in zip(sources[1:], infos[1:]):
        if info["features"] != first["features"] or info["fps"] != first["fps"]:
            diff = sorted(set(info["features"]) ^ set(first["features"])) or "dtype/shape/names or fps"
            raise InputError(f"{p}: features or fps differ from {sources[0]} ({diff}); cannot merge")
    return spec_from_info(first)


class _Merged:
    """The merged dataset so far: where its files end, its tasks, episode rows and sidecars."""

    def __init__(self, root: Path, spec: DatasetSpec):
        self.root, self.spec = root, spec
        self.keys = ["data", "meta/episodes"] + [f"videos/{k}" for k in spec.video_keys]
        self.pos = {k: FilePosition() for k in self.keys}
        self.tasks: dict[str, int] = {}
        self.episodes = self.frames = 0
        self.sides: list[pa.Table] = []
        self.rows: list[dict[str, Any]] = []
        self.splits: dict[str, list[int]] = {}  # split -> merged episode indices

    def add(self, src: Path) -> None:
        """Copy one input's files after what is there, its indices shifted."""
        eps = read_episodes(src).to_pylist()
        remap_task = {i: self.tasks.setdefault(t, len(self.tasks)) for i, t in sorted(read_tasks(src).items())}
        moved: dict[str, dict[tuple[int, int], tuple[int, int]]] = {k: {} for k in self.keys}
        for key in self.keys:
            for c, f in sorted({(r[f"{key}/chunk_index"], r[f"{key}/file_index"]) for r in eps}):
                self.pos[key].advance(self.spec.chunks_size)
                moved[key][(c, f)] = (self.pos[key].chunk, self.pos[key].file)
        for (c, f), (nc, nf) in moved["data"].items():
            table = pq.read_table(src / DATA_PATH.format(chunk_index=c, file_index=f))
            table = _shift_data(table, self.episodes, self.frames, remap_task)
            path = self.root / DATA_PATH.format(chunk_index=nc, file_index=nf)
            path.parent.mkdir(parents=True, exist_ok=True)
            _write_row_group_per_episode(table, path)
        for vkey in self.spec.video_keys:
            for (c, f), (nc, nf) in moved[f"videos/{vkey}"].items():
                dst = self.root / VIDEO_PATH.format(video_key=vkey, chunk_index=nc, file_index=nf)
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src / VIDEO_PATH.format(video_key=vkey, chunk_index=c, file_index=f), dst)
        for r in eps:
            r = dict(r)
            for key in self.keys:
                where = (r[f"{key}/chunk_index"], r[f"{key}/file_index"])
                r[f"{key}/chunk_index"], r[f"{key}/file_index"] = moved[key][where]
            r["episode_index"] += self.episodes
            r["dataset_from_index"] += self.frames
            r["dataset_to_index"] += self.frames
            self.rows.append(r)
        side = read_sidecar(src)
        if side is not None:
            shifted = pa.array(np.asarray(side.column("episode_index").to_numpy()) + self.episodes)
            self.sides.append(side.set_column(side.schema.get_field_index("episode_index"), "episode_index", shifted))
        self._add_splits(src, len(eps))
        self.episodes += len(eps)
        self.frames += sum(r["length"] for r in eps)

    def _add_splits(self, src: Path, n: int) -> None:
        """The input's splits, shifted after what is there; episodes no split names are train."""
        named: set[int] = set()
        for name, text in (read_info(src).get("splits") or {}).items():
            ids = [i for i in split_indices(text, f"{src / INFO_PATH}: splits.{name}") if 0 <= i < n]
            named.update(ids)
            self.splits.setdefault(name, []).extend(i + self.episodes for i in ids)
        rest = [i + self.episodes for i in range(n) if i not in named]
        if rest:
            self.splits.setdefault("train", []).extend(rest)


def _shift_data(table: pa.Table, eps: int, frames: int, remap_task: dict[int, int]) -> pa.Table:
    def put(t: pa.Table, name: str, values: np.ndarray) -> pa.Table:
        return t.set_column(t.schema.get_field_index(name), t.schema.field(name), pa.array(values, pa.int64()))

    table = put(table, "episode_index", table.column("episode_index").to_numpy() + eps)
    table = put(table, "index", table.column("index").to_numpy() + frames)
    lut = np.zeros(max(remap_task) + 1 if remap_task else 1, np.int64)
    for old, new in remap_task.items():
        lut[old] = new
    return put(table, "task_index", lut[table.column("task_index").to_numpy()])


def _write_merged_episodes(root: Path, rows: list[dict[str, Any]]) -> None:
    """Episode rows grouped by their meta/episodes file; index stats recomputed after the shift."""
    data = read_data(root)
    ep_col = data.column("episode_index").to_numpy()
    order = np.argsort(ep_col, kind="stable")
    bounds = np.searchsorted(ep_col[order], [r["episode_index"] for r in rows] + [np.inf])
    for i, r in enumerate(rows):
        sel = order[bounds[i]:bounds[i + 1]]
        for name in ("episode_index", "index", "task_index"):
            if f"stats/{name}/mean" in r:
                for stat, value in vector_stats(data.column(name).to_numpy()[sel].reshape(-1, 1)).items():
                    r[f"stats/{name}/{stat}"] = np.asarray(value).tolist()
    groups: dict[tuple[int, int], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["meta/episodes/chunk_index"], r["meta/episodes/file_index"]), []).append(r)
    schema = pa.Table.from_pylist(rows[:1]).schema
    for (c, f), group in sorted(groups.items()):
        path = root / EPISODES_PATH.format(chunk_index=c, file_index=f)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(group, schema=schema), path)


def _write_row_group_per_episode(table: pa.Table, path: Path) -> None:
    ep = table.column("episode_index").to_numpy()
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1], True])
    with pq.ParquetWriter(path, table.schema) as writer:
        for a, b in zip(starts[:-1], starts[1:]):
            writer.write_table(table.slice(a, b - a), row_group_size=b - a)
