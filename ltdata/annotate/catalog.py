"""What the app shows, read from a store or a LeRobot v3.0 dataset: episodes, steps, frames, sync decisions.

Both catalogs answer the same questions (``episodes``, ``episode``, ``steps``, ``sync``, ``jpeg``), so
one page serves both. Frame numbers are the player's: a store plays its primary camera's video
(every frame, the numbers labels use), a LeRobot dataset plays its first video feature (one frame
per step).
"""

from __future__ import annotations

import json
import queue
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .. import schema
from ..errors import InputError, LtdataError
from ..formats import lerobot as lerobot_fmt
from ..ids import check_id
from ..progress import ProgressEvent
from ..store import STORE_FILE, Store
from .video import PROXY_ABOVE_GOP, FrameReader, ProxyCache, RecordReader

OPEN_READERS = 8  # episodes whose decoder stays open


def _vectors(table: pa.Table, name: str) -> list[list[float]]:
    if name not in table.column_names:
        return []
    values = np.stack(table.column(name).to_numpy(zero_copy_only=False)) if table.num_rows else np.zeros((0, 2))
    return np.round(values.astype(np.float64), 6).tolist()


class _Readers:
    """Open frame readers, least recently used closed first."""

    def __init__(self) -> None:
        self._open: OrderedDict[Any, Any] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Any, make) -> Any:
        with self._lock:
            reader = self._open.get(key)
            if reader is None:
                reader = self._open[key] = make()
                while len(self._open) > OPEN_READERS:
                    self._open.popitem(last=False)[1].close()
            self._open.move_to_end(key)
            return reader

    def drop(self, key: Any) -> None:
        with self._lock:
            reader = self._open.pop(key, None)
        if reader is not None:
            reader.close()

    def close(self) -> None:
        with self._lock:
            for reader in self._open.values():
                reader.close()
            self._open.clear()


