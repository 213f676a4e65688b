"""Validation of the lvc_bpt integrator [ALGORITHM.md 1, 9.5].

Images are compared with independent references by region means over independent replicas
(tests/_stats.py): Mitsuba's ``path`` (area and infinite lights), ``ptracer`` (delta lights; the
camera sees only non-delta surfaces), and analytic furnaces. Each of the single-technique debug
modes must be unbiased by itself; strategy images must add up to the image; the parameters are
validated; the same seed gives the same image.
"""
import json
import os
import subprocess
import sys

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import bsblc_mi  # noqa: F401  (registers lvc_bpt)
from bsblc_mi import lvc_bpt as lvc_bpt_module
from bsblc_mi.lvc_bpt import LVCBPTIntegrator

from _stats import (assert_regions_agree, diffuse_box, load_integrator, open_ground,
                    render_replicas)

HERE = os.path.dirname(os.path.abspath(__file__))
SCENES = os.path.join(HERE, os.pardir, "examples", "scenes")
RES = 32
DEPTH = 5
REPLICAS = 16          # independent images per integrator (more replicas: more t-test dof)
SPP = 16               # lvc_bpt passes per image
REF_SPP = 256          # the references are cheaper per sample: make their noise small


def example(name: str, **defines) -> mi.Scene:
    return mi.load_file(os.path.join(SCENES, f"{name}.xml"), res=RES, spp=SPP,
                        max_depth=DEPTH, **defines)


def compare(scene: mi.Scene, reference: str, name: str, ref_params=None,
            max_detectable_rel: float = 0.05, spp: int = SPP, ref_spp: int = REF_SPP,
            **params):
    """lvc_bpt vs a Mitsuba integrator at the same max_depth, region means over replicas."""
    params.setdefault("max_depth", DEPTH)
    ref_params = dict(ref_params or {}, max_depth=params["max_depth"])
    if "hide_emitters" in params:
        ref_params.setdefault("hide_emitters", params["hide_emitters"])
    test = render_replicas(scene, load_integrator("lvc_bpt", **params), REPLICAS, spp, seed=0)
    ref = render_replicas(scene, load_integrator(reference, **ref_params), REPLICAS, ref_spp,
                          seed=10_000)
    return assert_regions_agree(test, ref, name, max_detectable_rel=max_detectable_rel)


# --- convergence to Mitsuba's integrators -------------------------------------------------
def test_cornell_box_matches_path():
    compare(example("cornell_box"), "path", "cornell_box", hide_emitters=True)


@pytest.mark.parametrize("max_depth", [1, 2])
def test_shortest_depths_match_path(max_depth):
    """max_depth 1 shows emitters only (it raised in the eye kernel), 2 direct light, as in
    Mitsuba's path."""
    compare(mi.load_dict(diffuse_box(res=RES, spp=SPP, light_size=0.5)), "path",
            f"max_depth_{max_depth}", max_depth=max_depth)


def test_memory_budget_limits_light_paths_and_stays_unbiased():
    """A tiny memory_budget_mb traces fewer light paths than pixels; the image still converges
    to Mitsuba's path (the techniques' counts enter the MIS weights and light tracing)."""
    scene = example("cornell_box")
    integ = load_integrator("lvc_bpt", max_depth=DEPTH, hide_emitters=True, memory_budget_mb=0.05)
    mi.render(scene, integrator=integ, spp=2, seed=3)
    assert 0 < integ.last_stats["light_paths_per_pass"] < RES * RES
    compare(scene, "path", "cornell_box_budget", hide_emitters=True, memory_budget_mb=0.05)


def test_fewer_light_paths_than_pixels_stay_unbiased():
    """light_paths below 1 traces round(pixels * light_paths) light subpaths a pass; the image
    still converges to Mitsuba's path (the counts enter the MIS weights and light tracing)."""
    scene = example("cornell_box")
    integ = load_integrator("lvc_bpt", max_depth=DEPTH, light_paths=0.3)
    mi.render(scene, integrator=integ, spp=1, seed=3)
    assert integ.last_stats["light_paths_per_pass"] == round(RES * RES * 0.3)
    assert integ.params()["light_paths"] == 0.3
    compare(scene, "path", "cornell_box_light_paths_0.3", hide_emitters=True, light_paths=0.3)


def test_budget_limited_light_path_count_stays_while_it_fits():
    """The light-path count is a key of the frozen kernels' recordings: where memory_budget_mb
    limits it, a pass keeps the last pass's count while that fits the budget and uses at least
    3/4 of it, instead of following the noise of the cache size (the light kernel recorded up
    to 11 times in 8 renders), and gets a smaller one when the cache would exceed the budget."""
    integ = load_integrator("lvc_bpt", max_depth=DEPTH, memory_budget_mb=0.5)
    n_pixels = 512 * 512
    integ._cache_guess = 3.0
    first = integ.light_path_count(n_pixels)
    assert 0 < first < n_pixels
    integ._cache_guess = 3.0 / 1.2  # a smaller cache: the count stays
    assert integ.light_path_count(n_pixels) == first
    integ._cache_guess = 3.0 / 2.0  # the count would use less than 3/4 of the budget
    assert integ.light_path_count(n_pixels) > first
    integ._cache_guess = 3.0 * 1.2  # the cache would exceed the budget
    smaller = integ.light_path_count(n_pixels)
    assert smaller < first
    integ._cache_guess = 3.0 * 1.1
    assert integ.light_path_count(n_pixels) == smaller
    integ._cache_guess = 0.01  # the budget no longer limits
    assert integ.light_path_count(n_pixels) == n_pixels


@pytest.mark.slow
def test_glass_ggx_matches_path():
    compare(example("glass_ggx"), "path", "glass_ggx", hide_emitters=True,
            max_detectable_rel=0.08)


@pytest.mark.slow
def test_point_light_matches_ptracer():
    compare(example("point_light"), "ptracer", "point_light")


@pytest.fixture(scope="module")
def box_scene():
    """Diffuse box with an occluder (visibility matters for the weights) and a large light."""
    return mi.load_dict(diffuse_box(res=RES, spp=SPP, light_size=0.5))


@pytest.mark.slow
def test_diffuse_box_matches_path(box_scene):
    compare(box_scene, "path", "diffuse_box", hide_emitters=True)


def textured_light_box() -> mi.Scene:
    """The diffuse box lit by an area light with a bitmap radiance (texels 200x apart)."""
    texels = np.full((8, 8, 3), 0.05, dtype=np.float32)  # in [0, 1]: spectral upsampling
    texels[:4, :4] = 1.0
    texels[6:, 2:5] = 0.005
    scene = diffuse_box(res=RES, spp=SPP, light_size=0.5)
    scene["light"]["emitter"]["radiance"] = {"type": "bitmap", "bitmap": mi.Bitmap(texels)}
    return mi.load_dict(scene)


def test_textured_light_matches_path():
    """A textured light's NEE density depends on the light point's uv: the light subpath's
    first hit asked it for uv (0, 0) (+13% here before the fix); its emission density is the
    texture's too (emitters.py, _textured_area_pdf)."""
    compare(textured_light_box(), "path", "textured_light", hide_emitters=True)


def test_textured_light_renders_with_kernels_that_cannot_be_frozen():
    """Dr.Jit 1.5 cannot record the light kernel of a textured light (a virtual call whose
    object it does not find): that kernel is traced every pass instead, with the same image
    as with freezing off (the render failed before)."""
    scene = textured_light_box()
    integ = load_integrator("lvc_bpt", max_depth=DEPTH)
    frozen = np.asarray(mi.render(scene, integrator=integ, spp=3, seed=2))
    assert any(kernel.traced for kernel in integ._frozen.values())
    with dr.scoped_set_flag(dr.JitFlag.KernelFreezing, False):
        traced = np.asarray(mi.render(scene, integrator=load_integrator("lvc_bpt",
                                                                          max_depth=DEPTH),
                                      spp=3, seed=2))
    np.testing.assert_array_equal(frozen, traced)


def test_thin_lens_camera_matches_path():
    """A thin lens (aperture radius 0.2, focused at 3): light tracing samples its aperture."""
    scene = diffuse_box(res=RES, spp=SPP, light_size=0.5)
    scene["sensor"].update({"type": "thinlens", "aperture_radius": 0.2, "focus_distance": 3.0})
    compare(mi.load_dict(scene), "path", "thin_lens", hide_emitters=True)


def test_thin_lens_aperture_sample_gives_the_camera_rays_lens_point():
    """The eye pass evaluates the first hit's camera density with the camera ray's own aperture
    sample (lvc_bpt.eye_subpaths): Mitsuba's thin lens maps it to the same lens point in
    sample_ray and sample_direction. At the aperture centre instead, the importance differed
    by up to 4% and was 0 for some first hits (measured)."""
    cam = mi.load_dict({"type": "thinlens", "aperture_radius": 0.5, "focus_distance": 3.0,
                        "near_clip": 1e-4,
                        "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 4],
                                                                   target=[0, 0, 0], up=[0, 1, 0]),
                        "film": {"type": "hdrfilm", "width": 32, "height": 32}})
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0, 1000)
    pos, aperture = sampler.next_2d(), sampler.next_2d()
    ray, _ = cam.sample_ray(0.0, 0.5, pos, aperture)
    it = dr.zeros(mi.Interaction3f, 1000)
    it.p = ray(3.5)
    ds, importance = cam.sample_direction(it, aperture)
    assert float(dr.max(dr.norm(ds.p - ray.o))[0]) < 1e-3  # ray.o: near_clip along the ray
    assert bool(dr.all(importance[0] > 0))


