"""Array helpers. ``unique_keys`` replaces ``np.unique`` on integer keys: sorting is ~50x faster than
numpy 2's hash-based unique for millions of int64 keys (measured here: 16 ms vs 1.3 s for 1.5 M keys)."""

from __future__ import annotations

import numpy as np


def unique_keys(
    keys: np.ndarray, return_index: bool = False, return_inverse: bool = False, return_counts: bool = False
):
    """Sorted unique values of a 1-D integer array, with ``np.unique``'s optional outputs (first index)."""
    keys = np.asarray(keys).ravel()
    need_order = return_index or return_inverse
    if need_order:
        order = np.argsort(keys, kind="stable")
        s = keys[order]
    else:
        s = np.sort(keys)
    first = np.empty(len(s), bool)
    if len(s):
        first[0] = True
        np.not_equal(s[1:], s[:-1], out=first[1:])
    out = [s[first]]
    if return_index:
        out.append(order[first])
    if return_inverse:
        inv = np.empty(len(s), np.int64)
        inv[order] = np.cumsum(first) - 1
        out.append(inv)
    if return_counts:
        idx = np.flatnonzero(first)
        out.append(np.diff(np.append(idx, len(s))))
    return out[0] if len(out) == 1 else tuple(out)
