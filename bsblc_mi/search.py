"""Lower bounds in sorted arrays: group sizes and prefix lengths without atomics.

Counting per group with ``dr.scatter_reduce`` makes Dr.Jit 1.5 (LLVM) keep per-thread copies of
the target whose size is a literal of the kernel: a target whose size changes every pass (the
eligible eye vertices, the candidates' groups) then compiles a new kernel every pass (measured:
7 ms each). A binary search over the sorted keys needs no atomics and no such literal.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi


def lower_bound(keys, size: int, bounds, max_size: int = 0) -> mi.UInt32:
    """For each of ``bounds``, the number of the first ``size`` entries of the sorted ``keys``
    that are smaller than it (one lane per bound).

    Args:
        keys: sorted keys (``mi.UInt32`` or ``mi.UInt64``), at least ``size`` entries.
        size: number of keys searched; an opaque value in the kernel.
        bounds: array of the keys' type.
        max_size: an upper bound of ``size`` that sets the number of halvings (0: ``size``), so
            that sizes up to it share one kernel.
    """
    n = dr.width(bounds)
    lo = dr.zeros(mi.UInt32, n)
    hi = dr.zeros(mi.UInt32, n) + dr.opaque(mi.UInt32, size)
    for _ in range(max(max_size, size).bit_length() + 1):  # halvings of [0, size]
        mid = (lo + hi) >> 1
        below = (mid < hi) & (dr.gather(type(keys), keys, mid, mid < hi) < bounds)
        lo, hi = dr.select(below, mid + 1, lo), dr.select(below, hi, mid)
    return lo


def group_starts(groups: mi.UInt32, n_groups: int) -> mi.UInt32:
    """``starts[g]`` (``0 <= g <= n_groups``): the index of the first of the sorted ``groups``
    that is at least ``g``; group ``g`` is ``[starts[g], starts[g + 1])``."""
    size = dr.width(groups)
    return lower_bound(groups, size, dr.arange(mi.UInt32, n_groups + 1))