class StoreCatalog:
    """An ltdata store. With ``build_proxies`` (annotate), episodes whose video has long GOPs get a
    keyframe-dense proxy on a background thread when first opened; `view` only uses existing ones."""

    kind = "store"

    def __init__(self, store: Store, build_proxies: bool = False):
        self.store, self.build_proxies = store, build_proxies
        self.name = str(store.root)
        table = store.episodes()
        self._rows = {r["episode_id"]: r for r in table.select(
            ["episode_id", "primary_camera", "n_steps", "n_runs", "duration_s", "latency_s", "latency_method",
             "fingerprint", "raw_dir", "metadata"]).to_pylist()}
        self.proxies = ProxyCache(store.root)
        self._readers = _Readers()
        self._detail: OrderedDict[str, dict[str, Any]] = OrderedDict()
        self._building: dict[str, float] = {}  # episode -> progress while its proxy is made
        self._failed: dict[str, str] = {}
        self._proxy: dict[str, Path] = {}
        self._queue: queue.Queue[str] = queue.Queue()
        self._worker: threading.Thread | None = None

    def check(self, episode_id: str) -> dict[str, Any]:
        check_id(episode_id, "episode id")
        row = self._rows.get(episode_id)
        if row is None:
            raise InputError(f"{self.store.root}: no episode {episode_id!r}")
        return row

    # -- the list

    def episodes(self) -> list[dict[str, Any]]:
        counts: dict[str, int] = {}
        path = self.store.segments_path
        if path.exists():  # only the id column: a store may hold 300k segments
            ids = pq.ParquetFile(path).read(columns=["episode_id"]).column("episode_id")
            counts = {d["values"]: d["counts"] for d in pc.value_counts(ids).to_pylist()}
        out = []
        for eid, r in self._rows.items():
            meta = json.loads(r["metadata"] or "{}")
            out.append({"id": eid, "duration_s": round(r["duration_s"], 3), "n_steps": r["n_steps"],
                        "n_runs": r["n_runs"],
                        "instruction": "; ".join(meta.get("prompts") or []), "segments": counts.get(eid, 0)})
        return out

    # -- one episode

    def episode(self, episode_id: str) -> dict[str, Any]:
        """Player facts of the primary camera: frame count, each frame's video time, size, how it is served."""
        return {**self._player(episode_id), "video": self.video_status(episode_id)}

    def _player(self, episode_id: str) -> dict[str, Any]:
        row = self.check(episode_id)
        hit = self._detail.get(episode_id)
        if hit is None:
            cam = row["primary_camera"]
            frames = self.store.frames(episode_id, cam).select(["video_time_s"])
            times = frames.column("video_time_s").to_numpy(zero_copy_only=False).astype(np.float64)
            times = np.nan_to_num(times, nan=0.0)
            src = self.store.frame_source(episode_id, cam)
            fps = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else 30.0
            hit = {"id": episode_id, "camera": cam, "n_frames": int(len(times)), "fps": round(float(fps), 6),
                   "video_ms": np.rint(times * 1000).astype(np.int64).tolist(), "width": src.width,
                   "height": src.height,
                   "duration_s": round(row["duration_s"], 3), "n_steps": row["n_steps"]}
            self._detail[episode_id] = hit
            while len(self._detail) > OPEN_READERS:
                self._detail.popitem(last=False)
        return hit

    def steps(self, episode_id: str) -> dict[str, Any]:
        row = self.check(episode_id)
        cam = row["primary_camera"]
        steps = self.store.steps(episode_id)
        t = steps.column("time_ns").to_numpy()
        return {"t_s": np.round((t - (t[0] if t.size else 0)) / 1e9, 4).tolist(),
                "run": steps.column("run").to_pylist(), "step": steps.column("step").to_pylist(),
                "tick": steps.column("tick").to_pylist(),
                "frame": steps.column(schema.frame_index_col(cam)).to_pylist(),
                "state": _vectors(steps, schema.EFFECTOR.store),
                "target": _vectors(steps, schema.EFFECTOR_TARGET.store),
                "action": _vectors(steps, schema.ACTION.store),
                "offset_ms": np.round(steps.column(schema.offset_col(cam)).to_numpy() / 1e6, 3).tolist(),
                "names": {"state": list(schema.EFFECTOR.names), "action": list(schema.ACTION.names)}}

    def segments(self, episode_id: str) -> list[dict[str, Any]]:
        """The episode's joined segments, on the player's frame numbers (first and last step's frames)."""
        row = self.check(episode_id)
        segs = self.store.segments()
        if segs is None:
            return []
        mine = segs.filter(pc.equal(segs.column("episode_id"), episode_id)).to_pylist()
        if not mine:
            return []
        steps = self.store.steps(episode_id).select(["run", "step", schema.frame_index_col(row["primary_camera"])])
        cols = [steps.column(i).to_pylist() for i in range(3)]
        pos = {(r, s): i for i, (r, s) in enumerate(zip(cols[0], cols[1]))}  # row of the steps table = player position
        out = []
        for s in mine:
            a, b = pos.get((s["run"], s["first_step"]), 0), pos.get((s["run"], s["last_step"]), 0)
            out.append({"label_id": s["segment_id"], "annotator": s["annotator"] or "", "instruction": s["instruction"],
                        "start_pos": a, "end_pos": b, "start_frame": cols[2][a], "end_frame": cols[2][b],
                        "n_steps": s["n_steps"], "count": s["count"]})
        return out

    def sync(self, episode_id: str) -> dict[str, Any]:
        """Sync decisions of ingest for this episode: latency used and why, clock fit, frame choice margins,
        dropped ticks, and every reject whose file lies in the episode's raw folder."""
        row = self.check(episode_id)
        meta = self.store.episode_meta(episode_id)
        cam = row["primary_camera"]
        cmeta = meta["cameras"][cam]
        tol_ms = cmeta.get("frame_tolerance_ns", 0) / 1e6
        offsets = np.abs(self.store.steps(episode_id).column(schema.offset_col(cam)).to_numpy()) / 1e6
        margins = tol_ms - offsets
        raw = str(row["raw_dir"]).rstrip("/") + "/"
        rejects = [r.to_dict() for r in self.store.rejects() if r.file.startswith(raw) or r.file == raw[:-1]]
        dropped = [r for r in rejects if r["stage"] == schema.Stage.INGEST and r["record"].startswith("tick ")]
        return {"camera": cam, "latency": cmeta.get("latency", {}), "clock": cmeta.get("clock", {}),
                "frame_tolerance_ms": round(tol_ms, 3), "counts": meta.get("counts", {}),
                "margin_ms": {"min": round(float(margins.min()), 3) if margins.size else None,
                              "median": round(float(np.median(margins)), 3) if margins.size else None,
                              "p05": round(float(np.percentile(margins, 5)), 3) if margins.size else None},
                "dropped_ticks": dropped, "rejects": rejects,
                "qa_png": self.store.episode_files(episode_id).sync_qa.exists()}

    # -- frames

    def jpeg(self, episode_id: str, k: int) -> bytes:
        n = self._player(episode_id)["n_frames"]
        if not 0 <= k < n:
            raise InputError(f"episode {episode_id}: frame {k} is outside 0..{n - 1}")
        return self._reader(episode_id).jpeg(k)

    def _reader(self, episode_id: str):
        row = self.check(episode_id)
        cam = row["primary_camera"]
        proxy = self._proxy_path(episode_id)
        if proxy is not None:
            return self._readers.get((episode_id, "proxy"), lambda: FrameReader(proxy))
        reader = self._readers.get((episode_id, "source"), lambda: self._source_reader(episode_id, cam))
        if self.build_proxies and reader.gop > PROXY_ABOVE_GOP and episode_id not in self._failed:
            self.request_proxy(episode_id)
        return reader

    def _source_reader(self, episode_id: str, cam: str):
        src = self.store.frame_source(episode_id, cam)
        table = self.store.frames(episode_id, cam)
        if src.kind == "image_records":
            return RecordReader(src, np.asarray(table.column("record").to_pylist(), dtype=object))
        return FrameReader(src.path, table.column("pts").to_numpy(), src.stream)

    def _proxy_path(self, episode_id: str) -> Path | None:
        """The episode's valid proxy (found ones are remembered: the sidecar is read once)."""
        hit = self._proxy.get(episode_id)
        if hit is None:
            row = self._rows[episode_id]
            hit = self.proxies.path(episode_id, row["primary_camera"], row["fingerprint"],
                                    self._player(episode_id)["n_frames"])
            if hit is not None:
                self._proxy[episode_id] = hit
        return hit

    def video_status(self, episode_id: str) -> dict[str, Any]:
        if self._proxy_path(episode_id) is not None:
            return {"serving": "proxy"}
        return {"serving": "source", "building": self._building.get(episode_id), "failed": self._failed.get(episode_id)}

    def request_proxy(self, episode_id: str) -> None:
        if episode_id in self._building:
            return
        self._building[episode_id] = 0.0
        self._queue.put(episode_id)
        if self._worker is None:
            self._worker = threading.Thread(target=self._build_loop, name="annotate-proxy", daemon=True)
            self._worker.start()

    def _build_loop(self) -> None:
        while True:
            eid = self._queue.get()
            row = self._rows[eid]
            cam = row["primary_camera"]
            try:
                pts = self.store.frames(eid, cam).column("pts").to_numpy()
                def shown(event: ProgressEvent, eid: str = eid) -> None:
                    self._building[eid] = round(event.fraction or 0.0, 3)

                self.proxies.build(eid, cam, row["fingerprint"], self.store.frame_source(eid, cam), pts, progress=shown)
                self._readers.drop((eid, "source"))
            except (LtdataError, OSError) as exc:  # the source is served instead; the page says why
                self._failed[eid] = str(exc)
            finally:
                self._building.pop(eid, None)

    def close(self) -> None:
        self._readers.close()


