"""The policy's rescale-and-crop augmentation, applied to keypose samples read back from tar shards.

An export stores the un-augmented samples (`augment=False`); `KeyposeAugment` redoes at read time
what `KeyposeSampleDataset(augment=True)` does, with the same random draws for the same
(seed, epoch, sample index): a random instruction paraphrase, then per camera a scale and a crop.
So the augmented samples from the shards equal the random-access sampler's, bit for bit (pixels
whose point is only partly NaN aside: the stored sample keeps no coordinates for invalid points).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from geomola.data.keypose_samples import policy_views, rescale_crop


class KeyposeAugment:
    """Callable `(sample, index, epoch) -> sample` that augments a decoded keypose sample.

    instructions: episode index -> its instruction paraphrases (the export's episode records).
    seed, scale_range: those of the KeyposeSampleDataset whose augmentation this reproduces.
    """

    def __init__(
        self, instructions: Mapping[int, Sequence[str]], seed: int = 0, scale_range: tuple[float, float] = (0.75, 1.25)
    ):
        self.instructions = {int(k): list(v) for k, v in instructions.items()}
        self.seed, self.scale_range = int(seed), (float(scale_range[0]), float(scale_range[1]))

    def __call__(self, item: dict[str, Any], index: int, epoch: int) -> dict[str, Any]:
        rng = np.random.default_rng([self.seed, int(epoch), int(index)])
        texts = self.instructions.get(int(item["episode"]), [])
        if texts:  # drawn before the views, as the sampler does
            item["instruction"] = texts[int(rng.integers(len(texts)))]
        rgb_u8 = (item["rgb"] * 255.0).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
        points = item["pointmap"].permute(0, 2, 3, 1).numpy().copy()
        points[~item["valid"].numpy()] = np.nan
        rgbs, pms = [], []
        for rgb, pm in zip(rgb_u8, points):
            rgb, pm = rescale_crop(rgb, pm, float(rng.uniform(*self.scale_range)), rng)
            rgbs.append(rgb)
            pms.append(pm)
        item.update(policy_views(rgbs, pms))
        return item
