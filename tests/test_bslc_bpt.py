"""Tests of the ``bslc_bpt`` integrator (bsblc_mi/bslc_bpt.py): LVC-BPT plus backward stochastic
light culling at the first glossy eye vertex.

Oracles, none of them the integrator's own output alone:

* a scene without an eligible BSDF: ``lvc_bpt`` (the technique must vanish, bit for bit);
* culling on vs off, and the native vs the Dr.Jit backend: the same random numbers decide the
  same connections, so the images agree to float rounding [ALGORITHM.md 9.1, 9.5];
* convergence: region means against ``lvc_bpt`` (a different estimator of the same integral,
  ALGORITHM.md 6) and, slow, against Mitsuba's ``path`` [ALGORITHM.md 9.5], with replicas over
  seeds for the variance (tests/_stats.py);
* the adaptive ``c``: the measured accepted connections per eligible vertex.

Sizes are small (24 to 32 pixels square, a few passes) so the default tests stay under ~2.5
minutes on two shared cores; the long comparisons are ``slow``.
"""
import json
import os
import subprocess
import sys

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import bsblc_mi  # noqa: F401  (registers lvc_bpt and bslc_bpt)
from bsblc_mi import native
from bsblc_mi.bslc_bpt import BSLCBPTIntegrator

sys.path.insert(0, os.path.dirname(__file__))
import _stats  # noqa: E402  (tests/_stats.py: region-mean replicas and Welch tests)

EXAMPLES = os.path.join(os.path.dirname(__file__), os.pardir, "examples", "scenes")
GLOSSY = os.path.join(EXAMPLES, "glossy_caustic.xml")
CORNELL = os.path.join(EXAMPLES, "cornell_box.xml")

needs_native = pytest.mark.skipif(not native.available(), reason="native extension not built")

# A fixed c per roughness that accepts a few connections per eligible vertex at 32x32 (measured:
# the narrower lobe of alpha = 0.001 needs a much larger c for its tails to reach cached vertices).
FIXED_C = {0.01: 50.0, 0.001: 5000.0}


def render(scene, params: dict, seed: int = 0, spp: int = 4, kind: str = "bslc_bpt"):
    """One render; returns ``(image as float64 numpy, integrator)``."""
    integrator = mi.load_dict({"type": kind, **params})
    image = np.asarray(mi.render(scene, integrator=integrator, seed=seed, spp=spp), np.float64)
    return image, integrator


def assert_same_image(a: np.ndarray, b: np.ndarray, what: str, rel: float = 1e-5) -> None:
    """Equal to float rounding: the largest difference is tiny next to the image's scale (the
    same contributions, summed in a possibly different order)."""
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
    scale = max(float(np.abs(b).max()), 1e-30)
    diff = float(np.abs(a - b).max())
    assert diff <= rel * scale, f"{what}: max |diff| {diff:.3g} vs image max {scale:.3g}"


@pytest.fixture
def one_thread():
    """Runs the test on one Dr.Jit thread: the light vertex cache is filled with
    ``dr.scatter_inc`` (vertex_cache.py), whose slot order varies between runs when several
    threads append, which changes the uniform cache connections. Tests that compare two renders
    for something else (culling, backends, the technique vanishing) pin the order this way;
    test_same_seed_same_image checks determinism with the default threads."""
    threads = dr.thread_count()
    dr.set_thread_count(1)
    try:
        yield
    finally:
        dr.set_thread_count(threads)


@pytest.fixture(scope="module")
def glossy():
    """glossy_caustic.xml at 32x32 per roughness (loaded once per module)."""
    scenes = {}

    def get(alpha: float, res: int = 32):
        key = (alpha, res)
        if key not in scenes:
            scenes[key] = mi.load_file(GLOSSY, res=res, alpha=alpha, max_depth=8)
        return scenes[key]

    return get


