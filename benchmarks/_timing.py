"""Timing helper shared by the benchmark scripts."""
from __future__ import annotations

import time

import drjit as dr


def timed(fn, repeats: int):
    """(first-call seconds, best steady seconds, last result) of ``fn()``, each call evaluated
    and synchronised."""
    times, out = [], None
    for _ in range(1 + repeats):
        dr.sync_thread()
        t0 = time.perf_counter()
        out = fn()
        dr.eval(out)
        dr.sync_thread()
        times.append(time.perf_counter() - t0)
    return times[0], min(times[1:]) if repeats else times[0], out
