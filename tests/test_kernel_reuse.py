"""Passes reuse their compiled kernels (search.py, light_bvh.py, lvc_bpt.py).

A value that changes from pass to pass (the cache size, the eligible eye vertices, a group
count) must enter a kernel as an opaque value, not as a literal: a literal compiles a new kernel
every pass (7 to 11 ms each on these machines) and fills Dr.Jit's kernel cache on disk. The
kernels of the passes after the first ones must be found in Dr.Jit's kernel cache (run with an
empty one, as in CI, for the check to bite: a kernel cached by an earlier run is found too)."""
import gc
import os

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import bsblc_mi  # noqa: F401  (registers the integrators)
from bsblc_mi.search import group_starts, lower_bound

SCENES = os.path.join(os.path.dirname(__file__), os.pardir, "examples", "scenes")


def thin_lens_scene_file(tmp_path) -> str:
    """glossy_caustic.xml seen through a thin lens (thin_lens.ThinLens in the kernels)."""
    with open(os.path.join(SCENES, "glossy_caustic.xml")) as f:
        xml = f.read().replace('<sensor type="perspective">', '<sensor type="thinlens">'
                               '<float name="aperture_radius" value="0.05"/>'
                               '<float name="focus_distance" value="4"/>')
    path = tmp_path / "glossy_caustic_thin_lens.xml"
    path.write_text(xml)
    return str(path)


@pytest.mark.parametrize("params", [{"type": "lvc_bpt"}, {"type": "bslc_bpt", "bslc_c": 0.05},
                                    {"type": "bslc_bpt", "bslc_c": 0.05, "st_images": True,
                                     "strategy_images": True},
                                    {"type": "lvc_bpt", "thin lens": True}],
                         ids=["lvc_bpt", "bslc_bpt", "bslc_bpt st_images", "lvc_bpt thin lens"])
def test_passes_compile_no_new_kernels(params, tmp_path):
    # Scenes that earlier tests left for the garbage collector are collected first: a vcall
    # records the Mitsuba objects alive, so a scene freed during the later passes records the
    # kernels again, and they compile (four kernels in a spectral suite run, reproduced).
    gc.collect()
    params = dict(params)
    thin_lens = params.pop("thin lens", False)
    scene = mi.load_file(thin_lens_scene_file(tmp_path) if thin_lens
                         else os.path.join(SCENES, "glossy_caustic.xml"), res=24, alpha=0.01,
                         max_depth=6)
    integ = mi.load_dict(dict(params, max_depth=6))
    sizes, compiled = set(), []
    # The flag is set for every pass: Dr.Jit's flags are part of a frozen function's key, so
    # setting it after the first passes would record the kernels again (and compiled kernels
    # in later passes when Dr.Jit's kernel cache held older ones, seen twice).
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        for seed in range(3):  # the first passes record and compile (and size the cache)
            dr.eval(mi.render(scene, integrator=integ, spp=1, seed=seed))
        dr.kernel_history()
        for seed in range(3, 9):
            dr.eval(mi.render(scene, integrator=integ, spp=1, seed=seed))
            sizes.add(integ.last_stats["cache_vertices"])
            compiled += [(seed, k.get("operation_count")) for k in dr.kernel_history()
                         if k["type"] == dr.KernelType.JIT and not k.get("cache_hit", True)]
    assert len(sizes) > 1  # the cache size did change from pass to pass
    if params["type"] == "bslc_bpt":
        assert integ.last_stats["eligible_vertices"] > 0
    # A new size class (the cache's capacity, rounded to 4 significant bits) may compile a
    # kernel once; a literal would compile one every pass.
    assert len(compiled) <= 1, f"kernels compiled in later passes (pass, operations): {compiled}"


def test_lower_bound_and_group_starts():
    rng = np.random.default_rng(7)
    keys = np.sort(rng.integers(0, 50, 1000)).astype(np.uint32)
    bounds = np.array([0, 1, 17, 49, 50, 51, 2**32 - 1], dtype=np.uint32)
    for size in (0, 1, 999, 1000):
        got = np.asarray(lower_bound(mi.UInt32(keys), size, mi.UInt32(bounds)))
        assert np.array_equal(got, np.searchsorted(keys[:size], bounds, side="left")), size
    got = np.asarray(lower_bound(mi.UInt64(keys.astype(np.uint64) << 33), 1000,
                                 mi.UInt64(bounds.astype(np.uint64) << 33), max_size=4096))
    assert np.array_equal(got, np.searchsorted(keys, bounds, side="left"))
    starts = np.asarray(group_starts(mi.UInt32(keys), 50))
    assert np.array_equal(starts, np.searchsorted(keys, np.arange(51), side="left"))