def no_eligible_scene(anisotropic: bool = False) -> mi.Scene:
    """Diffuse, Beckmann, rough-dielectric (and, with ``anisotropic``, anisotropic GGX) surfaces:
    none has the isotropic GGX reflection lobe that ALGORITHM.md 3.4 bounds, so none is eligible
    [ALGORITHM.md 3.1]."""
    def rect(bsdf, to_world):
        return {"type": "rectangle", "to_world": to_world, "bsdf": bsdf}

    T = mi.ScalarTransform4f
    scene = {
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 45,
                   "to_world": T().look_at(origin=[0, 1.2, 3.5], target=[0, 0.4, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 24, "height": 24,
                            "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                   "sampler": {"type": "independent", "sample_count": 4}},
        "floor": rect({"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.7, 0.6, 0.5]}},
                      T().scale(3).rotate([1, 0, 0], -90)),
        "beckmann": rect({"type": "roughconductor", "distribution": "beckmann", "alpha": 0.05},
                         T().translate([0, 0.8, -1]).scale([1.5, 0.8, 1])),
        "plastic": {"type": "sphere", "center": [0.5, 0.35, 0.2], "radius": 0.35,
                    "bsdf": {"type": "roughplastic", "distribution": "beckmann", "alpha": 0.05}},
        "glass": {"type": "sphere", "center": [-0.4, 0.3, 0.5], "radius": 0.3,
                  "bsdf": {"type": "roughdielectric", "distribution": "ggx", "alpha": 0.05}},
        "light": {"type": "sphere", "center": [0.5, 2.2, 1.0], "radius": 0.15,
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 40.0}}},
        "point": {"type": "point", "position": [-1.0, 2.0, 1.0],
                  "intensity": {"type": "rgb", "value": 2.0}},
    }
    if anisotropic:
        scene["aniso"] = rect({"type": "roughconductor", "distribution": "ggx", "alpha_u": 0.03,
                               "alpha_v": 0.1},
                              T().translate([-1.2, 0.8, 0]).rotate([0, 1, 0], 90).scale([1, 0.8, 1]))
    return mi.load_dict(scene)


# ------------------------------------------------------------------------------------------------
# 1. Without an eligible BSDF the technique vanishes

@pytest.mark.parametrize("params", [{}, {"max_depth": 5, "light_paths": 2, "mis": "power"}],
                         ids=["default", "depth5_lp2_power"])
def test_no_eligible_bsdf_is_lvc_bpt(one_thread, params):
    scene = no_eligible_scene()
    bslc, integ = render(scene, params, seed=3, spp=3)
    lvc, _ = render(scene, params, seed=3, spp=3, kind="lvc_bpt")
    assert bslc.max() > 0
    np.testing.assert_array_equal(bslc, lvc)
    stats = integ.last_stats
    # No culling pass ran: nothing eligible, nothing traversed, nothing accepted.
    assert stats.get("eligible_vertices", 0) == 0
    assert stats.get("candidates", 0) == 0 and stats.get("accepted", 0) == 0
    assert stats.get("culling_s", 0.0) == 0.0
    # Not vacuous: another seed gives another image.
    other, _ = render(scene, params, seed=4, spp=3)
    assert not np.array_equal(other, bslc)


def test_anisotropic_ggx_is_not_eligible(one_thread):
    """An anisotropic GGX conductor has no proven bound yet [ALGORITHM.md 3.4]: not eligible."""
    scene = no_eligible_scene(anisotropic=True)
    bslc, integ = render(scene, {}, seed=3, spp=2)
    lvc, _ = render(scene, {}, seed=3, spp=2, kind="lvc_bpt")
    assert integ.last_stats.get("eligible_vertices", 0) == 0
    np.testing.assert_array_equal(bslc, lvc)


def test_roughness_above_alpha_max_is_not_eligible(one_thread):
    """The Cornell box's GGX sphere (alpha 0.5) is of an eligible kind but too rough for
    ``alpha_max = 0.2``: no vertex is eligible and the image is lvc_bpt's."""
    scene = mi.load_file(CORNELL, res=16, alpha=0.5, max_depth=6)
    bslc, integ = render(scene, {"alpha_max": 0.2}, seed=5, spp=2)
    lvc, _ = render(scene, {}, seed=5, spp=2, kind="lvc_bpt")
    assert integ.last_stats["eligible_vertices"] == 0
    assert integ.last_stats["accepted"] == 0
    assert_same_image(bslc, lvc, "alpha 0.5 > alpha_max")
    # With alpha_max above the roughness the same sphere is eligible.
    _, integ = render(scene, {"alpha_max": 0.6}, seed=5, spp=1)
    assert integ.last_stats["eligible_vertices"] > 0


# ------------------------------------------------------------------------------------------------
# 2, 3. Culling on/off and the two backends accept the same connections [ALGORITHM.md 9.1]

@pytest.mark.parametrize("alpha,lobe", [(0.01, "bound"), (0.001, "bound"), (0.01, "sel")])
def test_culling_off_gives_the_same_image(one_thread, glossy, alpha, lobe):
    scene = glossy(alpha)
    base = {"bslc_c": FIXED_C[alpha], "culling_backend": "drjit", "lobe": lobe}
    on, integ_on = render(scene, dict(base, culling=True), seed=11, spp=3)
    off, integ_off = render(scene, dict(base, culling=False), seed=11, spp=3)
    s_on, s_off = integ_on.last_stats, integ_off.last_stats
    assert s_on["accepted"] > s_on["eligible_vertices"]   # several connections per vertex
    for key in ("eligible_vertices", "candidates", "accepted"):
        assert s_on[key] == s_off[key], (key, s_on[key], s_off[key])
    assert_same_image(on, off, f"culling on/off, alpha {alpha}")


@needs_native
@pytest.mark.parametrize("lobe", ["bound", "true"])
def test_native_and_drjit_backends_agree(one_thread, glossy, lobe):
    scene = glossy(0.01)
    base = {"bslc_c": FIXED_C[0.01], "lobe": lobe}
    out = {}
    for backend in ("drjit", "native"):
        out[backend] = render(scene, dict(base, culling_backend=backend), seed=12, spp=3)
    (a, ia), (b, ib) = out["drjit"], out["native"]
    assert ia.last_stats["accepted"] > 0
    for key in ("eligible_vertices", "candidates", "accepted"):
        assert ia.last_stats[key] == ib.last_stats[key], (key, ia.last_stats[key], ib.last_stats[key])
    assert_same_image(a, b, f"native vs drjit, lobe {lobe}")


# ------------------------------------------------------------------------------------------------
# 7. Determinism

@pytest.mark.parametrize("backend", ["drjit", pytest.param("native", marks=needs_native)])
def test_same_seed_same_image(glossy, backend):
    """With the default thread count (several renders: a race shows up only in some runs)."""
    scene = glossy(0.01)
    params = {"culling_backend": backend}
    a, ia = render(scene, params, seed=21, spp=1)
    for _ in range(4):
        b, ib = render(scene, params, seed=21, spp=1)
        assert ia.last_stats["accepted"] == ib.last_stats["accepted"] > 0
        np.testing.assert_array_equal(a, b)
    c, _ = render(scene, params, seed=22, spp=1)
    assert not np.array_equal(a, c)


def test_frozen_eye_kernel_matches_traced(glossy):
    """The frozen eye kernel (dr.freeze) takes the technique's arrays as state: with the
    automatic c, which changes every pass, its replays give the bits of traced kernels."""
    scene = glossy(0.01)
    integ = mi.load_dict({"type": "bslc_bpt"})
    a = np.asarray(mi.render(scene, integrator=integ, seed=4, spp=4))
    assert integ._frozen["eye_subpaths"].frozen.n_recordings >= 1
    with dr.scoped_set_flag(dr.JitFlag.KernelFreezing, False):
        b = np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "bslc_bpt"}), seed=4,
                                 spp=4))
    assert integ.last_stats["accepted"] > 0
    np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------------------------------------------
