"""Contact neighbour lists: jax-md's ``NeighborList`` (allocated outside jit, updated
inside; on the CPU both by the fused kernel :func:`jaxdem.native.pairs`).

The list holds every pair closer than the contact cut-off 2 R_max plus a skin; it is
rebuilt inside the compiled step when a particle has moved more than half the skin,
on the CPU by the fused kernel :func:`jaxdem.native.pairs`, elsewhere by jax-md's cell
list; both give the same pairs in the same (canonical) order.
jax-md reports overflow instead of dropping pairs; the runner then reallocates with
more room and redoes the chunk (:mod:`jaxdem.runner`).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

import jax.numpy as jnp
from jax import lax
from .jaxmd import partition, space

from . import native as NV
from .contacts import dot3


def canonical(idx, n):
    """Pairs as (min, max), sorted by (i, j), padding (n) last: the same pair set gives
    the same list whatever the capacity, so forces are summed in the same order."""
    a, b = jnp.minimum(idx[0], idx[1]), jnp.maximum(idx[0], idx[1])
    pad = a >= n
    a, b = jnp.where(pad, n, a), jnp.where(pad, n, b)
    order = jnp.lexsort((b, a))
    return jnp.stack([a[order], b[order]])


class ContactList:
    """Neighbour-list functions for one scene: ``allocate`` (host) and ``update``
    (inside jit). Positions are shifted by ``origin`` so that the cell list's box
    [0, box) covers the scene; particles that leave it are still found (jax-md wraps
    cell indices), only less efficiently. ``native``: the list is built by the fused
    kernel (:func:`jaxdem.native.pairs`), the model's choice (:func:`jaxdem.build.build`)."""

    def __init__(self, cutoff: float, skin: float, lo, hi, capacity_multiplier: float = 1.25,
                 native: bool = False):
        self.cutoff, self.skin, self.native = float(cutoff), float(skin), bool(native)
        self.capacity_multiplier = float(capacity_multiplier)
        # room around the scene for heaps, splashes and fragments: particles that
        # leave the box are still found, but fold onto cells of the far side
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        margin = np.maximum(self.cutoff + self.skin, 0.25 * (hi - lo))
        self.origin = lo - margin
        self.box = hi - self.origin + margin
        displacement, _ = space.free()
        self._fn = partition.neighbor_list(
            displacement, jnp.asarray(self.box), self.cutoff, dr_threshold=self.skin,
            capacity_multiplier=self.capacity_multiplier,
            format=partition.NeighborListFormat.OrderedSparse)
        # the same list without jax-md's own displacement check: update() makes the
        # check and the canonical sort under one lax.cond (jax-md's cond, then a
        # second one for the sort, cost ~0.3 ms a step at N = 1e4)
        self._rebuild = partition.neighbor_list(
            displacement, jnp.asarray(self.box), self.cutoff + self.skin, dr_threshold=0.0,
            capacity_multiplier=self.capacity_multiplier,
            format=partition.NeighborListFormat.OrderedSparse)

    def allocate(self, x, extra_capacity: int = 0, capacity: int | None = None):
        """A list at positions ``x``: room for capacity_multiplier x the pairs found
        (plus N x ``extra_capacity``, jax-md's unit), or exactly ``capacity`` pairs
        (never fewer than found) when that is given."""
        x = jnp.asarray(x)
        n = len(x)
        if self.native:
            return self._allocate_native(x, extra_capacity, capacity)
        nb = self._fn.allocate(x - jnp.asarray(self.origin, x.dtype), extra_capacity=int(extra_capacity))
        idx = canonical(nb.idx, n)
        if capacity is not None:
            found = int(jnp.sum(idx[0] < n))
            # a rebuild inside jit returns at most N x (candidates per particle) pairs
            per = 27 * nb.cell_list_capacity if nb.cell_list_capacity else n
            cap = min(max(int(capacity), found), n * (n - 1) // 2, n * per)
            have = idx.shape[1]
            idx = idx[:, :cap] if cap <= have else jnp.pad(idx, ((0, 0), (0, cap - have)), constant_values=n)
            return dataclasses.replace(nb, idx=idx, max_occupancy=cap)
        return dataclasses.replace(nb, idx=idx)

    def _allocate_native(self, x, extra_capacity, capacity):
        """:meth:`allocate` on the CPU: the fused kernel of :meth:`build` counts the
        pairs, then lists them in the room chosen as jax-md's allocate would choose it.
        (jax-md's first allocation evaluates a dense cell-list search on the host: at
        N = 1e5 that costs 3 s and about 1 GB; docs/performance.md, "What each
        optimisation buys".) The list has no
        cell list (``cell_list_capacity`` None); its ``update_fn`` is jax-md's."""
        n = len(x)
        y = x - jnp.asarray(self.origin, x.dtype)
        r, most = self.cutoff + self.skin, n * (n - 1) // 2
        if capacity is None:   # jax-md's rule for a sparse list: count first
            found = int(NV.pairs(y, r, 1)[1])
            cap = min(int(found * self.capacity_multiplier + n * int(extra_capacity)), most)
            idx, _ = NV.pairs(y, r, cap)
        else:   # the room asked for, listed at once; again only if the pairs do not fit
            cap = min(int(capacity), most)
            idx, found = NV.pairs(y, r, cap)
            if int(found) > cap:
                cap = min(int(found), most)
                idx, _ = NV.pairs(y, r, cap)
        err = partition.PartitionError(jnp.zeros((), jnp.uint8))
        return partition.NeighborList(
            idx=idx, reference_position=y, error=err, cell_list_capacity=None, max_occupancy=cap,
            format=partition.NeighborListFormat.OrderedSparse, cell_size=None, cell_list_fn=None,
            update_fn=self._fn.update)

    def update(self, x, nbrs, *, flag: bool = False):
        """Update inside jit; a rebuilt list is put in canonical order. With ``flag``
        returns (list, whether it was rebuilt)."""
        y = x - jnp.asarray(self.origin, x.dtype)
        dy = y - nbrs.reference_position
        rebuilt = jnp.any(dot3(dy, dy) > (0.5 * self.skin) ** 2)   # jax-md's rule

        new = lax.cond(rebuilt, lambda nb: self.build(y, nb), lambda nb: nb, nbrs)
        return (new, rebuilt) if flag else new

    def build(self, y, nb):
        """The list ``nb`` rebuilt at the shifted positions ``y`` (inside jit), in
        canonical order, the overflow flag set when its pairs do not fit. On the CPU
        the fused kernel (:func:`jaxdem.native.pairs`: a counting sort into cells, the
        27 neighbour cells of each particle) builds it; elsewhere jax-md's cell list."""
        if self.native:
            cap = nb.idx.shape[1]
            idx, count = NV.pairs(y, self.cutoff + self.skin, cap)
            err = nb.error.update(partition.PartitionErrorCode.NEIGHBOR_LIST_OVERFLOW, count > cap)
            return dataclasses.replace(nb, idx=idx.astype(nb.idx.dtype), reference_position=y, error=err)
        new = self._rebuild.update(y, nb)
        return dataclasses.replace(new, idx=canonical(new.idx, len(y)), update_fn=nb.update_fn)

    def count_pairs(self, x) -> int:
        """Exact number of pairs within cutoff + skin (k-d tree, host side)."""
        x = np.asarray(x, np.float64)
        if len(x) < 2:
            return 0
        from scipy.spatial import cKDTree   # imported where used (0.2-0.3 s)
        return len(cKDTree(x).query_pairs(self.cutoff + self.skin, output_type="ndarray"))

    def grow(self, nbrs_saved, growth: float = 2.0):
        """A larger list to redo a chunk that overflowed.

        It is built at the saved list's reference positions, so the redone chunk sees
        the same pairs, in the same order, and rebuilds at the same steps as a run
        that had room from the start. Its room is growth x the old room (and at least
        1.5 x the pairs at the reference), and so is the room of each cell of the cell
        list: repeated overflows double them. The state at
        the end of the failed chunk is not used, since the dropped pairs may have let
        it go wrong."""
        x_ref = np.asarray(nbrs_saved.reference_position) + self.origin
        old = int(nbrs_saved.idx.shape[1])
        cap = max(int(math.ceil(growth * old)), int(math.ceil(1.5 * self.count_pairs(x_ref))), 16)
        # jax-md adds extra_capacity to the room of every cell: at least doubles it
        extra = max(1, int(nbrs_saved.cell_list_capacity or 0))
        return self.allocate(jnp.asarray(x_ref, nbrs_saved.reference_position.dtype),
                             extra_capacity=extra, capacity=cap)
