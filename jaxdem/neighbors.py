"""Contact neighbour lists through jax-md (allocated outside jit, updated inside).

The list holds every pair closer than the contact cut-off 2 R_max plus a skin; it is
rebuilt inside the compiled step when a particle has moved more than half the skin.
jax-md reports overflow instead of dropping pairs; the runner then reallocates with
more room and redoes the chunk (:mod:`jaxdem.runner`).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

import jax.numpy as jnp
from jax_md import partition, space


class ContactList:
    """Neighbour-list functions for one scene: ``allocate`` (host) and ``update``
    (inside jit). Positions are shifted by ``origin`` so that the cell list's box
    [0, box) covers the scene; particles that leave it are still found (jax-md wraps
    cell indices), only less efficiently."""

    def __init__(self, cutoff: float, skin: float, lo, hi, capacity_multiplier: float = 1.25):
        self.cutoff, self.skin = float(cutoff), float(skin)
        self.capacity_multiplier = float(capacity_multiplier)
        margin = self.cutoff + self.skin
        self.origin = np.asarray(lo, np.float64) - margin
        self.box = np.asarray(hi, np.float64) - self.origin + margin
        displacement, _ = space.free()
        self._fn = partition.neighbor_list(
            displacement, jnp.asarray(self.box), self.cutoff, dr_threshold=self.skin,
            capacity_multiplier=self.capacity_multiplier,
            format=partition.NeighborListFormat.OrderedSparse)

    def allocate(self, x, extra_capacity: int = 0):
        return self._fn.allocate(jnp.asarray(x) - jnp.asarray(self.origin, x.dtype),
                                 extra_capacity=int(extra_capacity))

    def update(self, x, nbrs):
        return nbrs.update(x - jnp.asarray(self.origin, x.dtype))

    def count_pairs(self, x) -> int:
        """Exact number of pairs within cutoff + skin (k-d tree, host side)."""
        x = np.asarray(x, np.float64)
        if len(x) < 2:
            return 0
        return len(cKDTree(x).query_pairs(self.cutoff + self.skin, output_type="ndarray"))

    def grow(self, x_saved, x_failed, old_capacity: int, growth: float = 1.5):
        """A list at ``x_saved`` with room for growth x the pairs seen at either state."""
        need = max(self.count_pairs(x_saved), self.count_pairs(x_failed), int(old_capacity) + 1)
        target = int(math.ceil(growth * need)) + 1
        n = len(x_saved)
        have = int(self.count_pairs(x_saved) * self.capacity_multiplier)
        extra = max(1, math.ceil((target - have) / max(n, 1)))
        return self.allocate(jnp.asarray(x_saved), extra_capacity=extra)