@pytest.mark.parametrize("sensor", [
    {"type": "orthographic"},
    {"type": "radiancemeter", "origin": [0, 0, 3.9], "direction": [0, 0, -1]}])
def test_sensor_without_point_sampling_is_rejected(sensor):
    from bsblc_mi.support import UnsupportedSensorError
    scene = diffuse_box(res=8, spp=1)
    film = scene["sensor"]["film"]
    if sensor["type"] == "radiancemeter":
        film = dict(film, width=1, height=1)
    scene["sensor"] = dict(sensor, film=film)
    integ = load_integrator("lvc_bpt")
    with pytest.raises(UnsupportedSensorError, match="is not supported.*perspective, thinlens"):
        integ.render(mi.load_dict(scene), seed=0, spp=1)


@pytest.mark.parametrize("where", ["sensor", "shape"])
def test_scene_with_a_medium_is_rejected(where):
    from bsblc_mi.support import UnsupportedSceneError
    scene = diffuse_box(res=8, spp=1)
    fog = {"type": "homogeneous", "sigma_t": 1.0, "albedo": 0.5}
    if where == "sensor":
        scene["sensor"]["medium"] = fog
    else:
        scene["ball"] = {"type": "sphere", "radius": 0.2, "interior": fog,
                         "bsdf": {"type": "null"}}
    with pytest.raises(UnsupportedSceneError, match="participating medium.*volpath"):
        load_integrator("lvc_bpt").render(mi.load_dict(scene), seed=0, spp=1)


def _frame_perturbing_bsdfs():
    white = {"type": "diffuse"}
    height = {"type": "bitmap", "bitmap": mi.Bitmap(np.full((4, 4, 1), 0.5, np.float32)),
              "raw": True}
    normals = {"type": "bitmap", "bitmap": mi.Bitmap(np.full((4, 4, 3), 0.5, np.float32)),
               "raw": True}
    bump = {"type": "bumpmap", "arbitrary": height, "bsdf": white}
    normal = {"type": "normalmap", "normalmap": normals, "bsdf": white}
    return {"bumpmap": bump, "normalmap": normal,
            "twosided bumpmap": {"type": "twosided", "bsdf": bump},
            "blend with a normal map": {"type": "blendbsdf", "weight": 0.5,
                                        "bsdf_0": white, "bsdf_1": normal}}


@pytest.mark.parametrize("case", list(_frame_perturbing_bsdfs()))
def test_bump_and_normal_maps_get_the_cache_layout_with_derivatives(case):
    """A scene with a bump or normal map, also nested, caches the uv derivatives those BSDFs
    read (128 bytes per vertex in RGB); other scenes keep the 112-byte record."""
    from bsblc_mi.vertex_cache import LightVerticesWithDerivatives, bytes_per_vertex
    scene = diffuse_box(res=8, spp=1)
    integ = load_integrator("lvc_bpt")
    integ.render(mi.load_dict(scene), seed=0, spp=1)
    assert integ.last_stats["bytes_per_cached_vertex"] == bytes_per_vertex() == 112
    scene["floor"]["bsdf"] = _frame_perturbing_bsdfs()[case]
    integ.render(mi.load_dict(scene), seed=0, spp=1)
    assert integ.last_stats["bytes_per_cached_vertex"] == \
        bytes_per_vertex(LightVerticesWithDerivatives) == (144 if mi.is_spectral else 128)
    assert integ.last_stats["cache_vertices"] > 0


def bump_mapped_box(kind: str, flip: bool = False) -> mi.Scene:
    """The diffuse box with a random height field (``bumpmap``, strong slopes) or a wavy normal
    map (``normalmap``) on floor, back wall and ceiling, or with a bump-mapped glass ball
    (``glass``: the delta refraction of light subpaths about the perturbed normal). ``flip``:
    Mitsuba's default ``flip_invalid_normals``, which makes these BSDFs non-reciprocal."""
    rng = np.random.default_rng(0)
    scene = diffuse_box(res=RES, spp=SPP, light_size=0.5)
    white = scene["floor"]["bsdf"]
    if kind == "normalmap":
        n = np.zeros((16, 16, 3), np.float32)
        n[..., 0] = 0.4 * np.sin(np.arange(16) / 2.0)[None, :]
        n[..., 2] = 1.0
        n /= np.linalg.norm(n, axis=2, keepdims=True)
        texture = {"type": "bitmap", "bitmap": mi.Bitmap(n * 0.5 + 0.5), "raw": True}
        bsdf = {"type": "normalmap", "normalmap": texture, "bsdf": white}
    else:
        heights = {"type": "bitmap", "raw": True,
                   "bitmap": mi.Bitmap(rng.random((16, 16, 1)).astype(np.float32))}
        bsdf = {"type": "bumpmap", "arbitrary": heights, "scale": 0.5, "bsdf": white}
    bsdf["flip_invalid_normals"] = flip
    if kind == "glass":
        scene["ball"] = {"type": "sphere", "center": [0, -0.5, 0], "radius": 0.45,
                         "bsdf": dict(bsdf, scale=0.3, bsdf={"type": "dielectric"})}
    else:
        for wall in ("floor", "back", "ceiling"):
            scene[wall]["bsdf"] = bsdf
    return mi.load_dict(scene)


@pytest.mark.parametrize("kind", ["bumpmap", "normalmap", "glass"])
def test_bump_and_normal_maps_match_path(kind):
    """Without the uv derivatives in the cache a bump-mapped box rendered 25% too dark, and
    with them but the importance-mode value corrected with the unperturbed shading normal
    still 7% too bright (adjoint_eval)."""
    compare(bump_mapped_box(kind), "path", f"frame_{kind}", hide_emitters=True)


def test_bump_map_that_flips_normals_stays_close_to_path():
    """Mitsuba's default flip makes the BSDF non-reciprocal (support.is_reciprocal_in_support);
    with MIS the image still agrees with path at this test's sensitivity (measured: -0.15%,
    up to 2% in parts; Mitsuba's own ptracer +7%)."""
    compare(bump_mapped_box("bumpmap", flip=True), "path", "frame_bumpmap_flip",
            hide_emitters=True)


def test_non_reciprocal_bump_maps_are_found_and_named():
    from bsblc_mi.support import is_reciprocal_in_support, non_reciprocal_warnings
    for kind in ("bumpmap", "normalmap", "glass"):
        for flip in (False, True):
            scene = bump_mapped_box(kind, flip)
            bsdfs = [s.bsdf() for s in scene.shapes() if s.bsdf().class_name() != "SmoothDiffuse"]
            assert bsdfs and all(is_reciprocal_in_support(b) != flip for b in bsdfs), (kind, flip)
            messages = non_reciprocal_warnings(scene, "lvc_bpt")
            assert bool(messages) == flip
            assert all("flip_invalid_normals=false" in m for m in messages)
    for plain in ({"type": "diffuse"}, {"type": "dielectric"}, {"type": "roughplastic"},
                  {"type": "conductor"}, {"type": "thindielectric"}):
        assert is_reciprocal_in_support(mi.load_dict(plain)), plain


@pytest.mark.parametrize("kind", ["independent", "stratified", "multijitter"])
def test_a_sensor_sampler_other_than_independent_is_named(kind):
    """Each pass takes one sample per pixel from the integrators' own independent sampler: a
    stratified sampler's type would be silently ignored, so a warning names it."""
    from bsblc_mi.support import sampler_warnings
    scene_dict = diffuse_box(res=8, spp=4)
    scene_dict["sensor"]["sampler"] = {"type": kind, "sample_count": 4}
    messages = sampler_warnings(mi.load_dict(scene_dict).sensors()[0], "lvc_bpt")
    assert bool(messages) == (kind != "independent")
    assert all("sample count only" in m and "Sampler" in m for m in messages)


@pytest.mark.parametrize("bsdf", [
    {"type": "diffuse"}, {"type": "roughdielectric", "alpha": 0.3},
    {"type": "roughplastic", "alpha": 0.2},
    {"type": "principled", "roughness": 0.4, "metallic": 0.3, "spec_trans": 0.5},
    {"type": "twosided", "bsdf": {"type": "roughconductor", "alpha": 0.2}},
    {"type": "blendbsdf", "weight": 0.4, "bsdf_0": {"type": "diffuse"},
     "bsdf_1": {"type": "roughdielectric", "alpha": 0.1}},
    {"type": "roughconductor", "alpha_u": 0.05, "alpha_v": 0.4}], ids=lambda b: b["type"])
