"""Branch radii by the pipe model: a parent's cross-section area is the sum of its children's.

Shinozaki's pipe model (1964), the rule the dissertation's particle-flow
trees need for branch thickness (4.5: "closer to the trunk, a branch has a
larger radius"): every tip carries one unit pipe of radius ``tip_radius``
and a node's area is the sum of the areas of its children, so

``r_parent^e = sum r_child^e`` with ``e = 2`` (da Vinci's rule; botanists fit
``e`` between about 1.8 and 2.3).

Vectorised, one pass per depth level, for trees of 10^5 nodes grown from
thousands of tips.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from nrusd.errors import ParameterError, require
from nrusd.tree.model import TreeStructure


@dataclass(frozen=True)
class PipeParams:
    """Pipe-model radii."""

    tip_radius: float = field(default=0.002, metadata={  # m: a twig tip of a 2 m sapling (2.3, 4.3)
        "help": "radius of every branch tip in metres"})
    pipe_exponent: float = field(default=2.0, metadata={  # pipe model: areas add up (e = 2)
        "help": "e in r_parent^e = sum r_child^e (2 = areas add up)"})

    def __post_init__(self) -> None:
        require(self.tip_radius > 0 and np.isfinite(self.tip_radius), ParameterError,
                f"tip_radius = {self.tip_radius!r} must be a positive number of metres")
        require(1.0 <= self.pipe_exponent <= 4.0, ParameterError,
                f"pipe_exponent = {self.pipe_exponent!r} is out of range [1, 4]")


def pipe_radii(tree: TreeStructure, params: PipeParams | None = None) -> np.ndarray:
    """(N,) radius in metres of every node of ``tree`` by the pipe model.

    Tips (nodes without children) get ``tip_radius``; every other node gets
    ``(sum over children r^e)^(1/e)``. Along an unbranched chain the radius
    is constant; it grows at every junction towards the root.
    """
    params = params or PipeParams()
    depth = tree.depth()
    n_children = tree.n_children()
    pipes = np.where(n_children == 0, params.tip_radius ** params.pipe_exponent, 0.0)
    order = np.argsort(-depth, kind="stable")
    level_starts = np.flatnonzero(np.diff(depth[order], prepend=depth[order][0] + 1))
    # deepest level first, so every child's pipes are summed before its parent passes them on
    for start, stop in zip(level_starts, np.append(level_starts[1:], len(order))):
        nodes = order[start:stop]
        nodes = nodes[nodes != 0]
        np.add.at(pipes, tree.parent[nodes], pipes[nodes])
    return pipes ** (1.0 / params.pipe_exponent)


def with_pipe_radii(tree: TreeStructure, params: PipeParams | None = None) -> TreeStructure:
    """A copy of ``tree`` whose ``radius`` comes from :func:`pipe_radii`."""
    return replace(tree, radius=pipe_radii(tree, params))
