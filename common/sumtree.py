"""A sum tree: priorities of a fixed number of slots, sampled in proportion to them.

Prioritized replay (Schaul et al., 2016) draws slot i with probability p_i / sum_k p_k. The
tree keeps the priorities at its leaves and, in every inner node, the sum of its two children,
so the total is the root and a prefix sum finds its slot by one walk from the root to a leaf.
Both operations touch one node per level: O(log n) per row. Each takes a batch of rows and
loops over the tree's levels, not over the rows, so a batch costs log n vectorised numpy steps
(benchmarks/sumtree.py measures it at 10k to 1M slots).
"""

from __future__ import annotations

import numpy as np


class SumTree:
    """Non-negative priorities of `capacity` slots (all 0 at first), in float64.

    The tree is one array: node 1 is the root, node k's children are 2k and 2k + 1, and the
    leaves, padded to a power of two with slots of priority 0, start at `leaves`. An update
    recomputes each touched parent from its children rather than adding a difference, so
    rounding never accumulates however many updates run."""

    def __init__(self, capacity: int):
        if capacity <= 0:
            raise ValueError(f"a sum tree needs at least one slot, got {capacity}")
        self.capacity = capacity
        self.depth = (capacity - 1).bit_length()  # levels below the root
        self.leaves = 1 << self.depth
        self.tree = np.zeros(2 * self.leaves, np.float64)

    @property
    def total(self) -> float:
        """The sum of every slot's priority."""
        return float(self.tree[1])

    def get(self, idx: np.ndarray) -> np.ndarray:
        """The priorities of slots `idx`."""
        return self.tree[self.leaves + np.asarray(idx, np.int64)]

    def update(self, idx: np.ndarray, priorities: np.ndarray | float) -> None:
        """Set slots `idx` to `priorities` (one value, or one per slot); where a slot appears
        twice, one of its values is kept."""
        idx = np.asarray(idx, np.int64)
        values = np.broadcast_to(np.asarray(priorities, np.float64), idx.shape)
        if idx.size == 0:
            return
        if idx.min() < 0 or idx.max() >= self.capacity:
            raise IndexError(f"slots must be in [0, {self.capacity}), got {idx.min()}..{idx.max()}")
        if not np.all(np.isfinite(values)) or values.min() < 0:
            raise ValueError("priorities must be finite and >= 0")
        node = idx + self.leaves
        self.tree[node] = values
        tree = self.tree
        for _ in range(self.depth):
            # Repeated parents are written again with the same sum: no need to deduplicate.
            node >>= 1
            tree[node] = tree[2 * node] + tree[2 * node + 1]

    def find(self, prefix: np.ndarray) -> np.ndarray:
        """For each prefix sum s in [0, total), the slot i whose cumulative range
        [sum_{k<i} p_k, sum_{k<=i} p_k) holds s: a slot of priority 0 is never found. A prefix
        outside the range is clipped into it. Needs total > 0."""
        if not self.tree[1] > 0:
            raise ValueError("cannot search a sum tree whose priorities are all 0")
        value = np.clip(np.asarray(prefix, np.float64), 0.0, self.tree[1])
        node = np.ones(value.shape, np.int64)
        tree = self.tree
        for _ in range(self.depth):
            left = 2 * node
            left_sum, right_sum = tree[left], tree[left + 1]
            # Right where the prefix lies past the left child; never into a subtree of sum 0,
            # which rounding at a boundary (or a prefix at the total) could otherwise reach.
            right = ((value >= left_sum) & (right_sum > 0)) | (left_sum <= 0)
            value = np.where(right, value - left_sum, value)
            node = left + right
        return node - self.leaves
