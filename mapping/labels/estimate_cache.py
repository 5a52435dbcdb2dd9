"""What the label policy derives from a landmark's fused estimate, kept by the policy.

The runs of a landmark's observations, whether parallax confirms one, whether its fused box
agrees with an observed one, its triangulated depth ratio: each costs a projection or a fit,
depends only on the landmark's observations and estimate, and is asked for again in many
frames. :class:`EstimateCache` keeps them per landmark until the landmark is fused again (a
new :class:`~mapping.map.estimate.Estimate`), and forgets a landmark with the landmark itself.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Hashable
from typing import Any, TypeVar

from mapping.map.estimate import Estimate
from mapping.map.landmark import Landmark

__all__ = ["EstimateCache"]

T = TypeVar("T")


class EstimateCache:
    """Values derived from landmarks' estimates, by landmark and key."""

    def __init__(self) -> None:
        # landmark → (the estimate the values were derived from, key → value)
        self._entries: weakref.WeakKeyDictionary[Landmark, tuple[Estimate, dict[Hashable, Any]]]
        self._entries = weakref.WeakKeyDictionary()

    def get(self, lm: Landmark, key: Hashable, compute: Callable[[], T]) -> T:
        """The value of ``key`` for ``lm``'s current estimate, computed once."""
        entry = self._entries.get(lm)
        if entry is None or entry[0] is not lm.estimate:
            entry = (lm.estimate, {})
            self._entries[lm] = entry
        values = entry[1]
        if key not in values:
            values[key] = compute()
        return values[key]
