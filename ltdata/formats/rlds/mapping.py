"""An RLDS dataset read as store values (``ltdata ingest --from rlds``): the feature mapping of
``[rlds_import]`` checked against features.json before any work (``check_features``), and one
episode's validated arrays (``episode_arrays``; bad values are a RejectError naming the step)."""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ... import schema
from ...config import RldsImportConfig
from ...errors import InputError, RejectError
from ...schema import Reason, Stage
from .reader import feature_at
from .values import check_image, instruction_text, load_tfds

STAGE = Stage.INGEST_RLDS
# Keys of episode.json's "rlds" record holding the imported per-step reward and is_terminal.
IMPORTED_REWARD, IMPORTED_TERMINAL = "reward", "is_terminal_steps"


@dataclass(frozen=True)
class Layout:
    """The validated mapping of one dataset's features onto the store."""

    image: str
    height: int | None
    width: int | None
    encoding: str
    effector: str
    target: str
    action: str
    instruction: str
    instruction_bytes: bool  # int32 UTF-8 bytes (Language-Table) vs a string feature (Open-X)
    episode_id: str | None  # flattened top-level path, None: <split>-<index>


def _paths(feature: Any, prefix: str = "") -> list[str]:
    tfds = load_tfds()
    if isinstance(feature, tfds.features.Dataset):
        feature = feature.feature
    if isinstance(feature, tfds.features.FeaturesDict):
        return [p for k in sorted(feature.keys()) for p in _paths(feature[k], f"{prefix}{k}/")]
    return [prefix[:-1]]


def _missing(ds_dir: Path, what: str, key: str, features: Any) -> InputError:
    have = _paths(feature_at(features, schema.RLDS_STEPS)) if feature_at(features, schema.RLDS_STEPS) else []
    return InputError(f"{ds_dir / 'features.json'}: no step feature {key!r} ([rlds_import].{what} in the pipeline); "
                       f"the steps hold: {', '.join(have) or 'nothing'}")


def _vector(ds_dir: Path, features: Any, what: str, key: str, dims: list[int]) -> str:
    tfds = load_tfds()
    f = feature_at(features, f"{schema.RLDS_STEPS}/{key}")
    if f is None:
        raise _missing(ds_dir, what, key, features)
    shape = getattr(f, "shape", None)
    numeric = isinstance(f, tfds.features.Tensor) and np.issubdtype(f.np_dtype, np.number)
    if not numeric or shape is None or len(shape) != 1:
        raise InputError(f"{ds_dir / 'features.json'}: step feature {key!r} is {f!r}; expected a 1-D numeric tensor")
    if len(dims) != 2 or shape[0] is None or max(dims) >= shape[0] or min(dims) < 0:
        raise InputError(f"{ds_dir / 'features.json'}: step feature {key!r} has shape {shape}; "
                         f"[rlds_import].{what}_dims {dims} must pick 2 of its components")
    return key


def check_features(ds_dir: Path, builder: Any, cfg: RldsImportConfig) -> Layout:
    """Fail early, naming features.json and the key, when the dataset does not hold what the mapping says."""
    tfds = load_tfds()
    features = builder.info.features
    steps = feature_at(features, schema.RLDS_STEPS)
    if not isinstance(steps, tfds.features.Dataset):
        raise InputError(f"{ds_dir / 'features.json'}: no {schema.RLDS_STEPS!r} sequence; not an RLDS dataset")
    img = feature_at(features, f"{schema.RLDS_STEPS}/{cfg.image}")
    if img is None:
        raise _missing(ds_dir, "image", cfg.image, features)
    if not isinstance(img, tfds.features.Image) or img.shape[-1] != 3:
        raise InputError(f"{ds_dir / 'features.json'}: step feature {cfg.image!r} is {img!r}; "
                         "expected a 3-channel Image")
    effector = _vector(ds_dir, features, "effector", cfg.effector, cfg.effector_dims)
    target = effector
    if cfg.effector_target:
        target = _vector(ds_dir, features, "effector", cfg.effector_target, cfg.effector_dims)
    action = _vector(ds_dir, features, "action", cfg.action, cfg.action_dims)
    instr = feature_at(features, f"{schema.RLDS_STEPS}/{cfg.instruction}")
    if instr is None:
        raise _missing(ds_dir, "instruction", cfg.instruction, features)
    if isinstance(instr, tfds.features.Text):
        as_bytes = False
    elif (isinstance(instr, tfds.features.Tensor) and len(instr.shape) == 1
          and np.issubdtype(instr.np_dtype, np.integer)):
        as_bytes = True
    else:
        raise InputError(f"{ds_dir / 'features.json'}: step feature {cfg.instruction!r} is {instr!r}; "
                         "expected a string "
                          f"or int32[{schema.INSTRUCTION_LENGTH}] UTF-8 bytes")
    if cfg.episode_id:
        if feature_at(features, cfg.episode_id) is None:
            raise InputError(f"{ds_dir / 'features.json'}: no episode feature {cfg.episode_id!r} "
                             "([rlds_import].episode_id)")
        eid: str | None = cfg.episode_id
    else:
        eid = next((k for k in (schema.RLDS_EPISODE_ID, schema.RLDS_METADATA_EPISODE_ID)
                    if feature_at(features, k) is not None), None)
    h, w = img.shape[0], img.shape[1]
    return Layout(cfg.image, h, w, img.encoding_format or "", effector, target, action, cfg.instruction, as_bytes, eid)


