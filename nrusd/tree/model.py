"""A tree's branching structure as a rooted node graph, the form every tree stage shares.

Nodes are points on the branches (markers, particle-flow path points,
L-system turtle positions). Node 0 is the root (trunk base); every other
node has a parent closer to the root.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nrusd.errors import CaptureContentError, ParameterError, require


def check_fields(params, checks: dict[str, bool]) -> None:
    """Refuse a parameter dataclass whose named fields fail their range checks.

    ``checks`` maps a field name to whether its value is in range; the first
    failure raises a :class:`~nrusd.errors.ParameterError` naming the field and
    its value, as the ``__post_init__`` of every tree parameter class wants.
    """
    for name, ok in checks.items():
        require(bool(ok), ParameterError, f"{name} = {getattr(params, name)!r} is out of range")


@dataclass(frozen=True)
class TreeStructure:
    """A rooted tree of branch nodes.

    Parameters
    ----------
    nodes : (N, 3) float64
        Node positions in metres, Y up; node 0 is the root.
    parent : (N,) int64
        Parent index of each node, -1 for the root only; ``parent[i] < i`` is not
        required, but the graph must be a single tree rooted at node 0.
    radius : (N,) float64
        Branch radius at each node in metres (0 where unknown).
    """

    nodes: np.ndarray
    parent: np.ndarray
    radius: np.ndarray | None = None

    def __post_init__(self) -> None:
        nodes = np.ascontiguousarray(self.nodes, dtype=np.float64)
        parent = np.ascontiguousarray(self.parent, dtype=np.int64)
        n = len(nodes)
        require(nodes.ndim == 2 and nodes.shape[1] == 3 and n >= 1, CaptureContentError,
                f"tree nodes must have shape (N, 3) with N >= 1, got {nodes.shape}")
        require(parent.shape == (n,), CaptureContentError, f"parent must have shape ({n},)")
        require(parent[0] == -1 and bool(np.all((parent[1:] >= 0) & (parent[1:] < n))), CaptureContentError,
                "parent must be -1 for node 0 and a node index for every other node")
        require(bool(np.isfinite(nodes).all()), CaptureContentError, "tree nodes contain NaN or inf")
        radius = np.zeros(n) if self.radius is None else np.ascontiguousarray(self.radius, dtype=np.float64)
        require(radius.shape == (n,), CaptureContentError, f"radius must have shape ({n},)")
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "parent", parent)
        object.__setattr__(self, "radius", radius)
        require(bool(np.all(self.depth() >= 0)), CaptureContentError, "parent links contain a cycle")

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    def n_children(self) -> np.ndarray:
        """(N,) int64 number of children of every node; 0 marks a tip."""
        return np.bincount(self.parent[1:], minlength=self.n_nodes)

    def children(self) -> list[list[int]]:
        """Child indices of every node, in index order."""
        kids: list[list[int]] = [[] for _ in range(self.n_nodes)]
        for child, parent in enumerate(self.parent[1:], start=1):
            kids[parent].append(child)
        return kids

    def depth(self) -> np.ndarray:
        """(N,) int64 number of edges from the root; -1 for nodes on a cycle."""
        depth = np.full(self.n_nodes, -1, dtype=np.int64)
        depth[0] = 0
        order = [0]
        kids = self.children()
        for node in order:
            for child in kids[node]:
                if depth[child] < 0:
                    depth[child] = depth[node] + 1
                    order.append(child)
        return depth

    def edges(self) -> np.ndarray:
        """(N - 1, 2) int64 (parent, child) pairs."""
        child = np.arange(1, self.n_nodes)
        return np.stack([self.parent[1:], child], axis=1)

    def branches(self) -> list[np.ndarray]:
        """Chains of node indices, each from its base (a junction or the root) to a tip.

        The first chain starts at the root and follows the first child at every
        junction; every other child starts a new chain whose first index is
        the junction node, as branch and hair tools expect.
        """
        kids = self.children()
        chains = []
        starts = [(0, None)]
        while starts:
            node, base = starts.pop(0)
            chain = [base, node] if base is not None else [node]
            while kids[node]:
                first, *rest = kids[node]
                starts.extend((other, node) for other in rest)
                node = first
                chain.append(node)
            if len(chain) >= 2:
                chains.append(np.array(chain, dtype=np.int64))
        return chains