def test_adjoint_is_the_importance_mode_value_with_the_shading_normal_correction(bsdf):
    """Where the BSDF's shading normal is the interaction's, adjoint_eval (the radiance-mode
    BSDF of the reversed pair) equals Mitsuba's importance-mode value times Veach's
    shading-normal correction |n_s.wi n_g.wo| / |n_s.wo n_g.wi| [Veach 1997, 5.3], and its
    density is the reverse density; shading and geometric normals differ here, and the
    directions cover both sides."""
    from bsblc_mi.bsdf_calls import reverse_pdf
    from bsblc_mi.lvc_bpt import adjoint_eval
    n = 4096
    rng = mi.PCG32(n, 5)

    def direction():
        return dr.normalize(mi.Vector3f(*[rng.next_float32() * 2 - 1 for _ in range(3)]))

    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.n = mi.Normal3f(dr.normalize(mi.Vector3f(0.1, 0, 1)))
    si.sh_frame = mi.Frame3f(dr.normalize(mi.Vector3f(0, 0.1, 1)))
    if mi.is_spectral:
        si.wavelengths = dr.full(mi.Spectrum, 550.0, n)
    si.wi = si.to_local(direction())
    wo_world = direction()
    wo = si.to_local(wo_world)
    b = mi.load_dict(bsdf)
    value, pdf_rev = adjoint_eval(b, si, wo, wo_world, True)
    ng_wi, ng_wo = dr.dot(si.n, si.to_world(si.wi)), dr.dot(si.n, wo_world)
    consistent = (ng_wi * si.wi.z > 0) & (ng_wo * wo.z > 0)
    veach = dr.select(consistent, dr.abs(si.wi.z * ng_wo) / dr.abs(wo.z * ng_wi), 0.0)
    expected = b.eval(mi.BSDFContext(mi.TransportMode.Importance), si, wo) * veach
    value, expected = np.asarray(value), np.asarray(expected)
    assert (expected > 0).any()
    err = np.abs(value - expected) / np.maximum(np.abs(expected), 1e-3 * expected.max())
    assert err.max() < 2e-3
    expected_pdf = reverse_pdf(b, mi.BSDFContext(mi.TransportMode.Importance), si, wo, True)
    assert np.allclose(np.asarray(pdf_rev), np.asarray(expected_pdf), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("bsdf", [{"type": "dielectric", "int_ior": 1.5}, {"type": "conductor"},
                                  {"type": "thindielectric"}, {"type": "plastic"}],
                         ids=lambda b: b["type"])
def test_delta_adjoint_factor_is_the_shading_normal_correction(bsdf):
    """For a delta lobe about the interaction's own shading normal the factor (which finds the
    lobe's normal from the sampled pair) is Veach's correction."""
    from bsblc_mi.lvc_bpt import delta_adjoint_factor
    n = 4096
    rng = mi.PCG32(n, 3)
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.n = mi.Normal3f(dr.normalize(mi.Vector3f(0.1, 0, 1)))
    si.sh_frame = mi.Frame3f(dr.normalize(mi.Vector3f(0, 0.1, 1)))
    wi = dr.normalize(mi.Vector3f(*[rng.next_float32() * 2 - 1 for _ in range(3)]))
    si.wi = si.to_local(wi)
    b = mi.load_dict(bsdf)
    bs, _ = b.sample(mi.BSDFContext(mi.TransportMode.Importance), si, rng.next_float32(),
                     mi.Point2f(rng.next_float32(), rng.next_float32()))
    # (| zeros: a conductor's sample type and density are width-1 literals)
    delta = np.asarray(mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta) & (bs.pdf > 0)) \
        | np.zeros(n, bool)
    wo_world = si.to_world(bs.wo)
    ng_wi, ng_wo = dr.dot(si.n, wi), dr.dot(si.n, wo_world)
    consistent = (ng_wi * si.wi.z > 0) & (ng_wo * bs.wo.z > 0)
    veach = dr.select(consistent, dr.abs(si.wi.z * ng_wo) / dr.abs(bs.wo.z * ng_wi), 0.0)
    got = np.asarray(delta_adjoint_factor(si, bs, wo_world))[delta]
    assert delta.sum() > 200
    assert np.allclose(got, np.asarray(veach)[delta], rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_light_tracing_alone_is_unbiased_on_a_bump_map():
    """Light tracing alone (no MIS to hide it) carries the adjoint of a bump-mapped BSDF,
    whose shading normal Mitsuba keeps inside the BSDF: adjoint_eval gets it without knowing
    that normal. (With Mitsuba's default flip of invalid normals it came out 2.5% too dark:
    the BSDF is not reciprocal there.)"""
    compare(bump_mapped_box("bumpmap"), "path", "debug_light_tracing_bumpmap",
            hide_emitters=True, debug_technique="light_tracing", max_detectable_rel=0.15,
            spp=4 * SPP)


def _bsdf_cases() -> dict:
    rng = np.random.default_rng(1)
    texture = {"type": "bitmap",
               "bitmap": mi.Bitmap(rng.random((8, 8, 1)).astype(np.float32) * 0.5 + 0.02)}
    return {
        "blendbsdf": {"type": "blendbsdf", "weight": 0.3, "bsdf_0": {"type": "diffuse"},
                      "bsdf_1": {"type": "roughconductor", "alpha": 0.1}},
        "twosided pair": {"type": "twosided", "bsdf_0": {"type": "diffuse"},
                          "bsdf_1": {"type": "roughconductor", "alpha": 0.2}},
        "principled": {"type": "principled", "base_color": {"type": "rgb", "value": [0.6, 0.5, 0.4]},
                       "roughness": 0.4, "metallic": 0.3, "specular": 0.5},
        "principledthin": {"type": "principledthin", "roughness": 0.4, "diff_trans": 0.3,
                           "base_color": {"type": "rgb", "value": [0.6, 0.5, 0.4]}},
        "plastic": {"type": "plastic"},
        "twosided roughplastic": {"type": "twosided",
                                  "bsdf": {"type": "roughplastic", "alpha": 0.3}},
        "textured roughness": {"type": "roughconductor", "alpha": texture},
        "anisotropic": {"type": "roughconductor", "alpha_u": 0.05, "alpha_v": 0.4},
        "roughdielectric": {"type": "roughdielectric", "alpha": 0.2},
        "thindielectric": {"type": "thindielectric"},
    }


_FAST_BSDFS = ("blendbsdf", "twosided pair", "principled")


@pytest.mark.parametrize("case", [c if c in _FAST_BSDFS else pytest.param(c, marks=pytest.mark.slow)
                                  for c in _bsdf_cases()])
def test_bsdf_matches_path(case):
    """Floor and back wall of the diffuse box with each BSDF (blend, two-sided, layered,
    textured, anisotropic, transmissive: light leaves through the dielectric walls)."""
    scene = diffuse_box(res=RES, spp=SPP, light_size=0.5)
    for wall in ("floor", "back"):
        scene[wall]["bsdf"] = _bsdf_cases()[case]
    noisy = case in ("anisotropic", "thindielectric")  # caustics off a sharp lobe
    compare(mi.load_dict(scene), "path", f"bsdf_{case.replace(' ', '_')}", hide_emitters=True,
            spp=4 * SPP if noisy else SPP, ref_spp=4 * REF_SPP if noisy else REF_SPP)


def _feature_cases() -> dict:
    """Scene features a helper session found to agree with ``path`` in the eighth session (not
    covered elsewhere), kept as regression tests: each a change to the diffuse box."""
    T = mi.ScalarTransform4f
    lamp = {"type": "area", "radiance": {"type": "rgb", "value": [18.4, 15.6, 8.0]}}
    black = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0, 0, 0]}}
    rng = np.random.default_rng(2)
    texture = {"type": "bitmap", "bitmap": mi.Bitmap(rng.random((8, 8, 3)).astype(np.float32))}

    def disk(box):
        box["light"] = {"type": "disk", "to_world": T().translate([0, 0.99, 0])
                        .rotate([1, 0, 0], 90).scale(0.4), "bsdf": black, "emitter": lamp}

    def cylinder(box):
        box["light"] = {"type": "cylinder", "radius": 0.08, "p0": [-0.5, 0.8, 0],
                        "p1": [0.5, 0.8, 0], "bsdf": black, "emitter": lamp}

    def weighted_lights(box):
        box["light"]["emitter"] = dict(lamp, sampling_weight=5.0)
        box["lamp2"] = {"type": "rectangle", "to_world": T().translate([-0.6, 0.99, 0.4])
                        .rotate([1, 0, 0], 90).scale(0.15), "bsdf": black,
                        "emitter": dict(lamp, sampling_weight=0.3)}

    def mask(box):
        box["back"]["bsdf"] = {"type": "mask", "opacity": 0.5, "bsdf": box["back"]["bsdf"]}

    def null_surface(box):
        box["veil"] = {"type": "rectangle", "to_world": T().translate([0, 0, 2.0]).scale(0.6),
                       "bsdf": {"type": "null"}}

    def textured_conductor(box):
        box["floor"]["bsdf"] = {"type": "conductor", "specular_reflectance": texture}

    def lanczos(box):
        box["sensor"]["film"]["rfilter"] = {"type": "lanczos"}

    def fov_axis(box):
        box["sensor"].update(fov_axis="y")
        box["sensor"]["film"].update(width=40, height=24)

    return {"disk light": disk, "cylinder light": cylinder, "weighted lights": weighted_lights,
            "mask": mask, "null surface": null_surface, "textured conductor": textured_conductor,
            "lanczos filter": lanczos, "fov_axis y": fov_axis}


#: Features whose reference is Mitsuba's ptracer: its path renders a directly seen mask
#: surface with the opacity applied twice (with direct light alone, a wall of opacity 0.5 at
#: 0.25 of the unmasked wall's radiance instead of 0.5; ptracer and lvc_bpt give 0.5). With
#: the emitters shown: ptracer renders hidden emitters black where path and lvc_bpt show what
#: lies behind them.
_PTRACER_FEATURES = ("mask",)


@pytest.mark.slow
@pytest.mark.parametrize("case", list(_feature_cases()))
def test_scene_feature_matches_path(case):
    box = diffuse_box(res=RES, spp=SPP, light_size=0.5)
    _feature_cases()[case](box)
    ptracer = case in _PTRACER_FEATURES
    compare(mi.load_dict(box), "ptracer" if ptracer else "path",
            f"feature_{case.replace(' ', '_')}", hide_emitters=not ptracer)