@dataclass
class EpisodeArrays:
    episode_id: str
    images: list[bytes]
    effector: np.ndarray
    target: np.ndarray
    action: np.ndarray
    instructions: list[str]
    encoding: str
    width: int
    height: int
    extras: dict[str, Any] = field(default_factory=dict)  # reward / is_terminal (summary and per step): episode.json


def _image_format(data: bytes) -> str:

    from PIL import Image

    return (Image.open(io.BytesIO(data)).format or "").lower()


def episode_arrays(layout: Layout, cfg: RldsImportConfig, top: dict[str, Any], steps: dict[str, np.ndarray],
                   eid: str, where: str) -> EpisodeArrays:
    """Validated store values of one RLDS episode; RejectError names the split/index and step."""
    n = len(steps.get(layout.action, []))
    if n == 0:
        raise RejectError(STAGE, where, "", Reason.TOO_SHORT, "episode has no steps")
    images, width, height = _images(layout, steps, where)
    encoding = _image_format(images[0])
    effector = _step_vectors(steps, layout.effector, cfg.effector_dims, n, where)
    target = _step_vectors(steps, layout.target, cfg.effector_dims, n, where)
    action = _step_vectors(steps, layout.action, cfg.action_dims, n, where)
    instructions = _instructions(layout, steps[layout.instruction], n, where)
    extras = _step_extras(steps, n, where)
    return EpisodeArrays(eid, images, effector, target, action, instructions, encoding, width, height, extras)


def _images(layout: Layout, steps: dict[str, np.ndarray], where: str) -> tuple[list[bytes], int, int]:
    """Every step's encoded image, checked to decode at one size (the mapping's, else the first image's)."""
    images = [bytes(b) for b in steps[layout.image]]
    try:
        from PIL import Image

        width, height = Image.open(io.BytesIO(images[0])).size
    except Exception as exc:  # PIL raises many types for bad bytes
        raise RejectError(STAGE, where, "step 0", Reason.DECODE_ERROR,
                          f"{layout.image}: not a decodable image: {exc}") from None
    if layout.height is not None and layout.width is not None:
        height, width = layout.height, layout.width
    for i, data in enumerate(images):
        try:
            check_image(data, height, width, where)
        except RejectError as exc:
            raise RejectError(STAGE, where, f"step {i}", exc.reject.reason,
                              f"{layout.image}: {exc.reject.message}") from None
    return images, width, height


def _step_vectors(steps: dict[str, np.ndarray], key: str, dims: list[int], n: int, where: str) -> np.ndarray:
    """Feature `key`'s `dims` of every step as (n, len(dims)) float64, all finite."""
    v = np.asarray(steps[key], np.float64)
    if v.ndim != 2 or v.shape[0] != n:
        raise RejectError(STAGE, where, "", Reason.BAD_FEATURE, f"{key}: shape {v.shape}, expected ({n}, d)")
    v = v[:, dims]
    bad = np.flatnonzero(~np.all(np.isfinite(v), axis=1))
    if bad.size:
        raise RejectError(STAGE, where, f"step {int(bad[0])}", Reason.NON_FINITE, f"{key} is NaN/inf")
    return v


def _instructions(layout: Layout, raw: Any, n: int, where: str) -> list[str]:
    """Every step's instruction as text (int32 UTF-8 bytes or a string feature)."""
    instructions = []
    for i in range(n):
        if layout.instruction_bytes:
            instructions.append(instruction_text(raw[i], f"{where} step {i}"))
            continue
        value = raw[i]
        try:
            instructions.append(value.decode("utf-8") if isinstance(value, bytes) else str(value))
        except UnicodeDecodeError as exc:
            raise RejectError(STAGE, where, f"step {i}", Reason.BAD_FEATURE,
                              f"{layout.instruction}: not UTF-8: {exc}") from None
    return instructions


def _step_extras(steps: dict[str, np.ndarray], n: int, where: str) -> dict[str, Any]:
    """Reward and is_terminal, summarised and per step, so a publish back to RLDS keeps them (imported_flags)."""
    extras: dict[str, Any] = {}
    if schema.RLDS_REWARD in steps:
        reward = np.asarray(steps[schema.RLDS_REWARD], np.float64).reshape(-1)
        if reward.shape != (n,):
            raise RejectError(STAGE, where, "", Reason.BAD_FEATURE,
                              f"{schema.RLDS_REWARD}: {reward.shape[0]} values for {n} steps")
        if not np.all(np.isfinite(reward)):
            bad = int(np.flatnonzero(~np.isfinite(reward))[0])
            raise RejectError(STAGE, where, f"step {bad}", Reason.NON_FINITE, f"{schema.RLDS_REWARD} is NaN/inf")
        extras["reward_sum"] = float(np.sum(reward))
        extras[IMPORTED_REWARD] = reward.astype(np.float32).tolist()
    if schema.RLDS_IS_TERMINAL in steps:
        terminal = np.asarray(steps[schema.RLDS_IS_TERMINAL]).astype(bool).reshape(-1)
        if terminal.shape != (n,):
            raise RejectError(STAGE, where, "", Reason.BAD_FEATURE,
                              f"{schema.RLDS_IS_TERMINAL}: {terminal.shape[0]} values for {n} steps")
        extras["is_terminal"] = bool(terminal[-1])
        extras[IMPORTED_TERMINAL] = terminal.tolist()
    return extras
