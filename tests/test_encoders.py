"""Image encoders and DrQ's random shift (ogpo/encoders.py)."""

import torch

from ogpo.encoders import ImpalaEncoder, frames_to_channels, random_shift


def test_random_shift_moves_each_sample_by_integers_within_the_pad():
    frames = torch.zeros(16, 2, 20, 20, 3, dtype=torch.uint8)
    frames[:, :, 8, 11] = 255  # one bright pixel, well inside the frame, at the same place in both cameras
    shifted = random_shift(frames, pad=4, generator=torch.Generator().manual_seed(0))
    assert shifted.dtype == torch.uint8 and shifted.shape == frames.shape
    moves = set()
    for sample in shifted:
        (y0, x0), (y1, x1) = (torch.nonzero(sample[v, :, :, 0]).tolist()[0] for v in (0, 1))
        assert (y0, x0) == (y1, x1)  # all cameras of a sample move together
        assert abs(y0 - 8) <= 4 and abs(x0 - 11) <= 4 and int(sample[0].sum()) == 3 * 255  # moved, not blurred
        moves.add((y0 - 8, x0 - 11))
    assert len(moves) > 8  # offsets differ across the batch


def test_random_shift_repeats_the_border_into_the_gap():
    frames = torch.arange(6, dtype=torch.uint8).repeat_interleave(6).reshape(6, 6)  # row r holds value r
    frames = frames[None, None, :, :, None].expand(32, 1, 6, 6, 3).contiguous()
    shifted = random_shift(frames, pad=2, generator=torch.Generator().manual_seed(1))
    for sample in shifted[:, 0, :, :, 0]:
        rows = sample[:, 0]
        assert torch.all(sample == rows[:, None])  # columns are alike: a horizontal shift changes nothing here
        assert torch.all(rows.diff() >= 0) and set(rows.tolist()) <= set(range(6))


def test_impala_encoder_embeds_uint8_frames_and_trains():
    torch.manual_seed(0)
    encoder = ImpalaEncoder((2, 32, 32, 3), embed_dim=64)
    frames = torch.randint(0, 256, (5, 2, 32, 32, 3), dtype=torch.uint8)
    embedding = encoder(frames)
    assert embedding.shape == (5, 64) and embedding.abs().max() <= 1.0
    channels = frames_to_channels(frames)
    assert channels.shape == (5, 6, 32, 32) and channels.min() >= -0.5 and channels.max() <= 0.5
    embedding.pow(2).sum().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in encoder.parameters())
    assert not torch.allclose(encoder(frames[:1]), encoder(frames[1:2]))  # different images, different codes
