"""A bounded in-memory cache of decoded, resized camera views (RGB, pointmap) of a sample dataset.

A keypose dataset draws the same few hundred keyframes every epoch; decoding and resizing them
again each time took about a fifth of a tiny policy step on a CPU. The cache keeps what the first
draws decoded until a byte budget is spent and then stops adding (no eviction: cheap and
deterministic); what it hands out is never modified by its callers (augmentation makes copies).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable

import numpy as np

Views = tuple[np.ndarray, np.ndarray]


class ViewCache:
    """(rgb, pointmap) per key, kept while their total size stays within `max_bytes` (0: off)."""

    def __init__(self, max_bytes: int):
        if max_bytes < 0:
            raise ValueError(f"view cache budget must be >= 0 bytes, got {max_bytes}")
        self.max_bytes = int(max_bytes)
        self.bytes = 0
        self._items: dict[Hashable, Views] = {}

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key: Hashable, load: Callable[[], Views]) -> Views:
        """The cached views of `key`, else `load()`'s, kept when they fit in what is left of the budget."""
        hit = self._items.get(key)
        if hit is not None:
            return hit
        rgb, pm = load()
        size = rgb.nbytes + pm.nbytes
        if self.bytes + size <= self.max_bytes:
            rgb.setflags(write=False)
            pm.setflags(write=False)
            self._items[key] = (rgb, pm)
            self.bytes += size
        return rgb, pm