# 9. Strategy images

def test_strategy_images_include_bslc_and_add_up(one_thread, glossy):
    scene = glossy(0.01)
    image, integ = render(scene, {"strategy_images": True}, seed=31, spp=3)
    images = {k: np.asarray(v, np.float64) for k, v in integ.strategy_images.items()}
    assert set(images) == {"emitter_hit", "nee", "connection", "light_tracing", "bslc"}
    total = sum(images.values())
    np.testing.assert_allclose(total, image, rtol=1e-5, atol=1e-6 * np.abs(image).max())
    # The roulette carries most of the light of the glossy wall's band that reflects the floor
    # (the talk's point); elsewhere it adds nothing.
    band = slice(12, 20)
    assert images["bslc"][band].sum() > 0.25 * image[band].sum()
    assert images["bslc"][24:].sum() < 0.05 * image[24:].sum()
    # The same image as without strategy images (the split changes only the summation order).
    plain, _ = render(scene, {}, seed=31, spp=3)
    assert_same_image(image, plain, "strategy_images on/off")


# ------------------------------------------------------------------------------------------------
# 5. Parameters

def make(**params) -> BSLCBPTIntegrator:
    props = mi.Properties("bslc_bpt")
    for key, value in params.items():
        props[key] = value
    return BSLCBPTIntegrator(props)


