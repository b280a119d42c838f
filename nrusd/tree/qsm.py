"""Real branching structures from quantitative structure models (QSMs), scaled to capture size.

A QSM describes a scanned tree as cylinders, each with a start, an end (or
axis and length), a radius and a parent cylinder. Readers:

* :func:`read_treeqsm_mat` -- TreeQSM's MATLAB ``qsm`` / ``OptQSM`` struct
  (``cylinder.start``, ``axis``, ``length``, ``radius``, 1-based ``parent``
  with 0 for none), e.g. ../shared/data/treeqsm/qsm.mat (a 25.7 m tree) and
  ../shared/data/rtwig/QSM.mat;
* :func:`read_qsm_csv` -- SimpleForest's CSV (``ID``, ``parentID`` -1 for
  the root, ``startX..endZ``, ``radius``), e.g. ../shared/data/rtwig/QSM.csv.

QSM coordinates are Z up; the readers turn them Y up ``(x, y, z) -> (x, z, -y)``
and put the trunk base at the origin. :func:`capture_size_tree` then scales
the tree to the 2-2.5 m of an indoor capture (2.3, 4.3) and prunes the finest
twigs so the branch dynamics stay small: the dissertation's saplings carry
about 100 markers, not thousands of cylinders.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import scipy.io

from nrusd.errors import CaptureFormatError, ParameterError, require
from nrusd.tree.model import TreeStructure
from nrusd.tree.procedural import scale_tree


def _z_up_to_y_up(points: np.ndarray) -> np.ndarray:
    return np.stack([points[:, 0], points[:, 2], -points[:, 1]], axis=1)


def tree_from_cylinders(start: np.ndarray, end: np.ndarray, radius: np.ndarray, parent: np.ndarray) -> TreeStructure:
    """A node tree from QSM cylinders (Y up already).

    Parameters
    ----------
    start, end : (C, 3) float
        Cylinder axis ends, metres.
    radius : (C,) float
    parent : (C,) int
        0-based parent cylinder, -1 for none. Cylinder 0 is the trunk base;
        other parentless cylinders (pieces the QSM could not connect) are
        left out with everything that hangs from them.

    Returns
    -------
    TreeStructure
        Node 0 = start of cylinder 0 (moved to the origin); node ``k + 1`` =
        end of the ``k``-th kept cylinder, its parent the end node of the
        parent cylinder (a side branch's start lies on its parent's axis,
        so it is hooked to that cylinder's end).
    """
    n_cylinders = len(start)
    require(n_cylinders >= 1, CaptureFormatError, "the QSM has no cylinders")
    children: list[list[int]] = [[] for _ in range(n_cylinders)]
    for child, par in enumerate(parent):
        if 0 <= par < n_cylinders and par != child:
            children[par].append(child)
    order = [0]
    for cylinder in order:
        order.extend(children[cylinder])
    node_of = {cylinder: index + 1 for index, cylinder in enumerate(order)}
    nodes = np.concatenate([start[:1], end[order]])
    parents = np.array([-1] + [node_of.get(int(parent[c]), 0) if c != 0 else 0 for c in order], dtype=np.int64)
    radii = np.concatenate([radius[:1], radius[order]])
    return TreeStructure(nodes=nodes - nodes[0], parent=parents, radius=radii)


def read_treeqsm_mat(path: str | os.PathLike) -> TreeStructure:
    """The tree of a TreeQSM ``.mat`` file (struct ``qsm`` or ``OptQSM``, field ``cylinder``)."""
    path = Path(path)
    require(path.is_file(), CaptureFormatError, f"{path}: no such file")
    try:
        data = scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False)
    except (ValueError, OSError, TypeError, scipy.io.matlab.MatReadError) as error:
        raise CaptureFormatError(f"{path}: not a readable MATLAB file ({error})") from None
    model = next((data[key] for key in ("qsm", "OptQSM") if key in data), None)
    model = model[0] if isinstance(model, np.ndarray) and model.size else model
    require(model is not None and hasattr(model, "cylinder"), CaptureFormatError,
            f"{path}: no TreeQSM struct (qsm or OptQSM with a cylinder field)")
    cylinder = model.cylinder
    start = np.atleast_2d(np.asarray(cylinder.start, dtype=np.float64))
    axis = np.atleast_2d(np.asarray(cylinder.axis, dtype=np.float64))
    length = np.atleast_1d(np.asarray(cylinder.length, dtype=np.float64))
    end = start + axis * length[:, None]
    parent = np.atleast_1d(np.asarray(cylinder.parent, dtype=np.int64)) - 1  # MATLAB 1-based, 0 = none
    return tree_from_cylinders(_z_up_to_y_up(start), _z_up_to_y_up(end),
                               np.atleast_1d(np.asarray(cylinder.radius, dtype=np.float64)), parent)


def read_qsm_csv(path: str | os.PathLike) -> TreeStructure:
    """The tree of a SimpleForest-style QSM CSV (ID, parentID, startX..endZ, radius)."""
    path = Path(path)
    require(path.is_file(), CaptureFormatError, f"{path}: no such file")
    require(path.stat().st_size > 0, CaptureFormatError, f"{path}: file is empty")
    try:
        table = np.genfromtxt(path, delimiter=",", names=True, dtype=np.float64, autostrip=True)
    except (ValueError, IndexError) as error:
        raise CaptureFormatError(f"{path}: not a QSM table ({error})") from None
    needed = ("ID", "parentID", "startX", "startY", "startZ", "endX", "endY", "endZ", "radius")
    names = table.dtype.names or ()
    missing = [name for name in needed if name not in names]
    require(not missing, CaptureFormatError, f"{path}: QSM columns missing: {', '.join(missing)}")
    table = np.atleast_1d(table)
    ids = table["ID"].astype(np.int64)
    row_of = {int(i): row for row, i in enumerate(ids)}
    roots = np.flatnonzero(table["parentID"] < 0)
    require(len(roots) >= 1, CaptureFormatError, f"{path}: no root cylinder (parentID -1)")
    order = np.concatenate([roots[:1], np.delete(np.arange(len(ids)), roots[0])])  # the root cylinder first
    row_to_index = {int(row): index for index, row in enumerate(order)}
    parent = np.array([row_to_index.get(row_of.get(int(table["parentID"][row]), -1), -1) for row in order])
    start = np.stack([table[f"start{a}"][order] for a in "XYZ"], axis=1)
    end = np.stack([table[f"end{a}"][order] for a in "XYZ"], axis=1)
    require(bool(np.isfinite(start).all() and np.isfinite(end).all()), CaptureFormatError,
            f"{path}: cylinder coordinates contain NaN or inf")
    return tree_from_cylinders(_z_up_to_y_up(start), _z_up_to_y_up(end), table["radius"][order], parent)


def read_qsm(path: str | os.PathLike) -> TreeStructure:
    """A QSM file by its suffix: ``.mat`` (TreeQSM) or ``.csv`` (SimpleForest)."""
    suffix = Path(path).suffix.lower()
    require(suffix in (".mat", ".csv"), CaptureFormatError, f"{path}: QSM files are .mat (TreeQSM) or .csv (SimpleForest)")
    return read_treeqsm_mat(path) if suffix == ".mat" else read_qsm_csv(path)


def prune_tree(tree: TreeStructure, max_nodes: int, node_spacing: float) -> TreeStructure:
    """Keep the thickest branches (at most ``max_nodes`` nodes) and thin chains to ``node_spacing``.

    A node stays when the thickest node of its subtree reaches a radius
    threshold chosen so that no more than ``max_nodes`` stay (so every kept
    node's ancestors stay too); then, along unbranched stretches,
    nodes closer than ``node_spacing`` metres to the previous kept node are
    dropped. Tips and junctions always stay.
    """
    require(max_nodes >= 2, ParameterError, f"max_nodes must be >= 2, got {max_nodes}")
    require(node_spacing >= 0, ParameterError, f"node_spacing must be >= 0, got {node_spacing}")
    # a node stays if the thickest node of its subtree is thick enough: ancestors of kept nodes stay
    depth = tree.depth()
    subtree_max = tree.radius.copy()
    for node in np.argsort(-depth, kind="stable"):
        if node:
            subtree_max[tree.parent[node]] = max(subtree_max[tree.parent[node]], subtree_max[node])
    threshold = np.sort(subtree_max)[::-1][min(max_nodes, tree.n_nodes) - 1]
    keep = subtree_max >= threshold
    if keep.sum() > max_nodes:  # ties at the threshold
        keep = subtree_max > threshold
    keep[0] = True
    n_children = np.bincount(tree.parent[1:][keep[1:]], minlength=tree.n_nodes)
    new_index = np.full(tree.n_nodes, -1, np.int64)
    nodes, parents, radii = [tree.nodes[0]], [-1], [tree.radius[0]]
    new_index[0] = 0
    for node in np.flatnonzero(keep)[np.argsort(depth[keep], kind="stable")]:
        if node == 0:
            continue
        anchor = tree.parent[node]
        while new_index[anchor] < 0:
            anchor = tree.parent[anchor]
        is_structural = n_children[node] != 1  # a tip or a junction
        # a dropped node keeps new_index -1: its children walk up past it to the anchor
        if is_structural or np.linalg.norm(tree.nodes[node] - nodes[new_index[anchor]]) >= node_spacing:
            new_index[node] = len(nodes)
            nodes.append(tree.nodes[node])
            parents.append(new_index[anchor])
            radii.append(tree.radius[node])
    return TreeStructure(nodes=np.array(nodes), parent=np.array(parents), radius=np.array(radii))


def capture_size_tree(tree: TreeStructure, height: float = 2.2, max_nodes: int = 1200,
                      node_spacing: float = 0.04) -> TreeStructure:
    """``tree`` scaled to ``height`` metres (2.3: 2 m; 4.3: under 2.5 m) and pruned for the rigs."""
    require(1.0 <= height <= 3.0, ParameterError, f"height must be a capture-size 1-3 m, got {height}")
    return prune_tree(scale_tree(tree, height), max_nodes, node_spacing)