def test_unlimited_depth_in_a_closed_box_matches_path():
    """max_depth -1 (no depth limit: the connections draw from the whole cache, Russian
    roulette ends the paths) in a closed box, where paths are long."""
    scene = mi.load_dict(diffuse_box(res=16, spp=SPP, closed=True))
    compare(scene, "path", "closed_box_unlimited", max_depth=-1, spp=SPP, ref_spp=REF_SPP)


def test_instanced_shapes_match_path():
    """Three instances of a shape group (rough plastic cubes, rotated): cached vertices keep
    world-space frames and the instanced shape's BSDF."""
    S = mi.ScalarTransform4f
    scene = diffuse_box(res=RES, spp=SPP, light_size=0.5)
    scene["group"] = {"type": "shapegroup",
                      "cube": {"type": "cube", "to_world": S().scale(0.15),
                               "bsdf": {"type": "roughplastic", "alpha": 0.2}}}
    for i, (x, z) in enumerate([(-0.4, -0.3), (0.3, 0.1), (0.0, -0.6)]):
        scene[f"instance_{i}"] = {"type": "instance",
                                  "shapegroup": {"type": "ref", "id": "group"},
                                  "to_world": S().translate([x, -0.8, z]).rotate([0, 1, 0], 30 * i)}
    compare(mi.load_dict(scene), "path", "instances", hide_emitters=True)


@pytest.mark.parametrize("rfilter", ["box", "gaussian"])
def test_crop_window_matches_path(rfilter):
    """A film crop window: Mitsuba's sensor samples the crop (camera rays from positions
    relative to it) and its sample_direction gives crop positions; the eye pass used
    film-relative ones and light tracing subtracted the offset twice (the image was off by
    up to 2.4x row by row)."""
    scene = diffuse_box(res=RES, spp=SPP, light_size=0.5)
    scene["sensor"]["film"].update({"crop_offset_x": 8, "crop_offset_y": 4, "crop_width": 16,
                                    "crop_height": 20, "rfilter": {"type": rfilter}})
    compare(mi.load_dict(scene), "path", f"crop_{rfilter}", hide_emitters=True)


@pytest.mark.parametrize("sample_border,technique", [(False, ""), (False, "light_tracing"),
                                                     (True, "")])
def test_wide_filter_edges_match_path(sample_border, technique):
    """The outermost pixel ring with Mitsuba's default gaussian filter: light-tracing splats
    lose the part of their footprint outside the image (border ring 5% dark with MIS, 16%
    with light tracing alone, before film_edges.splat_coverage), and sample_border was
    ignored (the ring 13% bright against path, which samples the border). Light tracing alone
    cannot cover a sample border (the camera density is 0 there), so only MIS is tested with
    it."""
    scene = mi.cornell_box()
    scene["sensor"]["film"].update(width=24, height=24, rfilter={"type": "gaussian"},
                                   sample_border=sample_border)
    scene = mi.load_dict(scene)
    yy, xx = np.mgrid[0:24, 0:24]
    ring = np.minimum(np.minimum(yy, 23 - yy), np.minimum(xx, 23 - xx)) == 0
    test = render_replicas(scene, load_integrator("lvc_bpt", max_depth=DEPTH,
                                                  debug_technique=technique), 16, 32)
    ref = render_replicas(scene, load_integrator("path", max_depth=DEPTH), 16, 128, seed=10_000)
    a, b = test[:, ring].mean(axis=(1, 2)), ref[:, ring].mean(axis=(1, 2))
    se = np.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
    assert 5 * se < 0.04 * b.mean()  # sensitive to a 4% bias
    assert abs(a.mean() - b.mean()) < 5 * se, (a.mean(), b.mean(), se)


def test_nesting_in_aov_and_other_films_are_rejected_clearly():
    """lvc_bpt renders whole images: nested in 'aov' it failed with nanobind's 'pure virtual
    function'; a specfilm failed inside Dr.Jit."""
    from bsblc_mi.support import UnsupportedSensorError
    scene = diffuse_box(res=8, spp=1)
    nested = {"type": "aov", "aovs": "dd.y:depth", "inner": {"type": "lvc_bpt"}}
    with pytest.raises(Exception) as caught:
        mi.render(mi.load_dict(scene), integrator=mi.load_dict(nested), spp=1)
    messages, error = [], caught.value
    while error is not None:
        messages.append(str(error))
        error = error.__cause__
    assert any("cannot be nested" in m and "'aov'" in m for m in messages), messages
    if mi.is_spectral:
        scene["sensor"]["film"] = {"type": "specfilm", "width": 8, "height": 8,
                                   "band": {"type": "spectrum", "value": [(400, 1.0), (700, 1.0)]}}
        with pytest.raises(UnsupportedSensorError, match="'SpecFilm' is not supported.*hdrfilm"):
            load_integrator("lvc_bpt").render(mi.load_dict(scene), seed=0, spp=1)


@pytest.mark.skipif(not mi.is_spectral, reason="a sensor's spectral response needs a spectral variant")
def test_sensor_with_a_spectral_response_renders():
    """Dr.Jit 1.5 cannot replay the kernels of a sensor with an 'srf' (it failed on the first
    render): they are traced every pass."""
    from bsblc_mi.support import has_spectral_response
    scene = diffuse_box(res=8, spp=1)
    scene["sensor"]["srf"] = {"type": "spectrum", "value": [(400, 0.2), (550, 1.0), (700, 0.5)]}
    scene = mi.load_dict(scene)
    assert has_spectral_response(scene.sensors()[0])
    assert not has_spectral_response(mi.load_dict(diffuse_box(res=8, spp=1)).sensors()[0])
    image = np.asarray(mi.render(scene, integrator=load_integrator("lvc_bpt"), spp=2))
    assert np.all(np.isfinite(image)) and image.mean() > 0


def test_geometry_before_the_near_clip_plane_hides_nothing():
    """Camera rays start at the near clip plane: a square between it and the pinhole is
    invisible to path, but blocked light tracing's rays to the camera (the image centre 38%
    dark)."""
    T = mi.ScalarTransform4f
    scene = mi.cornell_box()
    scene["sensor"]["film"].update(width=RES, height=RES, rfilter={"type": "box"})
    scene["sensor"]["near_clip"] = 1.5
    scene["occluder"] = {"type": "rectangle", "bsdf": {"type": "diffuse"},
                         "to_world": T().translate([0, 0, 3.0]) @ T().scale(0.1)}
    compare(mi.load_dict(scene), "path", "near_clip_occluder")


def lamps_before_a_wall() -> mi.Scene:
    """Two stacked area lights facing a wall, the nearer one with a white BSDF, between it and
    the camera, and a dim constant environment: with hide_emitters the camera sees the wall
    through them in Mitsuba's path."""
    T = mi.ScalarTransform4f
    white_lamp = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.9}}
    return mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 30,
                   "to_world": T().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": RES, "height": RES,
                            "rfilter": {"type": "box"}, "pixel_format": "rgb"}},
        "wall": {"type": "rectangle", "to_world": T().scale(3), "bsdf": {"type": "diffuse"}},
        "lamp": {"type": "rectangle",
                 "to_world": T().translate([0, 0, 1.5]).rotate([0, 1, 0], 180).scale(0.4),
                 "bsdf": white_lamp,
                 "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 5.0}}},
        "lamp_behind": {"type": "rectangle",
                        "to_world": T().translate([0, 0, 1]).rotate([0, 1, 0], 180).scale(0.5),
                        "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 5.0}}},
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 0.1}}})


@pytest.mark.parametrize("technique", ["", "light_tracing"])
def test_hidden_emitters_are_seen_through_as_in_path(technique):
    """Mitsuba's path (and volpath) with hide_emitters render what lies behind directly visible
    emitters, not black (ptracer's): lvc_bpt did, and light tracing also connected the white
    lamp's own surface to the camera. Also light tracing alone (its ray to the camera passes
    the lamps)."""
    compare(lamps_before_a_wall(), "path", f"hidden_emitters_{technique or 'mis'}",
            hide_emitters=True, max_depth=3, debug_technique=technique,
            max_detectable_rel=0.15 if technique else 0.05, spp=4 * SPP if technique else SPP)


@pytest.mark.parametrize("sky", [False, True])
@pytest.mark.parametrize("hide", [False, True])
def test_alpha_is_paths(sky, hide):
    """The alpha channel of an RGBA film is Mitsuba's path's: 1 where the camera ray meets a
    surface (also behind a hidden lamp), and in the background only where an environment is
    visible (it was 1 everywhere)."""
    T = mi.ScalarTransform4f
    scene = {"type": "scene",
             "sensor": {"type": "perspective", "fov": 30,
                        "to_world": T().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
                        "film": {"type": "hdrfilm", "width": 16, "height": 16,
                                 "rfilter": {"type": "box"}, "pixel_format": "rgba"}},
             "wall": {"type": "rectangle", "to_world": T().scale(0.8), "bsdf": {"type": "diffuse"}},
             "lamp": {"type": "rectangle", "to_world": T().translate([0.5, 0.5, 1]).scale(0.3),
                      "emitter": {"type": "area"}},
             "bulb": {"type": "point", "position": [0, 0, 2]}}
    if sky:
        scene["sky"] = {"type": "constant"}
    scene = mi.load_dict(scene)
    alphas = {}
    for name, params in (("path", {}), ("lvc_bpt", {}), ("lvc_bpt ", {"strategy_images": True})):
        image = np.asarray(mi.render(scene, integrator=load_integrator(name.strip(),
                                                                       hide_emitters=hide,
                                                                       **params),
                                     spp=4, seed=1))
        assert image.shape[-1] == 4
        alphas[name] = image[..., 3]
    # strategy images are added: alpha once, not once per strategy
    np.testing.assert_array_equal(alphas["lvc_bpt "], alphas["lvc_bpt"])
    # background corner, wall, the lamp (in front of the wall), and the image's mean
    for y, x in ((0, 0), (8, 8), (4, 11)):
        assert alphas["lvc_bpt"][y, x] == alphas["path"][y, x], (y, x)
    assert alphas["lvc_bpt"].mean() == pytest.approx(alphas["path"].mean(), abs=0.02)
    assert alphas["lvc_bpt"][0, 0] == (1.0 if sky and not hide else 0.0)


