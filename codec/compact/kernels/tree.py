"""Compiled learning of a frame's context tree (effort max; see :mod:`.compact.contexts`).

The samples of a frame fall into *cells*: tuples of small integer properties (see
``walk.CELL_SHAPE``).  A tree splits the property space on one property at a time
(``value <= threshold`` goes left), and its leaves are the contexts the residuals
are coded in, as JPEG XL's MA trees are.  It is grown greedily, depth first, from
each cell's token histogram: a node is split where the split saves the most bits
(the tokens' entropy in the two halves, plus what a context's table costs), while
that saving beats what the node costs in the record.
"""

import numpy as np
from numba import njit

#: Estimated bits of a context's table: a few per token it holds, and the context's
#: own count and size.  The measured tables (deflated) cost about this.
TABLE_BITS_PER_TOKEN = 6.0
TABLE_BITS_PER_CONTEXT = 16.0
#: Bits a split must save to be made: the two bytes it takes in the record.
SPLIT_BITS = 16.0


@njit(cache=True, nogil=True)
def occupied_cells(cells, tokens, n_cells, n_tokens):
    """(cell number of each occupied cell, their token histograms (occupied x
    n_tokens, int64)) of the samples' ``cells`` and ``tokens``."""
    slot = np.full(n_cells, -1, np.int64)
    n_occupied = 0
    for k in range(cells.size):
        cell = cells[k]
        if slot[cell] < 0:
            slot[cell] = n_occupied
            n_occupied += 1
    numbers = np.empty(n_occupied, np.int64)
    for cell in range(n_cells):
        if slot[cell] >= 0:
            numbers[slot[cell]] = cell
    histograms = np.zeros((n_occupied, n_tokens), np.int64)
    for k in range(cells.size):
        histograms[slot[cells[k]], tokens[k]] += 1
    return numbers, histograms


@njit(cache=True, inline="always")
def _cost_bits(histogram):
    """Bits to code a histogram's tokens in a context of their own, table included."""
    total = 0
    for c in histogram:
        total += c
    if total == 0:
        return 0.0
    bits = TABLE_BITS_PER_CONTEXT
    log_total = np.log2(np.float64(total))
    for c in histogram:
        if c:
            bits += np.float64(c) * (log_total - np.log2(np.float64(c))) + TABLE_BITS_PER_TOKEN
    return bits


@njit(cache=True, nogil=True)
def _best_split(order, start, end, properties, histograms, low, high, marginal):
    """(saving in bits, property, threshold) of the best split of the cells
    ``order[start:end]``, whose property p lies in low[p] .. high[p]; property -1
    when no split saves anything."""
    n_tokens = histograms.shape[1]
    total = np.zeros(n_tokens, np.int64)
    for k in range(start, end):
        total += histograms[order[k]]
    here = _cost_bits(total)
    best, best_property, best_threshold = 0.0, -1, 0
    left = np.empty(n_tokens, np.int64)
    for p in range(properties.shape[1]):
        span = high[p] - low[p] + 1
        if span < 2:
            continue
        marginal[:span] = 0
        for k in range(start, end):
            cell = order[k]
            marginal[properties[cell, p] - low[p]] += histograms[cell]
        left[:] = 0
        for v in range(span - 1):
            left += marginal[v]
            saving = here - _cost_bits(left) - _cost_bits(total - left)
            if saving > best:
                best, best_property, best_threshold = saving, p, low[p] + v
    return best, best_property, best_threshold


@njit(cache=True, nogil=True)
def grow_tree(properties, histograms, sizes, max_leaves):
    """The tree over the occupied cells (their ``properties``, cells x properties,
    and token ``histograms``), each property p in 0 .. sizes[p] - 1.

    Returns the nodes in preorder, one int64 each: -1 for a leaf, else property *
    256 + threshold.  Leaves are numbered in preorder."""
    n_cells, n_properties = properties.shape
    order = np.arange(n_cells)
    nodes = np.empty(2 * max_leaves, np.int64)
    marginal = np.empty((sizes.max(), histograms.shape[1]), np.int64)
    # The stack holds (start, end, low..., high...) of nodes still to visit; right
    # children are pushed first, so the tree is written in preorder.
    stack = np.empty((2 * max_leaves + 2, 2 + 2 * n_properties), np.int64)
    stack[0, 0], stack[0, 1] = 0, n_cells
    stack[0, 2:2 + n_properties] = 0
    stack[0, 2 + n_properties:] = sizes - 1
    depth, n_nodes, leaves, pending = 1, 0, 0, 1     # pending: nodes on the stack, each a leaf at least
    while depth:
        depth -= 1
        start, end = stack[depth, 0], stack[depth, 1]
        low = stack[depth, 2:2 + n_properties].copy()
        high = stack[depth, 2 + n_properties:].copy()
        saving, p, threshold = -1.0, -1, 0
        if leaves + pending < max_leaves and end - start > 1:
            saving, p, threshold = _best_split(order, start, end, properties, histograms, low, high, marginal)
        if p < 0 or saving <= SPLIT_BITS:
            nodes[n_nodes] = -1
            n_nodes += 1
            leaves += 1
            pending -= 1
            continue
        nodes[n_nodes] = p * 256 + threshold
        n_nodes += 1
        # Partition order[start:end]: property p <= threshold first.
        middle = start
        for k in range(start, end):
            if properties[order[k], p] <= threshold:
                order[middle], order[k] = order[k], order[middle]
                middle += 1
        for side in range(2):            # right, then left on top
            row = stack[depth]
            row[2:2 + n_properties] = low
            row[2 + n_properties:] = high
            if side == 0:
                row[0], row[1] = middle, end
                row[2 + p] = threshold + 1
            else:
                row[0], row[1] = start, middle
                row[2 + n_properties + p] = threshold
            depth += 1
        pending += 1
    return nodes[:n_nodes]
