"""LAVA (Language Attends to Vision to Act), the Interactive Language policy, in PyTorch.

Per frame, a conv (or ResNet) pyramid becomes multi-scale visual tokens; one language token per
frame attends to them (cross-attention, residual on the language path only); a small temporal
transformer mixes the frames; a residual MLP predicts the next normalized 2-D action.

The image encoder and the token projections are per frame and independent of the language, so a
running policy encodes only its newest frame and keeps the others' tokens (`encode_frames` /
`forward_tokens`); an instruction change only re-runs the cheap fusion.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

import torch
from torch import nn

from ..errors import LtdataError


@dataclass
class LavaConfig:
    """LAVA as described in the Interactive Language paper (Lynch et al., arXiv:2210.06407, appendix "Model
    architecture details" and "Training details") and the public reference config
    (google-research/language-table, language_table/train/configs/language_table_sim_local.py);
    the image size is configurable for CPU work."""

    image_height: int = 180
    image_width: int = 320
    history: int = 4  # frames in the window
    encoder: Literal["conv_maxpool", "resnet"] = "conv_maxpool"
    conv_channels: list[int] = field(default_factory=lambda: [32, 64, 128, 256])
    token_levels: list[int] = field(default_factory=lambda: [2, 3, 4])  # pyramid levels that become tokens
    resnet_weights: str = ""  # optional local torchvision resnet18 ImageNet state dict (.pth/.safetensors)
    d_model: int = 128
    fusion_layers: int = 4
    temporal_layers: int = 2
    heads: int = 2
    ffn_dim: int = 128
    dropout: float = 0.1
    head_width: int = 1024
    head_bottleneck: int = 256
    head_blocks: int = 2
    action_dim: int = 2

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def sinusoid_1d(length: int, dim: int) -> torch.Tensor:
    """Classic transformer position encoding, (length, dim)."""
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    pe = torch.zeros(length, dim)
    pe[:, 0::2] = torch.sin(pos * freq)
    pe[:, 1::2] = torch.cos(pos * freq)
    return pe


@lru_cache(maxsize=32)
def sinusoid_2d(height: int, width: int, dim: int) -> torch.Tensor:
    """Half the channels encode the row, half the column: (height * width, dim)."""
    half = dim // 2
    rows = sinusoid_1d(height, half)[:, None, :].expand(height, width, half)
    cols = sinusoid_1d(width, half)[None, :, :].expand(height, width, half)
    return torch.cat([rows, cols], dim=-1).reshape(height * width, dim)


class ConvMaxpool(nn.Module):
    """4 x [conv 3x3 SAME + ReLU + maxpool 2x2] and one extra maxpool; returns every level."""

    def __init__(self, channels: list[int]):
        super().__init__()
        layers, c_in = [], 3
        for c in channels:
            layers.append(nn.Sequential(nn.Conv2d(c_in, c, 3, padding=1), nn.ReLU(inplace=True), nn.MaxPool2d(2)))
            c_in = c
        self.blocks = nn.ModuleList(layers)
        self.out_channels = list(channels) + [channels[-1]]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        levels = []
        for block in self.blocks:
            x = block(x)
            levels.append(x)
        levels.append(nn.functional.max_pool2d(x, 2))
        return levels


class ResNetPyramid(nn.Module):
    """torchvision resnet18 stem + stages; at 224x224 the last three levels are 28, 14 and 7 px."""

    def __init__(self, weights: str):
        super().__init__()
        import torchvision

        net = torchvision.models.resnet18(weights=None)
        if weights:
            net.load_state_dict(_read_state_dict(Path(weights)))
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
        self.stages = nn.ModuleList([net.layer1, net.layer2, net.layer3, net.layer4])
        self.out_channels = [64, 64, 128, 256, 512]
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem((x - self.mean) / self.std)
        levels = [x]
        for stage in self.stages:
            x = stage(x)
            levels.append(x)
        return levels


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise LtdataError(f"{path}: ResNet weights not found; save torchvision's resnet18 ImageNet state dict "
                          "there (torch.save(model.state_dict(), path) or safetensors) or leave resnet_weights empty")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    return torch.load(path, map_location="cpu", weights_only=True)


class AttentionBlock(nn.Module):
    """Pre-norm attention + FFN, residual on the query path only (self-attention when kv is None)."""

    def __init__(self, d: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.norm_q = nn.LayerNorm(d)
        self.norm_kv = nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.norm_ff = nn.LayerNorm(d)
        self.ff = nn.Sequential(nn.Linear(d, ffn), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ffn, d))
        self.drop = nn.Dropout(dropout)

    def forward(self, q: torch.Tensor, kv: torch.Tensor | None = None) -> torch.Tensor:
        qn = self.norm_q(q)
        kvn = qn if kv is None else self.norm_kv(kv)
        q = q + self.drop(self.attn(qn, kvn, kvn, need_weights=False)[0])
        return q + self.drop(self.ff(self.norm_ff(q)))


class ResidualHead(nn.Module):
    """Dense to 1024, residual blocks of [256, 256, 1024] with ReLU, linear to the action."""

    def __init__(self, d_in: int, width: int, bottleneck: int, blocks: int, out: int):
        super().__init__()
        self.inp = nn.Linear(d_in, width)
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.ReLU(), nn.Linear(width, bottleneck), nn.ReLU(), nn.Linear(bottleneck, bottleneck),
                          nn.ReLU(), nn.Linear(bottleneck, width))
            for _ in range(blocks)
        )
        self.out = nn.Linear(width, out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.inp(x)
        for block in self.blocks:
            x = x + block(x)
        return self.out(torch.relu(x))


class Lava(nn.Module):
    """frames (B, T, 3, H, W) in [0, 1] (or uint8) + language embedding (B, text_dim) -> (B, action_dim)."""

    def __init__(self, cfg: LavaConfig, text_dim: int):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        if cfg.encoder == "conv_maxpool":
            self.image_encoder: nn.Module = ConvMaxpool(cfg.conv_channels)
        elif cfg.encoder == "resnet":
            self.image_encoder = ResNetPyramid(cfg.resnet_weights)
        else:
            raise LtdataError(f"model.encoder: unknown image encoder {cfg.encoder!r} (conv_maxpool | resnet)")
        channels = self.image_encoder.out_channels
        for level in cfg.token_levels:
            if not 0 <= level < len(channels):
                raise LtdataError(f"model.token_levels: level {level} outside the pyramid (0..{len(channels) - 1})")
            if cfg.encoder == "conv_maxpool" and min(cfg.image_height, cfg.image_width) >> (level + 1) < 1:
                raise LtdataError(f"model: a {cfg.image_height}x{cfg.image_width} image is too small for pyramid "
                                  f"level {level} (each level halves it)")
        self.token_proj = nn.ModuleList(nn.Linear(channels[level], d) for level in cfg.token_levels)
        self.token_drop = nn.Dropout(cfg.dropout)
        self.lang_proj = nn.Linear(text_dim, d)
        self.fusion = nn.ModuleList(AttentionBlock(d, cfg.heads, cfg.ffn_dim, cfg.dropout)
                                    for _ in range(cfg.fusion_layers))
        self.temporal = nn.ModuleList(AttentionBlock(d, cfg.heads, cfg.ffn_dim, cfg.dropout)
                                      for _ in range(cfg.temporal_layers))
        self.temporal_norm = nn.LayerNorm(d)
        self.head = ResidualHead(d, cfg.head_width, cfg.head_bottleneck, cfg.head_blocks, cfg.action_dim)

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) uint8 or [0, 1] floats -> visual tokens (N, L, d_model)."""
        if frames.dtype == torch.uint8:
            frames = frames.float().div_(255.0)
        levels = self.image_encoder(frames)
        scale = math.sqrt(self.cfg.d_model)
        tokens = []
        for proj, level in zip(self.token_proj, self.cfg.token_levels):
            feat = levels[level]
            _, _, h, w = feat.shape
            pe = sinusoid_2d(h, w, self.cfg.d_model).to(device=feat.device, dtype=feat.dtype)
            tokens.append(proj(feat.flatten(2).transpose(1, 2)) * scale + pe)
        return self.token_drop(torch.cat(tokens, dim=1))

    def forward_tokens(self, tokens: torch.Tensor, lang: torch.Tensor) -> torch.Tensor:
        """Visual tokens (B, T, L, d) + language (B, text_dim) -> normalized action (B, action_dim)."""
        b, t, n, d = tokens.shape
        q = self.lang_proj(lang.to(tokens.dtype))  # (B, d)
        q = q[:, None, None, :].expand(b, t, 1, d).reshape(b * t, 1, d)
        kv = tokens.reshape(b * t, n, d)
        for block in self.fusion:
            q = block(q, kv)
        x = q.reshape(b, t, d) + sinusoid_1d(t, d).to(device=q.device, dtype=q.dtype)
        for block in self.temporal:
            x = block(x)
        return self.head(self.temporal_norm(x.mean(dim=1)))

    def forward(self, frames: torch.Tensor, lang: torch.Tensor) -> torch.Tensor:
        b, t = frames.shape[:2]
        tokens = self.encode_frames(frames.flatten(0, 1))
        return self.forward_tokens(tokens.reshape(b, t, *tokens.shape[1:]), lang)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