def test_power_heuristic_matches_path(box_scene):
    compare(box_scene, "path", "diffuse_box_power", hide_emitters=True, mis="power")


@pytest.mark.slow
@pytest.mark.parametrize("technique", ["nee", "emitter_hit", "light_tracing"])
def test_single_technique_is_unbiased(box_scene, technique):
    """Each strategy alone, unweighted, is an unbiased estimator in a diffuse scene (emitter
    hits alone and light tracing alone are noisy: slow, with a looser sensitivity floor)."""
    compare(box_scene, "path", f"debug_{technique}", hide_emitters=True,
            debug_technique=technique, max_detectable_rel=0.05 if technique == "nee" else 0.15,
            spp=SPP if technique == "nee" else 4 * SPP)


# --- every emitter type -------------------------------------------------------------------
DELTA_EMITTERS = {
    "point": {"type": "point", "position": [0.1, 0.6, 0.2],
              "intensity": {"type": "rgb", "value": [2.0, 1.8, 1.5]}},
    "spot": {"type": "spot", "cutoff_angle": 50.0, "beam_width": 35.0,
             "to_world": mi.ScalarTransform4f().look_at(origin=[-0.3, 0.9, 0.3],
                                                        target=[0.2, -1, -0.3], up=[0, 0, 1]),
             "intensity": {"type": "rgb", "value": [6.0, 6.0, 5.0]}},
}
DELTA_EMITTERS["projector"] = None  # a textured image: test_emitters.projector_light()
# A to_world that scales: Mitsuba's spot then samples rays with directions of that length (+8%
# before lvc_bpt normalized them); path and ptracer render the unscaled light.
DELTA_EMITTERS["scaled spot"] = dict(
    DELTA_EMITTERS["spot"], to_world=DELTA_EMITTERS["spot"]["to_world"] @ mi.ScalarTransform4f().scale(2))


@pytest.mark.parametrize("kind", list(DELTA_EMITTERS))
def test_delta_light_matches_ptracer(kind):
    """Point, spot and projector lights in a closed box: only light tracing and connections
    can find paths that start at a delta light, and ptracer is the independent reference."""
    from test_emitters import projector_light
    emitter = projector_light() if kind == "projector" else DELTA_EMITTERS[kind]
    scene = mi.load_dict(diffuse_box(res=RES, spp=SPP, area_light=False, closed=True,
                                     emitter=emitter))
    compare(scene, "ptracer", kind)


@pytest.mark.parametrize("technique", ["", "light_tracing"])
def test_directional_area_light_matches_ptracer(technique):
    """A directional (collimated) area light under the ceiling of the open box: neither eye
    paths nor NEE can reach it (Mitsuba's path renders the box black), light tracing and the
    cache connections carry its light; ptracer is the reference, for the whole image and for
    light tracing alone."""
    from test_emitters import directional_area_box
    scene = mi.load_dict(directional_area_box(res=RES, spp=SPP))
    compare(scene, "ptracer", f"directional_area_{technique or 'all'}",
            debug_technique=technique)


def test_projector_scene_records_its_kernels_and_follows_a_move():
    """A projector scene's kernels are frozen (Mitsuba builds the image's sampling distribution
    on first use; inside a recording Dr.Jit could not record the light kernel, which was then
    traced: the emitter table builds it first), give the traced kernels' image, and a moved
    projector reaches the replays (bit-identical to a fresh traced render at the new pose)."""
    from test_emitters import projector_light

    def box(**change):
        return mi.load_dict(diffuse_box(res=16, spp=1, closed=True,
                                        emitter=projector_light(**change)))
    scene = box()
    integ = load_integrator("lvc_bpt", max_depth=4)
    frozen = [np.asarray(mi.render(scene, integrator=integ, spp=2, seed=s)) for s in (1, 2)]
    assert not any(kernel.traced for kernel in integ._frozen.values())
    with dr.scoped_set_flag(dr.JitFlag.KernelFreezing, False):
        traced = np.asarray(mi.render(scene, integrator=load_integrator("lvc_bpt", max_depth=4),
                                      spp=2, seed=2))
    np.testing.assert_array_equal(frozen[-1], traced)
    moved = mi.ScalarTransform4f().look_at(origin=[-0.3, 0.6, 0.1], target=[0.2, -1, -0.3],
                                           up=[0, 0, 1])
    params = mi.traverse(scene)
    params["extra_emitter.to_world"] = moved
    params.update()
    replayed = np.asarray(mi.render(scene, integrator=integ, spp=2, seed=3))
    with dr.scoped_set_flag(dr.JitFlag.KernelFreezing, False):
        reference = np.asarray(mi.render(box(to_world=moved), integrator=load_integrator(
            "lvc_bpt", max_depth=4), spp=2, seed=3))
    np.testing.assert_array_equal(replayed, reference)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["directional", "constant", "envmap", "low sunsky"])
def test_infinite_light_matches_path(kind, env_file):
    emitter = {
        "directional": {"type": "directional", "direction": [0.3, -1, -0.4],
                        "irradiance": {"type": "rgb", "value": [1.5, 1.5, 1.2]}},
        "constant": {"type": "constant", "radiance": {"type": "rgb", "value": [0.8, 0.9, 1.0]}},
        "envmap": {"type": "envmap", "filename": env_file},
        "low sunsky": {"type": "sunsky", "hour": 8.5},  # the sun 20 degrees high
    }[kind]
    scene = mi.load_dict(open_ground(res=RES, spp=SPP, emitter=emitter))
    compare(scene, "path", kind.replace(" ", "_"), hide_emitters=True)


@pytest.mark.parametrize("technique", ["", "light_tracing"])
def test_sunsky_matches_path(technique):
    """Mitsuba's sun and sky model (sunsky) is an environment light: its light subpaths start
    from the scene's disk with sunsky's own sample_ray, and light tracing alone (an unbiased
    technique by itself) agrees with path too."""
    scene = mi.load_dict(open_ground(res=RES, spp=SPP, emitter={"type": "sunsky", "hour": 15.0}))
    compare(scene, "path", f"sunsky_{technique or 'all'}", hide_emitters=True,
            debug_technique=technique, spp=SPP if not technique else 4 * SPP,
            max_detectable_rel=0.05 if not technique else 0.15)


@pytest.mark.parametrize("kind", ["directional", "constant", "rotated envmap"])
def test_infinite_light_over_merged_shapes_matches_path(kind, env_file):
    """Mitsuba 3.9 merges shapes that share a BSDF (here floor and wall) into a mesh whose
    bounding box is empty: light subpaths from its infinite lights missed them (-44% constant,
    -82% directional), and its rotated environment map starts its rays off the scene's disk
    (+15% at 130 degrees). Infinite lights' rays now start from the disk of the scene's true
    bounding sphere (emitters.scene_bounding_sphere), and NEE toward them is unbounded.
    The reference is path on the same scene without the merge (a reflectance 1e-4 apart):
    Mitsuba's own path is 1.8% too bright on the merged one (its NEE shadow rays toward a
    constant light end at the too-small sphere)."""
    T = mi.ScalarTransform4f
    emitter = {
        "directional": {"type": "directional", "direction": [0.3, -1, -0.4],
                        "irradiance": {"type": "rgb", "value": [1.5, 1.5, 1.2]}},
        "constant": {"type": "constant", "radiance": {"type": "rgb", "value": [0.8, 0.9, 1.0]}},
        "rotated envmap": {"type": "envmap", "filename": env_file,
                           "to_world": T().rotate([0, 1, 0], 130)},
    }[kind]
    scenes = {}
    for merged in (True, False):
        scene = open_ground(res=RES, spp=SPP, emitter=emitter)
        scene["wall"]["bsdf"] = scene["floor"]["bsdf"] if merged else {
            "type": "diffuse", "reflectance": {"type": "rgb", "value": [0.7, 0.7, 0.7001]}}
        scenes[merged] = mi.load_dict(scene)
    assert not all(shape.bbox().valid() for shape in scenes[True].shapes())  # the merge happened
    assert all(shape.bbox().valid() for shape in scenes[False].shapes())
    test = render_replicas(scenes[True], load_integrator("lvc_bpt", max_depth=DEPTH,
                                                         hide_emitters=True), REPLICAS, SPP)
    ref = render_replicas(scenes[False], load_integrator("path", max_depth=DEPTH,
                                                         hide_emitters=True), REPLICAS, REF_SPP,
                          seed=10_000)
    assert_regions_agree(test, ref, f"merged_{kind.replace(' ', '_')}", max_detectable_rel=0.05)


