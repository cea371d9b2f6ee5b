"""One RLDS episode in memory -> one serialized TFDS example (runs in the writer's workers)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ... import schema
from ...errors import RejectError
from ...schema import Reason
from .spec import EPISODE_METADATA, RldsSpec, built_features, set_path
from .values import STAGE, check_image, encode_jpeg, instruction_array, step_flags


@dataclass
class RldsEpisode:
    """One output episode in memory: per-camera frames (RGB arrays or JPEG bytes), store-named vectors."""

    split: str
    images: dict[str, Any]  # camera -> (n, H, W, 3) uint8 or a list of n encoded JPEGs
    vectors: dict[str, np.ndarray]  # store column -> (n, 2)
    instructions: list[str]  # per step
    completed: bool  # a labeled behaviour: reward 1 on its last step (values.step_flags)
    metadata: dict[str, Any] = field(default_factory=dict)  # EPISODE_METADATA values (missing: empty/0)
    reward: np.ndarray | None = None  # per step, as imported (None: by the rule of step_flags)
    is_terminal: np.ndarray | None = None  # per step, as imported

    @property
    def n_steps(self) -> int:
        return len(self.instructions)


class EpisodeEncoder:
    """Episode -> serialized TFDS example. Picklable (only the spec travels)."""

    def __init__(self, spec: RldsSpec):
        self.spec = spec

    def encode(self, ep: RldsEpisode, where: str = "") -> bytes:
        spec, n = self.spec, ep.n_steps
        if n == 0:
            raise RejectError(STAGE, where, "", Reason.TOO_SHORT, "episode has no steps")
        images: dict[str, list[bytes]] = {}
        for cam, key in spec.image_keys().items():
            frames = ep.images[cam]
            if len(frames) != n:
                raise RejectError(STAGE, where, cam, Reason.FRAME_COUNT_MISMATCH, f"{len(frames)} frames for {n} steps")
            if isinstance(frames, np.ndarray):
                if frames.shape[1:] != (spec.height, spec.width, 3) or frames.dtype != np.uint8:
                    raise RejectError(STAGE, where, cam, Reason.BAD_FEATURE,
                                      f"frames are {frames.shape[1:]} {frames.dtype}; "
                                      f"expected ({spec.height}, {spec.width}, 3) uint8")
                images[key] = [encode_jpeg(f, spec.jpeg_quality) for f in frames]
            else:
                for i, data in enumerate(frames):
                    check_image(data, spec.height, spec.width, f"{where} {cam} step {i}")
                images[key] = list(frames)
        vecs = {}
        for f in schema.VECTOR_FEATURES:
            v = np.asarray(ep.vectors[f.store], np.float32)
            if v.shape != (n, *f.shape) or not np.all(np.isfinite(v)):
                raise RejectError(STAGE, where, f.store, Reason.BAD_FEATURE, f"shape {v.shape} or non-finite values")
            vecs[f.rlds] = v
        codes = {t: instruction_array(t, where) for t in set(ep.instructions)}
        for name, given in ((schema.RLDS_REWARD, ep.reward), (schema.RLDS_IS_TERMINAL, ep.is_terminal)):
            if given is not None and np.shape(given) != (n,):
                raise RejectError(STAGE, where, name, Reason.BAD_FEATURE, f"{np.shape(given)} values for {n} steps")
        flags = step_flags(n, ep.completed, ep.reward, ep.is_terminal)
        steps = []
        for i in range(n):
            step: dict[str, Any] = {}
            for key, frames in images.items():
                set_path(step, key, frames[i])
            for key, v in vecs.items():
                set_path(step, key, v[i])
            set_path(step, schema.RLDS_INSTRUCTION, codes[ep.instructions[i]])
            step[schema.RLDS_LANGUAGE] = ep.instructions[i]
            for k, v in flags.items():
                step[k] = v[i]
            steps.append(step)
        defaults = {"text": "", "int": 0, "float": 0.0}
        meta = {k: ep.metadata.get(k, defaults[kind]) for k, kind in EPISODE_METADATA.items()}
        features, serializer = built_features(spec)
        example = features.encode_example({schema.RLDS_STEPS: steps, schema.RLDS_EPISODE_METADATA: meta,
                                           schema.RLDS_EPISODE_ID: meta["episode_id"]})
        # deterministic: protobuf map order otherwise varies between processes (shards must not depend on workers)
        return serializer.get_tf_example(example).SerializeToString(deterministic=True)