@pytest.mark.parametrize("key,value", [
    ("alpha_max", 0.0), ("alpha_max", -0.1), ("alpha_max", 1.5), ("alpha_max", float("nan")),
    ("bslc_c", -1.0), ("bslc_c", float("inf")), ("bslc_c", float("nan")),
    ("bslc_connections", 0.0), ("bslc_connections", -2.0), ("bslc_connections", float("inf")),
    ("lobe", "squared"), ("lobe", "Bound"),
    ("culling_backend", "cuda"), ("culling_backend", ""),
    ("leaf_size", 0), ("leaf_size", -3), ("leaf_size", 2.5), ("leaf_size", True),
])
def test_invalid_parameter_names_the_key(key, value):
    with pytest.raises(ValueError, match=f"'{key}'"):
        make(**{key: value})
    # Through Mitsuba's loader the message still names the key.
    with pytest.raises(Exception, match=f"'{key}'"):
        mi.load_dict({"type": "bslc_bpt", key: value})


def test_valid_parameters_and_defaults():
    integ = make()
    p = integ.params()
    assert (p["alpha_max"], p["bslc_c"], p["bslc_connections"], p["lobe"], p["culling"],
            p["culling_backend"], p["leaf_size"]) == (0.2, 0.0, 8.0, "bound", True, "auto", 4)
    integ = make(alpha_max=1.0, bslc_c=2.5, bslc_connections=0.5, lobe="true", culling=False,
                 culling_backend="native", leaf_size=1)
    assert integ.params()["culling_backend"] == "native" and integ.params()["leaf_size"] == 1
    assert integ.strategies()[-1] == "bslc"


@pytest.mark.skip(reason="culling_backend='native' under a cuda variant: no CUDA device here")
def test_native_backend_rejected_on_cuda():
    pass


# ------------------------------------------------------------------------------------------------
# 6. The variance constant c [ALGORITHM.md 5]

@pytest.mark.parametrize("alpha,k", [(0.01, 2.0), (0.001, 8.0)])
def test_adaptive_c_reaches_the_target(glossy, alpha, k):
    """Passes 5..8 of an 8-pass render (same seed: the first 4 passes replay a 4-pass render)
    accept about ``bslc_connections`` per eligible vertex."""
    scene = glossy(alpha, res=24)
    params = {"bslc_connections": k}
    _, first = render(scene, params, seed=41, spp=4)
    _, both = render(scene, params, seed=41, spp=8)
    s4, s8 = first.last_stats, both.last_stats
    accepted = s8["accepted"] - s4["accepted"]
    eligible = s8["eligible_vertices"] - s4["eligible_vertices"]
    assert eligible > 100
    ratio = accepted / eligible
    assert k / 2 <= ratio <= 2 * k, (ratio, k, s8["bslc_c"])
    assert s8["bslc_c"] != s4["bslc_c"] or ratio == pytest.approx(k, rel=0.5)


def test_fixed_c_is_reported_and_kept(glossy):
    scene = glossy(0.01, res=24)
    _, integ = render(scene, {"bslc_c": 7.5}, seed=42, spp=3)
    assert integ.last_stats["bslc_c"] == 7.5
    # A fixed c does not adapt: accepted connections grow with c (not toward a target).
    _, integ2 = render(scene, {"bslc_c": 75.0}, seed=42, spp=3)
    assert integ2.last_stats["bslc_c"] == 75.0
    assert integ2.last_stats["accepted"] > 3 * integ.last_stats["accepted"] > 0


# ------------------------------------------------------------------------------------------------
# 4. Convergence to independent estimators [ALGORITHM.md 9.5]

# The noise guard of the glossy-band comparison (largest relative bias it must be able to see).
# At alpha = 0.01 bslc_bpt's band is heavy-tailed (a few pixels carry fireflies of ~50x the
# mean in one replica): with 384 passes the band detects ~45 % (measured), the image ~25 %.
BAND_DETECTABLE = {0.2: 0.25, 0.05: 0.25, 0.01: 0.5}