# --- furnaces: the exact image is known ----------------------------------------------------
def furnace(shape: str, rho: float = 0.5, le: float = 1.0, res: int = 16) -> mi.Scene:
    """A closed diffuse shell of albedo ``rho`` emitting ``le`` inwards, seen from inside."""
    return mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 60,
                   "to_world": mi.ScalarTransform4f().look_at(
                       origin=[0.1, 0.05, 0.2], target=[0.3, -0.2, -1], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": res, "height": res,
                            "rfilter": {"type": "box"}, "pixel_format": "rgb"}},
        "shell": {"type": shape, "flip_normals": True,
                  "bsdf": {"type": "diffuse", "reflectance": rho},
                  "emitter": {"type": "area", "radiance": le}}})


def check_furnace(shape: str, max_depth: int, replicas: int, spp: int,
                  max_detectable_rel: float = 0.015, **params):
    """Every pixel sees the shell's emission le (every camera ray hits it, unweighted) plus its
    reflected light, exactly le * sum_{k=1}^{m-1} rho^k: the image minus the same seeds' image
    at max_depth 1 (the emission alone, with the same samples: in spectral variants its colour
    varies with the pass's wavelengths) is tested. (Hidden emitters would hide the whole
    shell: the camera sees through them, as in path.)"""
    rho, le = 0.5, 1.0
    scene = furnace(shape, rho, le)
    exact = le * sum(rho ** k for k in range(1, max_depth))
    test = (render_replicas(scene, load_integrator("lvc_bpt", max_depth=max_depth, **params),
                            replicas, spp)
            - render_replicas(scene, load_integrator("lvc_bpt", max_depth=1, **params),
                              replicas, spp))
    ref = np.full((2,) + test.shape[1:], exact)  # no noise: Welch's df falls back to K - 1
    return assert_regions_agree(test, ref, f"furnace_{shape}", blocks=(2, 2),
                                max_detectable_rel=max_detectable_rel)


def test_cube_furnace_is_exact():
    check_furnace("cube", 4, replicas=16, spp=16)


@pytest.mark.slow
def test_sphere_furnace_is_exact():
    # An emitting sphere that receives its own light: Mitsuba's sphere pdf_direction disagrees
    # with its sampler for points on the sphere, which gave +0.25% here until the table rebuilt
    # that density (emitters.py, _sphere_pdf); detectable to 0.12%.
    check_furnace("sphere", 3, replicas=16, spp=256, max_detectable_rel=0.0015)


