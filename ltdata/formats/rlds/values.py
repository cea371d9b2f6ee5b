"""RLDS step values: JPEG frames, Language-Table instruction bytes, the step flags; and the lazy
TensorFlow Datasets import (``ltdata`` imports without TensorFlow)."""

from __future__ import annotations

import io

import numpy as np

from ... import schema
from ...config import RldsConfig
from ...errors import RejectError
from ...extras import require_extra
from ...schema import INSTRUCTION_LENGTH, Reason, Stage

STAGE = Stage.PUBLISH_RLDS


JPEG_QUALITY = RldsConfig.jpeg_quality  # the default; a pipeline sets it with [rlds] jpeg_quality
IMAGE_COLUMN = "image"  # column of the image records files an RLDS import writes


def load_tfds():
    return require_extra("tensorflow_datasets", "rlds", "RLDS datasets")  # TensorFlow logs quiet unless asked


def encode_jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def check_image(data: bytes, height: int, width: int, where: str) -> None:
    """Encoded image bytes must be a decodable RGB image of the declared size (TFDS does not check)."""
    from PIL import Image

    try:
        img = Image.open(io.BytesIO(data))
        size, mode = img.size, img.mode
    except Exception as exc:  # PIL raises many types for bad bytes
        raise RejectError(STAGE, where, "", Reason.DECODE_ERROR, f"not a decodable image: {exc}") from None
    if size != (width, height) or mode not in ("RGB", "YCbCr"):
        raise RejectError(STAGE, where, "", Reason.BAD_FEATURE,
                          f"encoded image is {size[0]}x{size[1]} {mode}; the features declare {width}x{height} RGB")


def instruction_array(text: str, where: str = "") -> np.ndarray:
    """Language-Table convention: UTF-8 bytes, zero padded to int32[INSTRUCTION_LENGTH]."""
    raw = text.encode("utf-8")
    if len(raw) > INSTRUCTION_LENGTH:
        raise RejectError(STAGE, where, "", Reason.BAD_FEATURE,
                          f"instruction is {len(raw)} UTF-8 bytes; "
                          f"{schema.RLDS_INSTRUCTION} holds {INSTRUCTION_LENGTH}")
    out = np.zeros(INSTRUCTION_LENGTH, np.int32)
    out[: len(raw)] = np.frombuffer(raw, np.uint8)
    return out


def instruction_text(values: np.ndarray, where: str) -> str:
    """Inverse of :func:`instruction_array`; clear errors for values that are not zero-padded UTF-8."""
    v = np.asarray(values).astype(np.int64).ravel()
    if np.any((v < 0) | (v > 255)):
        raise RejectError(STAGE, where, "", Reason.BAD_FEATURE, "instruction values outside 0..255 (not bytes)")
    nz = np.flatnonzero(v)
    end = int(nz[-1]) + 1 if nz.size else 0
    if np.any(v[:end] == 0):
        raise RejectError(STAGE, where, "", Reason.BAD_FEATURE,
                          "instruction bytes have a zero before the end (not zero padded)")
    try:
        return bytes(v[:end].astype(np.uint8)).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RejectError(STAGE, where, "", Reason.BAD_FEATURE, f"instruction bytes are not UTF-8: {exc}") from None


def step_flags(n: int, completed: bool, reward: np.ndarray | None = None,
               is_terminal: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """RLDS step conventions (docs/rlds.md): step i holds observation i and the action taken from it;
    is_first on step 0, is_last on step n-1; discount 1 throughout. ``reward``/``is_terminal`` given
    (an imported episode): kept as they are. Otherwise no step is terminal (a hindsight segment is cut
    from continuous play: its last action is real and a next observation exists; readers that drop
    terminal steps would lose it) and a ``completed`` behaviour (a labeled segment) earns reward 1 on
    its last step, 0 elsewhere."""
    last = np.arange(n) == n - 1
    return {
        schema.RLDS_IS_FIRST: np.arange(n) == 0,
        schema.RLDS_IS_LAST: last,
        schema.RLDS_IS_TERMINAL: np.zeros(n, bool) if is_terminal is None else np.asarray(is_terminal, bool),
        schema.RLDS_REWARD: (last & completed).astype(np.float32) if reward is None else np.asarray(reward, np.float32),
        schema.RLDS_DISCOUNT: np.ones(n, np.float32),
    }