def converge_vs_lvc(scene, params: dict, bslc_reps, lvc_reps, name: str,
                    band_detectable: float = 0.25) -> None:
    """Region means of ``bslc_bpt`` replicas against ``lvc_bpt`` replicas (different seeds, so the
    two sets are independent): the whole image in 2x2 blocks, and the band of the glossy wall
    that reflects the floor (where the roulette carries the light) in 2 blocks.

    Args:
        bslc_reps, lvc_reps: ``(replicas, passes per replica)``; lvc_bpt's passes are ~5x
            cheaper and noisier on the glossy wall, so it gets more.
    """
    (k_b, spp_b), (k_l, spp_l) = bslc_reps, lvc_reps
    if mi.is_spectral:  # one wavelength sample per pass (lvc_bpt.py): 4x the passes
        spp_b, spp_l = 4 * spp_b, 4 * spp_l
    lvc_params = {k: v for k, v in params.items() if k in ("mis", "max_depth")}
    bslc = mi.load_dict({"type": "bslc_bpt", **params})
    test = _stats.render_replicas(scene, bslc, k_b, spp_b, seed=0)
    assert bslc.last_stats["accepted"] > bslc.last_stats["eligible_vertices"] > 0  # not vacuous
    ref = _stats.render_replicas(scene, mi.load_dict({"type": "lvc_bpt", **lvc_params}),
                                 k_l, spp_l, seed=10_000)
    res = test.shape[1]
    _stats.assert_regions_agree(test, ref, name + " (image)", blocks=(2, 2),
                                max_detectable_rel=0.25)
    band = slice(3 * res // 8, 5 * res // 8)
    _stats.assert_regions_agree(test[:, band], ref[:, band], name + " (glossy band)",
                                blocks=(1, 2), max_detectable_rel=band_detectable)


@pytest.mark.parametrize("alpha,bslc_reps", [(0.2, (24, 6)), (0.05, (16, 4))])
def test_converges_to_lvc_bpt(glossy, alpha, bslc_reps):
    """32x32, lvc_bpt 16 x 16 passes (~20 s each on 2 loaded cores). At alpha = alpha_max = 0.2
    lvc_bpt's uniform connections are a low-noise reference, so the test is sensitive to the MIS
    patches [ALGORITHM.md 6]: dropping patch 1 (13 % bias) or patch 2 (7 % in a block) fails it,
    dropping patch 3 (~6 % on the glossy band) fails it only just (measured by monkeypatching)."""
    converge_vs_lvc(glossy(alpha), {}, bslc_reps, (16, 16), f"bslc vs lvc, alpha {alpha}")


@pytest.mark.slow
def test_converges_to_lvc_bpt_sharp(glossy):
    """alpha = 0.01: lvc_bpt's uniform connections rarely hit the lobe, so it needs many passes."""
    converge_vs_lvc(glossy(0.01), {}, (24, 16), (32, 64), "bslc vs lvc, alpha 0.01",
                    BAND_DETECTABLE[0.01])


@pytest.mark.slow
@pytest.mark.parametrize("alpha", [0.05, 0.01])
@pytest.mark.parametrize("params", [{"lobe": "true"}, {"mis": "power"},
                                    {"lobe": "true", "mis": "power", "culling_backend": "native"}],
                         ids=["true", "power", "true_power_native"])
def test_converges_to_lvc_bpt_variants(glossy, alpha, params):
    if params.get("culling_backend") == "native" and not native.available():
        pytest.skip("native extension not built")
    converge_vs_lvc(glossy(alpha), params, (24, 16), (32, 64), f"bslc {params} vs lvc, {alpha}",
                    BAND_DETECTABLE[alpha])


@pytest.mark.slow
@pytest.mark.parametrize("alpha", [0.05, 0.01])
def test_converges_to_mitsuba_path(glossy, alpha):
    """Mitsuba's ``path`` with the same ``max_depth`` (the scene's integrator) is an independent
    implementation; it finds the reflected caustic only by hitting the small light, so it needs
    many samples."""
    scene = glossy(alpha)
    test = _stats.render_replicas(scene, mi.load_dict({"type": "bslc_bpt"}), 16, 32, seed=0)
    ref = _stats.render_replicas(scene, scene.integrator(), 16, 2048, seed=20_000)
    _stats.assert_regions_agree(test, ref, f"bslc vs path, alpha {alpha}", blocks=(2, 2),
                                max_detectable_rel=0.25)
    band = slice(12, 20)
    _stats.assert_regions_agree(test[:, band], ref[:, band], f"bslc vs path, alpha {alpha} "
                                "(glossy band)", blocks=(1, 2),
                                max_detectable_rel=BAND_DETECTABLE[alpha])


# ------------------------------------------------------------------------------------------------
# 8. Spectral variant (in a subprocess: conftest.py sets llvm_ad_rgb for this process)

SPECTRAL_SCRIPT = '''
import json, sys
import mitsuba as mi
mi.set_variant("llvm_ad_spectral")
import numpy as np
import bsblc_mi
sys.path.insert(0, {tests!r})
import _stats
scene = mi.load_file({scene!r}, res=16, alpha=0.05, max_depth=6)
bslc = mi.load_dict({{"type": "bslc_bpt"}})
image = np.asarray(mi.render(scene, integrator=bslc, seed=1, spp=1))
smoke = dict(shape=list(image.shape), finite=bool(np.all(np.isfinite(image))),
             mean=float(image.mean()), accepted=int(bslc.last_stats["accepted"]),
             eligible=int(bslc.last_stats["eligible_vertices"]))
# Same spp on both sides: the passes' wavelengths are the same set (lvc_bpt.py stratifies them
# over the passes), so the two estimate the same quantity.
test = _stats.render_replicas(scene, bslc, {k_b}, {spp}, seed=0)
ref = _stats.render_replicas(scene, mi.load_dict({{"type": "lvc_bpt"}}), {k_l}, {spp}, seed=10000)
cmp = _stats.compare_regions(test, ref, blocks=(2, 2))
print(json.dumps(dict(smoke=smoke, passed=cmp.passed, detectable=cmp.min_detectable_rel,
                      report=cmp.report())))
'''


@pytest.mark.slow  # statistical image test, about 30 s
def test_spectral_variant_smoke_and_agreement():
    # 16 passes per replica: a pass shares one wavelength sample, so colour noise falls with
    # the passes of a replica (8 replicas of 4 passes could only detect a 74 % bias).
    script = SPECTRAL_SCRIPT.format(tests=os.path.dirname(os.path.abspath(__file__)),
                                    scene=os.path.abspath(GLOSSY), k_b=16, k_l=16, spp=16)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    smoke = out["smoke"]
    assert smoke["shape"] == [16, 16, 3] and smoke["finite"] and smoke["mean"] > 0
    assert smoke["eligible"] > 0 and smoke["accepted"] > 0
    assert out["passed"], out["report"]
    assert out["detectable"] < 0.25, out["report"]



HIDDEN_EMITTERS_SCRIPT = """
import sys
import mitsuba as mi
mi.set_variant({variant!r})
import numpy as np
import bsblc_mi
scene = mi.load_file({scene!r}, res=16, alpha=0.05, max_depth=6)
bslc = mi.load_dict({{"type": "bslc_bpt", "hide_emitters": True}})
image = np.asarray(mi.render(scene, integrator=bslc, seed=1, spp=3))
assert np.all(np.isfinite(image)) and image.mean() > 0, image.mean()
assert bslc.last_stats["accepted"] > 0, bslc.last_stats
print("ok")
"""


@pytest.mark.parametrize("variant", ["llvm_ad_rgb", "llvm_ad_spectral"])
def test_hidden_emitters_render_in_every_variant(variant):
    """bslc_bpt with hide_emitters (in a subprocess per variant). In spectral variants the
    restart of camera rays behind hidden emitters widened the pass's shared wavelengths, which
    the eye kernel returns, to one per pixel, and the roulette's BSDF calls failed ("incompatible
    sizes")."""
    script = HIDDEN_EMITTERS_SCRIPT.format(variant=variant, scene=os.path.abspath(GLOSSY))
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stderr[-4000:]


def test_render_without_spp_uses_the_scenes_sample_count():
    """The automatic c's pilot renders a few passes of its own; the render after it used their
    count instead of the sensor's, once render(spp=...) set the sampler's count as Mitsuba's
    integrators do. The sampler keeps the scene's count."""
    scene = mi.load_file(GLOSSY, res=8, alpha=0.01, max_depth=8, spp=7)
    integ = mi.load_dict({"type": "bslc_bpt"})
    mi.render(scene, integrator=integ, seed=1)
    assert integ.last_stats["passes"] == 7
    assert scene.sensors()[0].sampler().sample_count() == 7
