"""Policy checkpoints (safetensors weights + JSON metadata) and `load_policy`, the evaluator's entry point.

A checkpoint directory holds:
  model.safetensors  the LAVA weights ("model.*") and a learned text encoder's ("text.*")
  policy.json        model config, text-encoder spec, text cleaning, action stats, control rate,
                     image size, camera, step, and the fingerprint of the training setup
  train_state.pt     optimizer, counters and RNG state, only for `ltdata train --resume`
Everything a running policy needs is in the first two files; frozen text towers stay where they
are (a CLIP directory or the MiniLM package) and are named by the spec.

Nothing read from a checkpoint can run code: weights are safetensors, metadata JSON, and
train_state.pt holds only tensors and plain containers (the optimizer's state dict, counters, RNG
states as uint8 tensors), so it is read with ``torch.load(weights_only=True)``, and only after
policy.json's fingerprint matched the run that resumes. A pickle that names any other object is
refused by torch's restricted unpickler before anything in it is called.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import parse_dataclass
from ..errors import InputError, LtdataError
from ..extras import torch
from ..files import atomic_write_json, new_tmp_dir, replace_dir
from ..schema import SIM_RGB
from .lava import Lava, LavaConfig
from .loader import ActionStats, resize_frames
from .text_encoders import TextEncoder, TextEncoderSpec, build_text_encoder, clean_instruction

FORMAT = "ltdata-policy"
VERSION = 1
ACTION_LIMIT = 0.1  # the simulator's and robot's action box, per axis
WEIGHTS, META, TRAIN_STATE = "model.safetensors", "policy.json", "train_state.pt"


@dataclass
class PolicyMeta:
    """What policy.json records about a trained policy."""

    model: LavaConfig
    text_encoder: TextEncoderSpec
    text_dim: int
    text_cleaning: dict[str, Any]  # ltdata.labels.text.cleaning_spec
    action_stats: dict[str, list[float]]
    control_rate_hz: float
    camera: str
    step: int
    fingerprint: str
    # (height, width) of the dataset's camera frames, which the loader resized to the model's input:
    # the frames a running policy asks for (None: a checkpoint from before it was recorded)
    frame_size: tuple[int, int] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT, "version": VERSION, "model": self.model.to_dict(),
            "text_encoder": self.text_encoder.to_dict(), "text_dim": self.text_dim,
            "text_cleaning": self.text_cleaning, "action_stats": self.action_stats,
            "control_rate_hz": self.control_rate_hz, "image_size": [self.model.image_height, self.model.image_width],
            "camera": self.camera, "step": self.step, "fingerprint": self.fingerprint,
            "frame_size": None if self.frame_size is None else list(self.frame_size),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str) -> PolicyMeta:
        if d.get("format") != FORMAT or d.get("version") != VERSION:
            raise LtdataError(f"{where}: not an {FORMAT} v{VERSION} checkpoint")
        return cls(
            model=parse_dataclass(LavaConfig, d["model"], f"{where}: model"),
            text_encoder=parse_dataclass(TextEncoderSpec, d["text_encoder"], f"{where}: text_encoder"),
            text_dim=int(d["text_dim"]),
            text_cleaning=dict(d["text_cleaning"]),
            action_stats=d["action_stats"], control_rate_hz=float(d["control_rate_hz"]), camera=str(d["camera"]),
            step=int(d["step"]), fingerprint=str(d["fingerprint"]),
            frame_size=_frame_size(d.get("frame_size"), where),
        )


def _frame_size(value: Any, where: str) -> tuple[int, int] | None:
    if value is None:
        return None
    if not (isinstance(value, list) and len(value) == 2 and all(isinstance(v, int) and v >= 8 for v in value)):
        raise LtdataError(f"{where}: frame_size must be [height, width] (whole numbers >= 8), not {value!r}")
    return (value[0], value[1])


def save_checkpoint(path: Path, meta: PolicyMeta, model: Lava, text: TextEncoder,
                    train_state: dict[str, Any] | None = None) -> Path:
    """Write a checkpoint directory atomically (a reader never sees half of one)."""
    from safetensors.torch import save_file

    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    if text.trainable:
        tensors.update({f"text.{k}": v.detach().cpu().contiguous() for k, v in text.state_dict().items()})
    tmp = new_tmp_dir(path.parent, path.name)
    save_file(tensors, str(tmp / WEIGHTS))
    atomic_write_json(tmp / META, meta.to_dict())
    if train_state is not None:
        torch.save(train_state, tmp / TRAIN_STATE)
    replace_dir(tmp, path)
    return path


def read_meta(path: Path) -> PolicyMeta:
    import json

    file = path / META
    if not file.is_file():
        raise LtdataError(f"{path}: not a policy checkpoint (no {META}); pass a checkpoint directory "
                          "such as RUN/checkpoints/last")
    return PolicyMeta.from_dict(json.loads(file.read_text()), str(file))


def load_weights(path: Path, model: Lava, text: TextEncoder) -> None:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    file = path / WEIGHTS
    if not file.is_file():
        raise LtdataError(f"{path}: checkpoint has no {WEIGHTS}")
    try:
        tensors = load_file(str(file))
        model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
        if text.trainable:
            text.load_state_dict({k[5:]: v for k, v in tensors.items() if k.startswith("text.")})
    except (SafetensorError, RuntimeError) as exc:  # a damaged file, or weights of another model shape
        raise InputError(f"{file}: cannot load the weights: {str(exc).splitlines()[0]}") from None


TRAIN_STATE_KEYS = {"optimizer": dict, "step": int, "epoch": int, "batch_in_epoch": int, "torch_rng": torch.Tensor,
                    "fingerprint": str}


def load_train_state(path: Path, fingerprint: str) -> dict[str, Any]:
    """The resume state of the checkpoint at `path`, for a run whose setup has `fingerprint`.

    policy.json's fingerprint is compared first; train_state.pt is then read with the restricted
    unpickler (weights_only=True), and its shape checked, so a crafted file is refused, never run."""
    meta = read_meta(path)
    if meta.fingerprint != fingerprint:
        raise LtdataError(f"{path}: trained with another config or dataset; resume needs the same model, "
                          "data and optimizer settings (--steps and logging may change)")
    file = path / TRAIN_STATE
    if not file.is_file():
        raise LtdataError(f"{path}: no {TRAIN_STATE}; this checkpoint cannot resume training")
    try:
        state = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises UnpicklingError, RuntimeError, EOFError ... for bad files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{file}: refused: not a plain tensor state file ({first:.200})") from None
    if not isinstance(state, dict):
        raise InputError(f"{file}: refused: holds a {type(state).__name__}, not the resume state")
    bad = [k for k, kind in TRAIN_STATE_KEYS.items() if not isinstance(state.get(k), kind)]
    if bad:
        raise InputError(f"{file}: refused: missing or mistyped field(s) {', '.join(bad)}")
    if state["fingerprint"] != fingerprint or state["step"] != meta.step:
        raise InputError(f"{file}: does not belong to the checkpoint beside it (fingerprint or step differ)")
    return state


class LavaPolicy:
    """A trained LAVA checkpoint behind the `Policy` protocol (ltdata/policy/protocol.py).

    Keeps its own history of the last `history` frames' visual tokens (the first frame repeated
    at episode start), so each `act` encodes one new frame; an instruction switch re-runs only
    the language path, and the next `act` already follows it.
    """

    observation_keys = (SIM_RGB,)

    def __init__(self, path: str | Path, device: str = "cpu"):
        self.path = Path(path)
        self.meta = read_meta(self.path)
        self.device = torch.device(device)
        self.text = build_text_encoder(self.meta.text_encoder)
        if self.text.dim != self.meta.text_dim:
            raise LtdataError(f"{self.path}: text encoder {self.meta.text_encoder.kind} gives {self.text.dim}-d "
                              f"embeddings but the policy was trained on {self.meta.text_dim}-d")
        self.model = Lava(self.meta.model, self.text.dim)
        load_weights(self.path, self.model, self.text)
        self.model.to(self.device).eval()
        self.text.to(self.device).eval()
        self.stats = ActionStats.from_dict(self.meta.action_stats)
        self.control_rate_hz = self.meta.control_rate_hz
        self.input_size = (self.meta.model.image_height, self.meta.model.image_width)
        # The camera's frames as the dataset held them: `model_input` brings them to input_size exactly as
        # the loader brought the training frames (an evaluator rendering at input_size would hand it other
        # pixels: a 64x36 render is not a downscaled 320x180 one)
        self.image_size = self.meta.frame_size or self.input_size
        self._tokens: deque[torch.Tensor] = deque(maxlen=self.meta.model.history)
        self._lang: torch.Tensor | None = None
        self._lang_cache: dict[str, torch.Tensor] = {}
        self.instruction = ""

    def reset(self, instruction: str) -> None:
        self._tokens.clear()
        self.set_instruction(instruction)

    def set_instruction(self, text: str) -> None:
        cleaned = clean_instruction(text, self.meta.text_cleaning)
        if cleaned not in self._lang_cache:
            with torch.inference_mode():
                self._lang_cache[cleaned] = self.text.encode([cleaned]).to(self.device)
        self._lang = self._lang_cache[cleaned]
        self.instruction = cleaned

    def model_input(self, rgb: np.ndarray) -> torch.Tensor:
        """The (3, h, w) uint8 frame the model reads for camera frame `rgb` (HxWx3)."""
        return model_input(rgb, self.input_size)

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        if self._lang is None:
            raise LtdataError("LavaPolicy.act before reset(instruction)")
        rgb = observation.get(SIM_RGB)
        if rgb is None or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise LtdataError(f"LavaPolicy.act: observation needs {SIM_RGB!r} as an HxWx3 uint8 image")
        with torch.inference_mode():
            tokens = self.model.encode_frames(self.model_input(rgb).to(self.device)[None])[0]
            if not self._tokens:
                self._tokens.extend([tokens] * self._tokens.maxlen)  # type: ignore[operator]
            else:
                self._tokens.append(tokens)
            pred = self.model.forward_tokens(torch.stack(list(self._tokens))[None], self._lang)[0]
        action = self.stats.denormalize(pred.float().cpu().numpy())
        return np.clip(action, -ACTION_LIMIT, ACTION_LIMIT).astype(np.float32)


def model_input(rgb: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    """An HxWx3 camera frame (uint8, or floats in [0, 1]) -> the (3, h, w) uint8 frame the model reads,
    resized as the training loader resizes (`loader.resize_frames`)."""
    frame = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None]
    if frame.dtype != torch.uint8:
        frame = frame.float().mul(255.0).round_().clamp_(0, 255).to(torch.uint8)
    return resize_frames(frame, size)[0]


def load_policy(path: str | Path, device: str = "cpu") -> LavaPolicy:
    """The checkpoint at `path` as a `Policy` (what `ltdata eval` and the real-time runner call)."""
    return LavaPolicy(path, device)
