"""LAVA model: the paper's size, shapes, the cached-token path and config errors."""

from __future__ import annotations

import pytest
import torch

from ltdata.errors import LtdataError
from ltdata.policy.lava import Lava, LavaConfig, count_parameters, sinusoid_2d

CLIP_DIM = 512


def test_parameter_count_matches_paper_at_180x320():
    model = Lava(LavaConfig(), CLIP_DIM)  # conv_maxpool, text tower excluded (it is not part of Lava)
    n = count_parameters(model)
    assert abs(n - 2.47e6) / 2.47e6 <= 0.01, n


def test_pyramid_and_token_count_at_180x320():
    model = Lava(LavaConfig(), CLIP_DIM)
    levels = model.image_encoder(torch.zeros(1, 3, 180, 320))
    assert [tuple(x.shape[1:]) for x in levels] == [(32, 90, 160), (64, 45, 80), (128, 22, 40), (256, 11, 20),
                                                    (256, 5, 10)]
    assert model.encode_frames(torch.zeros(2, 3, 180, 320)).shape == (2, 1150, 128)


def test_forward_shapes_and_token_path_agree():
    torch.manual_seed(0)
    model = Lava(LavaConfig(image_height=45, image_width=80), 24).eval()
    frames = torch.randint(0, 256, (3, 4, 3, 45, 80), dtype=torch.uint8)
    lang = torch.randn(3, 24)
    out = model(frames, lang)
    assert out.shape == (3, 2) and out.dtype == torch.float32
    tokens = model.encode_frames(frames.flatten(0, 1))
    again = model.forward_tokens(tokens.reshape(3, 4, *tokens.shape[1:]), lang)
    torch.testing.assert_close(out, again)
    # the language changes the output (fusion really reads it)
    assert not torch.allclose(model(frames, -lang), out)


def test_resnet_variant_pyramid_at_224():
    model = Lava(LavaConfig(encoder="resnet", image_height=224, image_width=224), CLIP_DIM)
    levels = model.image_encoder(torch.zeros(1, 3, 224, 224))
    assert [x.shape[-1] for x in levels[2:]] == [28, 14, 7]
    assert model(torch.rand(1, 4, 3, 224, 224), torch.randn(1, CLIP_DIM)).shape == (1, 2)


def test_resnet_missing_weights_is_a_clear_error(tmp_path):
    with pytest.raises(LtdataError, match="ResNet weights not found"):
        Lava(LavaConfig(encoder="resnet", resnet_weights=str(tmp_path / "nope.pth")), CLIP_DIM)


def test_too_small_image_is_a_clear_error():
    with pytest.raises(LtdataError, match="too small"):
        Lava(LavaConfig(image_height=24, image_width=40), CLIP_DIM)


def test_2d_position_encoding_distinguishes_positions():
    pe = sinusoid_2d(5, 10, 128)
    assert pe.shape == (50, 128)
    assert torch.unique(pe, dim=0).shape[0] == 50
