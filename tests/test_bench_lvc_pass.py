"""benchmarks/bench_lvc_pass.py makes the README's pass-cost tables: keep it runnable, and check
that its stand-ins change what they claim to (and nothing after they are removed)."""
from __future__ import annotations

import importlib.util
import math
import os

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import bsblc_mi  # noqa: F401  (registers the integrators)
from bsblc_mi.compare import load_scene

HERE = os.path.dirname(__file__)
BENCH = os.path.join(HERE, "..", "benchmarks", "bench_lvc_pass.py")
SCENE = os.path.join(HERE, "..", "examples", "scenes", "cornell_box.xml")


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_lvc_pass", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bench_scene_reports_every_column(bench):
    out = bench.bench_scene("cornell_box", res=16, passes=2, light_paths=1, seed=0,
                            stage_passes=1)
    stages = out["stages_ms"]
    for key in ("trace_light_paths", "connect_to_camera", "trace_eye_paths",
                "eye_no_connections", "connection_rays", "wall"):
        assert math.isfinite(stages[key]), key
    assert out["ratio"] > 0 and out["work"]["connections"] > 0
    assert out["methods"]["lvc_bpt"]["bytes_per_cached_vertex"] == 112 or mi.is_spectral


def test_unoccluded_stand_in_removes_only_the_connection_shadow_rays(bench):
    """The timing of ``connection_ray_cost`` is only meaningful if its stand-in really skips
    the connections' shadow rays (some are blocked in the Cornell box: the connection image
    grows) and leaves the other strategies and later renders alone."""
    scene = load_scene(SCENE, {"res": 16})
    integ = mi.load_dict({"type": "lvc_bpt", "max_depth": 5, "strategy_images": True})

    def render():
        with dr.scoped_set_flag(dr.JitFlag.KernelFreezing, False):
            mi.render(scene, integrator=integ, spp=2, seed=4)
        return {k: float(np.asarray(v).sum()) for k, v in integ.strategy_images.items()}

    before = render()
    connect = integ.connect
    integ.connect = lambda _scene, *a, **kw: connect(bench._Unoccluded(), *a, **kw)
    try:
        unoccluded = render()
    finally:
        del integ.connect
    assert unoccluded["connection"] > before["connection"] * 1.01
    for key in ("emitter_hit", "nee", "light_tracing"):
        assert unoccluded[key] == before[key], key
    assert render() == before
