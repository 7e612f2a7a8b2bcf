"""Temporal cropping (SURF): train on random sub-sequences of the stored segments."""

from __future__ import annotations

import torch

from sb3_sequel.reward_model import PairBatch


class TemporalCrop:
    """Crops each pair of stored segments (length ``l + 2w``) to a random window.

    One crop length l' is drawn per pair uniformly from [l − w, l + w] and shared by both segments (so their
    returns stay comparable); each segment gets its own start offset, uniform over the positions where the crop
    fits inside the stored segment. The output has a fixed length ``l + w`` with ``v0``/``v1`` marking the steps
    inside the crop, so one batched forward handles all crop lengths.

    :param segment_length: l, the length the teacher judged
    :param crop_window: w, with 0 < w < l
    :param generator: the torch generator that draws crops
    """

    def __init__(self, segment_length: int, crop_window: int, generator: torch.Generator) -> None:
        if not 0 < crop_window < segment_length:
            raise ValueError(f"crop_window must be in [1, segment_length - 1] = [1, {segment_length - 1}], got {crop_window}")
        self.segment_length = segment_length
        self.crop_window = crop_window
        self.generator = generator

    @property
    def stored_length(self) -> int:
        return self.segment_length + 2 * self.crop_window

    def draw(self, shape: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Crop lengths and the two start offsets for a batch of pairs of the given shape."""
        l, w, s = self.segment_length, self.crop_window, self.stored_length
        lengths = torch.randint(l - w, l + w + 1, shape, generator=self.generator)
        room = (s - lengths + 1).float()
        start0 = (torch.rand(shape, generator=self.generator) * room).long()
        start1 = (torch.rand(shape, generator=self.generator) * room).long()
        return lengths, start0, start1

    def __call__(self, batch: PairBatch) -> PairBatch:
        s = batch.f0.shape[-2]
        if s != self.stored_length:
            raise ValueError(f"cropping needs segments stored with length {self.stored_length}, got {s}")
        shape = tuple(batch.labels.shape)
        # drawn on the CPU generator (the same crops on every device), used where the batch is
        lengths, start0, start1 = (t.to(batch.f0.device) for t in self.draw(shape))
        out_len = self.segment_length + self.crop_window
        pos = torch.arange(out_len, device=batch.f0.device)
        valid = (pos < lengths.unsqueeze(-1)).float()

        def take(f: torch.Tensor, m: torch.Tensor, start: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            idx = (start.unsqueeze(-1) + pos).clamp(max=s - 1)
            feats = torch.gather(f, -2, idx.unsqueeze(-1).expand(*idx.shape, f.shape[-1]))
            return feats, torch.gather(m, -1, idx)

        f0, m0 = take(batch.f0, batch.m0, start0)
        f1, m1 = take(batch.f1, batch.m1, start1)
        return PairBatch(f0, m0, f1, m1, batch.labels, batch.weights, valid, valid, batch.n_total)
