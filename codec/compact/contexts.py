"""Learned residual contexts (``effort=max``): a tree per frame, as JPEG XL's MA trees.

At effort ``fast`` a residual's context is fixed: its stride class and how much its
two neighbours differ (:mod:`.kernels.walk`).  At effort ``max`` the walk also notes each
sample's *cell* (``walk.CELL_SHAPE``: that fixed context, the token classes of the
two samples coded before it in its step and of its neighbours), the encoder grows a
tree over the cells for the frame (:mod:`.kernels.tree`), and the tree's leaves are the
contexts.  The tree travels in the payload as its own section, in preorder, a byte
a node::

    0                   a leaf (leaves are numbered in preorder)
    p + 1, t            a split on property p (0 .. 6, in CELL_SHAPE's order):
                        cells with that property <= t go left, the rest right

Each split must leave both sides a non-empty range of the property, so a tree
describes a partition of the cells and nothing else; the decoder turns it into a
table of every cell's context before it decodes a sample.
"""

import numpy as np

from .kernels import tree, walk
from ..errors import RecordError
from ..hints import IntArray

__all__ = ["learn_contexts", "read_contexts", "MAX_CONTEXTS"]

#: Leaves a tree may have (a context and token share a 16-bit symbol).
MAX_CONTEXTS = 255
_SIZES = np.array(walk.CELL_SHAPE, np.int64)


def learn_contexts(cells: IntArray, tokens: IntArray) -> "tuple[bytes, IntArray, int]":
    """(tree section bytes, context of every cell, number of contexts) learned from
    the samples' ``cells`` and ``tokens``."""
    # Histograms as wide as the largest token: most frames use a third of the 64, and
    # the tree's search runs over every token column.
    width = int(tokens.max()) + 1 if tokens.size else 1
    numbers, histograms = tree.occupied_cells(cells, tokens, int(np.prod(_SIZES)), width)
    properties = np.stack(np.unravel_index(numbers, walk.CELL_SHAPE), axis=1).astype(np.int64)
    nodes = tree.grow_tree(properties, histograms, _SIZES, MAX_CONTEXTS)
    written = bytearray()
    for node in nodes:
        written += b"\0" if node < 0 else bytes([node // 256 + 1, node % 256])
    data = bytes(written)
    table, n_contexts = read_contexts(data, "the encoder")
    return data, table, n_contexts


def read_contexts(data: bytes, source: str = "record") -> "tuple[IntArray, int]":
    """(context of every cell, flattened, int32; number of contexts) of a tree
    section; RecordError for anything that is not a whole, valid tree."""
    table = np.full(walk.CELL_SHAPE, -1, np.int32)
    position, n_contexts, n_splits = 0, 0, 0
    # Depth first: each entry is the box of cells (low, high per property) a node covers.
    stack = [(np.zeros(_SIZES.size, np.int64), _SIZES - 1)]
    while stack:
        low, high = stack.pop()
        if position >= len(data):
            raise RecordError("the payload's context tree ends early", None, source)
        node = data[position]
        position += 1
        if node == 0:
            table[tuple(slice(lo, hi + 1) for lo, hi in zip(low, high))] = n_contexts
            n_contexts += 1
            continue
        p = node - 1
        n_splits += 1
        if n_splits >= MAX_CONTEXTS:
            raise RecordError(f"the payload's context tree has more than {MAX_CONTEXTS} leaves", None, source)
        if p >= _SIZES.size or position >= len(data):
            raise RecordError("the payload's context tree is malformed", None, source)
        threshold = data[position]
        position += 1
        if not low[p] <= threshold < high[p]:
            raise RecordError(f"the payload's context tree splits property {p} at {threshold}, outside "
                              f"{low[p]}..{high[p] - 1}", None, source)
        left_high, right_low = high.copy(), low.copy()
        left_high[p], right_low[p] = threshold, threshold + 1
        stack.append((right_low, high))
        stack.append((low, left_high))
    if position != len(data):
        raise RecordError("the payload's context tree has bytes left over", None, source)
    return table.ravel(), n_contexts