class LeRobotCatalog:
    """A LeRobot v3.0 dataset, read-only: episodes with their task, steps, and frames of the first video."""

    kind = "lerobot"

    def __init__(self, root: Path):
        self.root = Path(root)
        self.name = str(self.root)
        self.info = lerobot_fmt.read_info(self.root)
        self.fps = float(self.info["fps"])
        self._eps = {str(r["episode_index"]): r for r in lerobot_fmt.read_episodes(self.root).to_pylist()}
        data = lerobot_fmt.read_data(self.root)
        self._data = data.take(pc.sort_indices(data, [("index", "ascending")]))
        feats = self.info["features"]
        self.video_key = next((k for k, v in feats.items() if v["dtype"] == "video"), None)
        self._readers = _Readers()

    def check(self, episode_id: str) -> dict[str, Any]:
        row = self._eps.get(episode_id)
        if row is None:
            raise InputError(f"{self.root}: no episode {episode_id!r}")
        return row

    def episodes(self) -> list[dict[str, Any]]:
        return [{"id": eid, "duration_s": round(r["length"] / self.fps, 3), "n_steps": r["length"], "n_runs": 1,
                 "instruction": "; ".join(r.get("tasks") or []), "segments": 0} for eid, r in self._eps.items()]

    def episode(self, episode_id: str) -> dict[str, Any]:
        row = self.check(episode_id)
        n = int(row["length"])
        shape = self.info["features"][self.video_key]["shape"] if self.video_key else [0, 0, 3]
        return {"id": episode_id, "camera": self.video_key, "n_frames": n if self.video_key else 0, "fps": self.fps,
                "video_ms": [round(k * 1000 / self.fps) for k in range(n)], "width": shape[1], "height": shape[0],
                "duration_s": round(n / self.fps, 3), "n_steps": n, "video": {"serving": "dataset"}}

    def _part(self, episode_id: str) -> pa.Table:
        row = self.check(episode_id)
        return self._data.slice(row["dataset_from_index"], row["dataset_to_index"] - row["dataset_from_index"])

    def steps(self, episode_id: str) -> dict[str, Any]:
        part = self._part(episode_id)
        t = part.column("timestamp").to_numpy()
        names = self.info["features"]
        return {"t_s": np.round(t - (t[0] if t.size else 0), 4).tolist(), "run": [0] * part.num_rows,
                "step": part.column("frame_index").to_pylist(), "tick": part.column("frame_index").to_pylist(),
                "frame": list(range(part.num_rows)),
                "state": _vectors(part, schema.EFFECTOR.lerobot),
                "target": _vectors(part, schema.EFFECTOR_TARGET.lerobot),
                "action": _vectors(part, schema.ACTION.lerobot), "offset_ms": [],
                "names": {k: list((names.get(f) or {}).get("names") or [])
                          for k, f in (("state", schema.EFFECTOR.lerobot), ("action", schema.ACTION.lerobot))}}

    def segments(self, episode_id: str) -> list[dict[str, Any]]:
        return []

    def sync(self, episode_id: str) -> None:
        return None

    def jpeg(self, episode_id: str, k: int) -> bytes:
        if self.video_key is None:
            raise InputError(f"{self.root}: the dataset has no video feature")
        row = self.check(episode_id)
        key = self.video_key
        path = self.root / lerobot_fmt.VIDEO_PATH.format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                                file_index=row[f"videos/{key}/file_index"])
        if not 0 <= k < row["length"]:
            raise InputError(f"episode {episode_id}: frame {k} is outside 0..{row['length'] - 1}")
        reader = self._readers.get(path, lambda: FrameReader(path))
        return reader.jpeg(_frame_at(reader, row[f"videos/{key}/from_timestamp"]) + k)

    def close(self) -> None:
        self._readers.close()


def _frame_at(reader: FrameReader, t: float) -> int:
    """The frame number of the file's frame at time `t` (s): nearest presentation time."""
    times = reader.pts * reader.time_base
    return int(np.clip(np.searchsorted(times, t - lerobot_fmt.TIMESTAMP_TOLERANCE_S), 0, len(times) - 1))


def open_catalog(path: Path, *, build_proxies: bool = False) -> StoreCatalog | LeRobotCatalog:
    """A store (its ``store.json``) or a LeRobot v3.0 dataset (``meta/info.json``) at `path`."""
    path = Path(path)
    if Store(path).exists():
        return StoreCatalog(Store.open(path), build_proxies=build_proxies)
    if lerobot_fmt.is_lerobot_dataset(path):
        return LeRobotCatalog(path)
    raise InputError(f"{path}: neither an ltdata store ({STORE_FILE}) nor a LeRobot v3.0 dataset (meta/info.json)")
