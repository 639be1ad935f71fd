"""Several datasets with the same classes read as one, optionally capped to a deterministic subset."""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from typing import Any

import numpy as np

from cell.core.errors import PerceptionError

__all__ = ["ConcatSamples"]


class ConcatSamples:
    """The samples of `parts` in order (all must share `class_names`); `limit` keeps an evenly spread,
    seeded subset of at most that many (for quick validation)."""

    def __init__(self, parts: Sequence[Any], limit: int | None = None, seed: int = 0) -> None:
        if not parts:
            raise PerceptionError("no datasets given")
        names = list(parts[0].class_names)
        for p in parts[1:]:
            if list(p.class_names) != names:
                raise PerceptionError(
                    f"datasets have different classes: {names} vs {list(p.class_names)}; "
                    "train on datasets with one class list"
                )
        self.parts = list(parts)
        self.class_names = names
        self._ends = list(np.cumsum([len(p) for p in self.parts]))
        total = self._ends[-1] if self._ends else 0
        index = np.arange(total)
        if limit is not None and total > limit:
            index = np.sort(np.random.default_rng(seed).choice(total, size=limit, replace=False))
        self._index = index

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, i: int) -> Any:
        k = int(self._index[i])
        part = bisect.bisect_right(self._ends, k)
        start = self._ends[part - 1] if part else 0
        return self.parts[part][k - start]