# --- strategy images, determinism, parameters, statistics ----------------------------------
def test_strategy_images_add_up(box_scene):
    integ = load_integrator("lvc_bpt", max_depth=DEPTH, strategy_images=True)
    image = np.asarray(mi.render(box_scene, integrator=integ, spp=2, seed=3))
    images = {k: np.asarray(v) for k, v in integ.strategy_images.items()}
    assert set(images) == {"emitter_hit", "nee", "connection", "light_tracing"}
    total = sum(images.values())
    np.testing.assert_allclose(total, image, rtol=1e-5, atol=1e-6)
    for key, img in images.items():
        assert img.shape == image.shape and np.all(np.isfinite(img))
        assert img.mean() > 0, f"strategy '{key}' contributes nothing"
    # the debug-free image with strategy images equals the one without them
    plain = np.asarray(mi.render(box_scene, integrator=load_integrator("lvc_bpt", max_depth=DEPTH),
                                 spp=2, seed=3))
    np.testing.assert_allclose(plain, image, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("pixel_format, rfilter, crop, spp", [("rgb", "box", False, 3),
                                                              ("rgba", "gaussian", True, 3),
                                                              ("luminance", "tent", False, 3),
                                                              ("rgb", "lanczos", False, 1)])
def test_film_holds_the_rendered_image(pixel_format, rfilter, crop, spp):
    """After a render the film's own development (``film.develop()``, ``bitmap()``,
    ``write()``) is the returned image, eye samples and light-tracing splats together (the
    film held the splats alone before), also for films whose storage is in another colour
    space than their output, and for pixels whose weights a filter's negative lobes made
    negative (lanczos at 1 spp); ``develop=False`` returns an empty tensor, as Mitsuba's
    integrators do, and leaves the image in the film."""
    box = mi.cornell_box()
    box["sensor"]["film"].update({"width": 24, "height": 20, "pixel_format": pixel_format,
                                  "rfilter": {"type": rfilter}})
    if crop:
        box["sensor"]["film"].update({"crop_offset_x": 3, "crop_offset_y": 5,
                                      "crop_width": 15, "crop_height": 11})
    scene = mi.load_dict(box)
    integ = load_integrator("lvc_bpt", max_depth=DEPTH, strategy_images=True)
    image = np.asarray(mi.render(scene, integrator=integ, spp=spp, seed=1))
    film = scene.sensors()[0].film()
    if rfilter == "lanczos":  # the case can bite: some eye weights are negative
        assert np.any(np.asarray(film.develop(raw=True))[..., -1] < 0)
    splats = np.asarray(integ.strategy_images["light_tracing"])
    assert splats.sum() > 0.03 * image[..., :splats.shape[2]].sum()  # the check can bite
    np.testing.assert_allclose(np.asarray(film.develop()), image, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(film.bitmap()).reshape(image.shape), image,
                               rtol=1e-5, atol=1e-6)
    empty = integ.render(scene, seed=1, spp=spp, develop=False)
    assert dr.width(empty) == 0
    np.testing.assert_allclose(np.asarray(film.develop()), image, rtol=1e-5, atol=1e-6)


def test_pixel_sample_positions_stay_in_their_pixel():
    """``pixel + u`` rounds up to the next pixel in float32 for ``u`` within half an ulp of 1;
    the sample would go to its neighbour (two samples there in one pass, added by atomics in
    either order, so same-seed images differed in the last bit)."""
    from bsblc_mi.lvc_bpt import position_in_pixel
    x = mi.Int32(dr.arange(mi.Int32, 8192)) - 8  # a sample border's pixels are negative
    pixel = mi.Vector2i(x, 8183 - x)
    below_one = float(np.nextafter(np.float32(1), np.float32(0)))  # largest u in [0, 1)
    for u in (0.0, 0.5, 1.0 - 2.0 ** -20, below_one):
        pos = np.asarray(position_in_pixel(pixel, mi.Point2f(u, u)))
        np.testing.assert_array_equal(np.floor(pos), np.asarray(pixel, dtype=np.float64))
        np.testing.assert_allclose(pos - np.asarray(pixel), u, atol=1e-3)
    # the unclamped sum leaves the pixel for most of these coordinates
    raw = np.asarray(mi.Vector2f(pixel) + below_one)
    assert np.mean(np.floor(raw) != np.asarray(pixel)) > 0.9


def test_same_seed_images_are_bit_identical_across_many_renders():
    """Eight same-seed renders of a scene and seed where a pixel sample of the second pass
    lies within half an ulp of its pixel's upper edge (the case above): every strategy image
    is bit-identical (before the fix, about one render in three differed in one pixel)."""
    scene = mi.load_file(os.path.join(SCENES, "cornell_box.xml"), res=64)
    integ = load_integrator("lvc_bpt", max_depth=5, strategy_images=True)
    first = None
    for _ in range(8):
        mi.render(scene, integrator=integ, spp=2, seed=3)
        images = {k: np.asarray(v) for k, v in integ.strategy_images.items()}
        if first is None:
            first = images
        for key, image in images.items():
            np.testing.assert_array_equal(image, first[key], err_msg=key)


@pytest.mark.parametrize("kind", ["lvc_bpt", "bslc_bpt"])
def test_st_images_add_up_to_the_image(kind):
    """st_images keeps one image per (s, t) pair of light and eye subpath vertices (pbrt's
    strategy images): all pairs of paths up to max_depth, adding up to the returned image, and
    grouped by s and t to the per-strategy images (emitter hits s = 0, NEE s = 1, light tracing
    t = 1, connections and the BSLC roulette's the rest)."""
    depth = 5
    scene = mi.load_file(os.path.join(SCENES, "glossy_caustic.xml"), res=16, max_depth=depth)
    integ = load_integrator(kind, max_depth=depth, st_images=True, strategy_images=True)
    image = np.asarray(mi.render(scene, integrator=integ, spp=2, seed=1))
    pairs = lvc_bpt_module.st_pairs(depth)
    assert len(pairs) == depth * (depth + 3) // 2 - 1
    assert set(integ.st_images) == {f"s{s}_t{t}" for s, t in pairs}
    st = {pair: np.asarray(integ.st_images[f"s{pair[0]}_t{pair[1]}"]) for pair in pairs}
    tol = 1e-6 * np.abs(image).max()
    np.testing.assert_allclose(sum(st.values()), image, atol=tol)
    tech = {k: np.asarray(v) for k, v in integ.strategy_images.items()}
    groups = {"emitter_hit": lambda s, t: s == 0, "nee": lambda s, t: s == 1 and t >= 2,
              "light_tracing": lambda s, t: t == 1,
              "connection": lambda s, t: s >= 2 and t >= 2}
    for name, member in groups.items():
        group = sum(v for (s, t), v in st.items() if member(s, t))
        expected = tech[name] + (tech["bslc"] if name == "connection" and "bslc" in tech else 0)
        if name != "emitter_hit":  # (the camera sees no emitter in this scene)
            assert group.max() > 0, name
        np.testing.assert_allclose(group, expected, atol=tol, err_msg=name)
    if kind == "bslc_bpt":
        assert integ.last_stats["accepted"] > 0 and tech["bslc"].max() > 0


def test_st_images_discard_what_the_image_discards():
    """A lane's non-finite strategy sum is discarded whole (discard_nonfinite): its (s, t)
    images drop the same lanes, so they still add up (they kept the finite channels), and
    alpha is in the (0, 2) image only."""
    scene_dict = diffuse_box(res=16, spp=2)
    scene_dict["sensor"]["film"]["pixel_format"] = "rgba"
    scene_dict["light"]["emitter"]["radiance"] = {"type": "rgb", "value": [float("inf"), 2, 1]}
    scene = mi.load_dict(scene_dict)
    integ = load_integrator("lvc_bpt", max_depth=4, st_images=True)
    image = np.asarray(mi.render(scene, integrator=integ, spp=2, seed=1), dtype=np.float64)
    assert integ.last_stats["nonfinite_samples"] > 0 and np.isfinite(image).all()
    st = {k: np.asarray(v, dtype=np.float64) for k, v in integ.st_images.items()}
    np.testing.assert_allclose(sum(st.values()), image, atol=1e-6 * image.max())
    assert st["s0_t2"][..., 3].max() == 1.0
    assert all(v[..., 3].max() == 0 for k, v in st.items() if k != "s0_t2")


@pytest.mark.parametrize("length", [2, 3])
def test_st_images_of_a_path_length_match_path(length):
    """The st_images of paths of ``length`` segments (s + t - 1) add up to what Mitsuba's path
    renders with max_depth = length and not with length - 1 (an independent reference)."""
    scene = example("cornell_box")
    integ = load_integrator("lvc_bpt", max_depth=DEPTH, st_images=True, hide_emitters=True)
    test = []
    for k in range(REPLICAS):
        mi.render(scene, integrator=integ, spp=SPP, seed=k)
        test.append(sum(np.asarray(v, dtype=np.float64) for key, v in integ.st_images.items()
                        if sum(int(x[1:]) for x in key.split("_")) - 1 == length))
    refs = [render_replicas(scene, load_integrator("path", max_depth=d, hide_emitters=True),
                            REPLICAS, REF_SPP, seed=10_000 + 100 * d) for d in (length, length - 1)]
    assert_regions_agree(np.stack(test), refs[0] - refs[1], f"st_images_length_{length}",
                         max_detectable_rel=0.08)


def test_sorted_splats_equal_splats_added_in_lane_order():
    """The GPU's light-tracing splats (sorted by pixel, summed per pixel, splat_in_order) and
    the CPU's (added by one thread in lane order, in_lane_order) give the same image; both are
    the same bits from run to run."""
    film = mi.load_dict({"type": "hdrfilm", "width": 24, "height": 16, "rfilter": {"type": "box"},
                         "crop_offset_x": 3, "crop_offset_y": 2, "crop_width": 17,
                         "crop_height": 11})
    film.prepare([])
    n = 5000
    lane = dr.arange(mi.UInt32, n)
    uv = mi.Point2f(mi.sample_tea_float32(lane, mi.UInt32(1)),
                    mi.sample_tea_float32(lane, mi.UInt32(2))) * mi.Point2f(19, 13) - 1
    value = mi.Spectrum(mi.sample_tea_float32(lane, mi.UInt32(3)))
    active = mi.sample_tea_float32(lane, mi.UInt32(4)) < 0.8
    wavelengths = dr.zeros(mi.SurfaceInteraction3f, 1).wavelengths  # (none in RGB)
    if mi.is_spectral:
        wavelengths += 550.0
    images = []
    for sort in (True, False, True, False):
        block = film.create_block(normalize=True)
        block.clear()
        if sort:
            LVCBPTIntegrator.splat_in_order(block, film, uv, value, wavelengths, active)
        else:
            pos = uv + mi.Vector2f(film.crop_offset())
            with lvc_bpt_module.in_lane_order([block], pos, value, active):
                block.put(pos=pos, wavelengths=wavelengths, value=value, weight=0.0, alpha=0.0,
                          active=active)
        images.append(np.asarray(block.tensor()))
    assert images[0].sum() > 0
    np.testing.assert_allclose(images[0], images[1], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(images[0], images[2])
    if dr.backend_v(value) == dr.JitBackend.LLVM:  # (the GPU's plain put is atomic adds)
        np.testing.assert_array_equal(images[1], images[3])


def test_same_seed_same_image(box_scene):
    integ = load_integrator("lvc_bpt", max_depth=DEPTH)
    a = np.asarray(mi.render(box_scene, integrator=integ, spp=2, seed=5))
    b = np.asarray(mi.render(box_scene, integrator=integ, spp=2, seed=5))
    c = np.asarray(mi.render(box_scene, integrator=integ, spp=2, seed=6))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def render_frozen_and_traced(scenes, spp: int = 4, seed: int = 3):
    """Renders each scene with one integrator whose kernels are frozen (dr.freeze, the default)
    and with a fresh integrator per scene with freezing off; returns both lists and the first."""
    frozen = load_integrator("lvc_bpt", max_depth=DEPTH)
    with_freezing = [np.asarray(mi.render(s, integrator=frozen, spp=spp, seed=seed))
                     for s in scenes]
    with dr.scoped_set_flag(dr.JitFlag.KernelFreezing, False):
        traced = [np.asarray(mi.render(s, integrator=load_integrator("lvc_bpt", max_depth=DEPTH),
                                       spp=spp, seed=seed)) for s in scenes]
    return with_freezing, traced, frozen


def test_frozen_kernels_match_traced_kernels():
    """The frozen light, light-tracing and eye kernels replay each pass with its own inputs
    (seed, cache and its size, which differs from pass to pass): bit-identical to tracing them
    every pass, also
    for a second scene (and a crop window) rendered by the same integrator, and recorded once
    per scene and input layout, not once per pass."""
    box = mi.cornell_box()
    box["sensor"]["film"].update({"width": 24, "height": 20, "crop_offset_x": 3,
                                  "crop_offset_y": 5, "crop_width": 15, "crop_height": 11,
                                  "rfilter": {"type": "box"}})  # deterministic splats (README)
    scenes = [example("glossy_caustic"), mi.load_dict(box)]
    with_freezing, traced, integ = render_frozen_and_traced(scenes, spp=6)
    for a, b in zip(with_freezing, traced):
        assert a.shape == b.shape and np.array_equal(a, b), float(np.abs(a - b).max())
    for kernel in integ._frozen.values():
        assert not kernel.traced  # frozen, not fallen back to tracing
        assert 1 <= kernel.frozen.n_recordings <= 2  # the last scene's (see below)
    for _ in range(5):  # more passes of the same scene: replayed
        mi.render(scenes[-1], integrator=integ, spp=2, seed=9)
    # Recorded at most twice (the scene's first render, and once more in its next render),
    # not once per pass. The light-tracing kernel runs at each pass's cache size.
    for kernel in integ._frozen.values():
        assert not kernel.traced and kernel.frozen.n_recordings <= 2
    # A parameter the kernels read from the integrator is part of the recording's key.
    integ.max_depth = 2
    a = np.asarray(mi.render(scenes[-1], integrator=integ, spp=2, seed=9))
    with dr.scoped_set_flag(dr.JitFlag.KernelFreezing, False):
        b = np.asarray(mi.render(scenes[-1], integrator=load_integrator("lvc_bpt", max_depth=2),
                                 spp=2, seed=9))
    assert np.array_equal(a, b)


def test_light_tracing_kernel_is_traced_where_a_replay_would_return_stale_sizes(box_scene,
                                                                              monkeypatch):
    """The frozen light-tracing kernel runs at the width of each pass's cache (rounded to a
    coarse class; here the exact size, so that every pass has its own); an output that Dr.Jit
    folds into a constant (here: a light-tracing weight of 0) would keep the width of the pass
    it was recorded in, and the next pass failed ("operands have incompatible sizes"). Such a
    replay is detected and the kernel traced from then on: every pass renders, with the images
    of traced kernels."""
    monkeypatch.setattr(lvc_bpt_module, "splat_launch_width", lambda size: size)
    def without_light_tracing(integ):
        weight = integ.weight
        integ.weight = lambda technique, *args: (0.0 if technique == "light_tracing"
                                                 else weight(technique, *args))
        return integ
    integ = without_light_tracing(load_integrator("lvc_bpt", max_depth=DEPTH))
    frozen = [np.asarray(mi.render(box_scene, integrator=integ, spp=1, seed=s)) for s in range(5)]
    if mi.is_rgb:  # (the spectral variant's replays of this case came back at the right width)
        assert integ._frozen["camera_splats"].traced
    with dr.scoped_set_flag(dr.JitFlag.KernelFreezing, False):
        traced = [np.asarray(mi.render(box_scene, spp=1, seed=s, integrator=without_light_tracing(
            load_integrator("lvc_bpt", max_depth=DEPTH)))) for s in range(5)]
    for a, b in zip(frozen, traced):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("size", [7, 1000, 3 * 2**24 + 1])
def test_cache_picks_are_uniform(size):
    """The connection's cache index is uniform on [0, |C|) at any cache size: chi-square over
    equal bins of 2^18 picks, and, above 2^24 vertices (where a float32 ``u |C|`` only yields
    multiples of 2 or 4), every residue mod 4 as often. One lane per run of PICK_RUN (whose
    lanes read consecutive vertices), so that the picks are independent."""
    from bsblc_mi.lvc_bpt import PICK_RUN
    n = 2**18
    i = dr.arange(mi.UInt32, n)
    j = LVCBPTIntegrator.cache_pick(dr.opaque(mi.UInt32, 1234), i * PICK_RUN, mi.UInt32(i // 4096),
                                    mi.UInt32(i % 3), dr.opaque(mi.UInt32, size))
    j = np.asarray(j, np.int64)
    assert j.min() >= 0 and j.max() < size
    bins = min(size, 16)
    expected = np.bincount(np.arange(size) * bins // size, minlength=bins) / size * n
    counts = np.bincount(j * bins // size, minlength=bins)
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < {6: 22.5, 15: 37.7}[bins - 1]  # p = 0.001
    if size > 2**24:
        residues = np.bincount(j % 4, minlength=4) / n
        assert np.all(np.abs(residues - 0.25) < 0.01), residues


@pytest.mark.parametrize("size", [7, 1000])
def test_cache_picks_of_a_run_are_consecutive_and_each_uniform(size):
    """A run of PICK_RUN lanes reads consecutive vertices (mod the count) from one start, and
    every lane's pick, taken alone over many runs, is uniform on [0, |C|): chi-square per lane
    offset, so that no offset favours low or high indices (the wrap-around included)."""
    from bsblc_mi.lvc_bpt import PICK_RUN
    runs = 2**14
    lane = dr.arange(mi.UInt32, runs * PICK_RUN)
    j = np.asarray(LVCBPTIntegrator.cache_pick(dr.opaque(mi.UInt32, 99), lane, mi.UInt32(2),
                                               mi.UInt32(1), dr.opaque(mi.UInt32, size)),
                   np.int64).reshape(runs, PICK_RUN)
    assert j.min() >= 0 and j.max() < size
    np.testing.assert_array_equal(j, (j[:, :1] + np.arange(PICK_RUN)) % size)
    assert len(np.unique(j[:, 0])) > min(size, runs) // 2  # the starts differ between runs
    bins = min(size, 16)
    expected = np.bincount(np.arange(size) * bins // size, minlength=bins) / size * runs
    for offset in (0, 5, PICK_RUN - 1):
        counts = np.bincount(j[:, offset] * bins // size, minlength=bins)
        chi2 = float(((counts - expected) ** 2 / expected).sum())
        assert chi2 < {6: 22.5, 15: 37.7}[bins - 1], (offset, counts)  # p = 0.001


@pytest.mark.parametrize("max_depth", [4, 7, -1])
def test_connections_draw_only_vertices_within_the_depth_limit(max_depth):
    """With a finite max_depth an eye vertex at depth d draws among the cached vertices whose
    light path has at most max_depth - 1 - d segments (a prefix of the cache, counted by
    ``connectable_counts``), so no connection is drawn only to be discarded; the counts match
    the cache's path lengths. (The images' agreement with Mitsuba's integrators at a finite
    max_depth is checked by the convergence tests above.)"""
    scene = example("point_light")
    integ = load_integrator("lvc_bpt", max_depth=max_depth)
    limit = integ._depth_limit
    tested, too_long = dr.zeros(mi.UInt32, 1), dr.zeros(mi.UInt32, 1)
    seen = {}
    connect, counts_of = integ.connect, integ.connectable_counts

    def counted_connect(*a, **kw):  # connect(scene, z, bsdf, beta, dVCM, dVC, depth, y, ...)
        active, depth, y = a[11], a[6], a[7]
        dr.scatter_reduce(dr.ReduceOp.Add, tested, mi.UInt32(1), mi.UInt32(0), active)
        dr.scatter_reduce(dr.ReduceOp.Add, too_long, mi.UInt32(1), mi.UInt32(0),
                          active & (depth + 1 + y.path_length > limit))
        return connect(*a, **kw)

    def recorded_counts(cache, n_light):
        seen["lengths"] = np.asarray(cache.vertices.gather(dr.arange(mi.UInt32, cache.size))
                                     .path_length)
        seen["counts"] = np.asarray(counts_of(cache, n_light))
        return counts_of(cache, n_light)

    integ.connect, integ.connectable_counts = counted_connect, recorded_counts
    with dr.scoped_set_flag(dr.JitFlag.KernelFreezing, False):  # a replay skips the wrapper
        dr.eval(mi.render(scene, integrator=integ, spp=1, seed=2))
    assert int(tested[0]) > 0 and int(too_long[0]) == 0
    lengths = seen["lengths"]
    assert np.all(np.diff(lengths) >= 0) or max_depth == -1  # length classes in cache order
    classes = integ._length_classes
    expected = ([np.sum(lengths <= i + 1) for i in range(classes)] if max_depth > 0
                else [len(lengths)])
    assert np.array_equal(seen["counts"], expected)


@pytest.mark.parametrize("key,value", [
    ("max_depth", 0), ("max_depth", -2), ("max_depth", 2.5), ("max_depth", "five"),
    ("rr_depth", 0), ("light_paths", 0), ("light_paths", -1), ("light_paths", -0.5),
    ("light_paths", float("nan")), ("light_paths", float("inf")), ("light_paths", "one"),
    ("memory_budget_mb", 0), ("st_images", True), ("mis", "maximum"),
    ("debug_technique", "bsdf"),
])
def test_invalid_parameter_names_key(key, value):
    props = mi.Properties("lvc_bpt")
    props[key] = value
    with pytest.raises(ValueError, match=key):
        LVCBPTIntegrator(props)
    with pytest.raises(Exception, match=key):  # through Mitsuba's plugin loader as well
        mi.load_dict({"type": "lvc_bpt", key: value})


def test_valid_parameters_accepted():
    integ = load_integrator("lvc_bpt", max_depth=-1, rr_depth=3, light_paths=2, mis="power",
                            debug_technique="nee", hide_emitters=True)
    assert integ.params()["light_paths"] == 2 and integ.params()["mis"] == "power"


@pytest.mark.parametrize("name", ["cornell_box", "glass_ggx", "point_light", "glossy_caustic"])
def test_last_stats(name):
    scene = mi.load_file(os.path.join(SCENES, f"{name}.xml"), res=16, spp=2, max_depth=DEPTH)
    integ = load_integrator("lvc_bpt", max_depth=DEPTH)
    image = np.asarray(mi.render(scene, integrator=integ, spp=2, seed=1))
    stats = integ.last_stats
    assert stats["cache_vertices"] > 0
    assert 0 < stats["bytes_per_cached_vertex"] <= 128
    assert stats["nonfinite_samples"] == 0
    assert stats["passes"] == 2 and stats["light_paths_per_pass"] == 16 * 16
    assert np.all(np.isfinite(image)) and image.mean() > 0



def test_nonfinite_guard_zeroes_and_counts():
    """The guard behind ``nonfinite_samples``: active NaN / Inf samples become 0 and are
    counted; finite and inactive lanes are left alone."""
    integ = load_integrator("lvc_bpt")
    integ._nonfinite = dr.zeros(mi.UInt32, 1)
    x = mi.Float([1.0, float("nan"), float("inf"), 2.0, float("nan"), -float("inf")])
    value = dr.full(mi.Spectrum, 1.0, 6)  # RGB or spectral: the first channel carries x
    value[0] = x
    active = mi.Bool([True, True, True, True, False, True])
    out = np.asarray(integ.discard_nonfinite(value, active)[0])
    assert int(integ._nonfinite[0]) == 3
    assert out[0] == 1.0 and out[3] == 2.0
    assert out[1] == 0.0 and out[2] == 0.0 and out[5] == 0.0
    assert np.isnan(out[4])  # an inactive lane is not a sample

# --- spectral --------------------------------------------------------------------------------
SPECTRAL_SCRIPT = r"""
import json, sys
import mitsuba as mi
mi.set_variant("llvm_ad_spectral")
import bsblc_mi
sys.path.insert(0, sys.argv[1])
from _stats import compare_regions, diffuse_box, load_integrator, render_replicas
if sys.argv[2] == "directional_area":  # reached by light subpaths only: ptracer
    from test_emitters import directional_area_box
    scene, reference = mi.load_dict(directional_area_box(res=16, spp=16)), "ptracer"
    replicas, spp, ref_spp = 16, 64, 256  # (a darker, noisier image)
else:
    scene, reference = mi.load_dict(diffuse_box(res=16, spp=16, light_size=0.5)), "path"
    replicas, spp, ref_spp = 8, 48, 64
test = render_replicas(scene, load_integrator("lvc_bpt", max_depth=4, hide_emitters=True),
                       replicas, spp)
ref = render_replicas(scene, load_integrator(reference, max_depth=4, hide_emitters=True),
                      replicas, ref_spp, seed=10000)
cmp = compare_regions(test, ref, (2, 2))
print(json.dumps({"passed": cmp.passed, "report": cmp.report(),
                  "detectable": cmp.min_detectable_rel}))
"""


@pytest.mark.parametrize("case", ["area light", "directional_area"])
def test_spectral_variant_matches_path(case):
    """llvm_ad_spectral, in a subprocess (the suite's variant is set globally): the box with its
    area light against path; with a directional area light, whose radiance the light pass
    evaluates at the pass's wavelengths from its texture, against ptracer."""
    out = subprocess.run([sys.executable, "-c", SPECTRAL_SCRIPT, HERE, case], capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["passed"], result["report"]
    assert result["detectable"] < 0.05, result["report"]
