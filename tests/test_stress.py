"""Numerical-stability stress tests of ``lvc_bpt`` and ``bslc_bpt`` (issue 6).

Extreme but legal inputs: GGX roughness down to 1e-5 at eye and light vertices, grazing views,
scenes scaled by 1e-4 and 1e4, light sources almost touching a surface, degenerate triangles and
(nearly) zero-area lights, a light enclosed in geometry, zero and huge radiance, unlimited depth
with Russian roulette, determinism of seeds and culling backends, the spectral variant, and (slow)
a cache of ten million vertices. Every render must be finite, and the integrator's own count of
discarded non-finite samples must be 0: the guard in ``discard_nonfinite`` zeroes NaN/Inf, so the
image alone would hide them.

Where a stressed result has an unstressed counterpart (scale, depth) the two are compared by region
means against their per-seed spread (tests/_stats.py); images use a fixed ``bslc_c`` (scaled with
the scene) so that ``c`` does not adapt differently in the two renders.
"""
from __future__ import annotations

import os
import resource
import subprocess
import sys
import textwrap

import mitsuba as mi
import numpy as np
import pytest

import bsblc_mi  # noqa: F401  (registers the integrators)
from _stats import assert_regions_agree

INTEGRATORS = ("lvc_bpt", "bslc_bpt")
ROUGHNESS = (1e-5, 1e-4, 1e-3, 0.01, 0.1, 1.0)
RES = 24
# A fixed c (scene units squared) at scale 1: roughly 8 accepted connections per eligible vertex in
# these scenes at RES x RES light paths.
BSLC_C = 0.01

T = mi.ScalarTransform4f


# ------------------------------------------------------------------------------------------------
# Scenes and renders

def integrator(kind: str, scale: float = 1.0, **params) -> mi.Integrator:
    """``kind`` with a fixed ``bslc_c`` (scaled as an area, ``c`` is in scene units squared)."""
    props = {"type": kind, "max_depth": 6}
    if kind == "bslc_bpt":
        props["bslc_c"] = BSLC_C * scale * scale
    props.update(params)
    return mi.load_dict(props)


def camera(origin, target, fov: float = 40.0, res: int = RES, near: float = 1e-2,
           far: float = 1e3, up=(0, 1, 0)) -> dict:
    return {"type": "perspective", "fov": fov, "near_clip": near, "far_clip": far,
            "to_world": T().look_at(origin=list(origin), target=list(target), up=list(up)),
            "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": 2}}


def ggx(alpha: float) -> dict:
    return {"type": "roughconductor", "distribution": "ggx", "alpha": float(alpha)}


def diffuse(rgb=(0.6, 0.5, 0.4)) -> dict:
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(rgb)}}


def area_light(radiance: float = 10.0) -> dict:
    return {"type": "area", "radiance": {"type": "rgb", "value": float(radiance)}}


def floor_wall_scene(floor_bsdf: dict, wall_bsdf: dict, s: float = 1.0, fov: float = 40.0,
                     target=(0.0, 0.0, 0.0), radiance: float = 10.0) -> dict:
    """A floor (y = 0) and a back wall (z = -1.5) lit by a small downward area light at y = 1.8;
    every coordinate is multiplied by ``s`` (radiance is scale-free, so the image is not)."""
    S = T().scale(s)
    return {
        "type": "scene",
        "sensor": camera([0, s, 3 * s], [s * t for t in target], fov, near=1e-2 * s, far=1e3 * s),
        "floor": {"type": "rectangle", "to_world": S @ T().rotate([1, 0, 0], -90).scale(2),
                  "bsdf": floor_bsdf},
        "wall": {"type": "rectangle", "to_world": S @ T().translate([0, 1, -1.5]).scale(2),
                 "bsdf": wall_bsdf},
        "light": {"type": "rectangle",
                  "to_world": S @ T().translate([0, 1.8, 0]).rotate([1, 0, 0], 90).scale(0.3),
                  "emitter": area_light(radiance)},
    }


def render(scene: mi.Scene, integ: mi.Integrator, seed: int = 0, spp: int = 2) -> np.ndarray:
    return np.asarray(mi.render(scene, integrator=integ, seed=seed, spp=spp), dtype=np.float64)


def assert_finite(img: np.ndarray, integ: mi.Integrator, what: str) -> None:
    """Finite image and no discarded non-finite sample (the guard would hide them)."""
    bad = int(np.count_nonzero(~np.isfinite(img)))
    n_bad = integ.last_stats.get("nonfinite_samples")
    assert bad == 0 and n_bad == 0, (f"{what}: {bad} non-finite pixels, "
                                     f"{n_bad} non-finite samples discarded; stats "
                                     f"{integ.last_stats}")


# ------------------------------------------------------------------------------------------------
# Roughness

@pytest.mark.parametrize("kind", INTEGRATORS)
@pytest.mark.parametrize("alpha", ROUGHNESS)
def test_roughness_at_eye_vertices(kind, alpha):
    """The camera sees the GGX floor (the first eye vertex: bslc_bpt's eligible vertex for
    alpha <= alpha_max), light vertices land on it too."""
    scene = mi.load_dict(floor_wall_scene(ggx(alpha), diffuse()))
    integ = integrator(kind)
    img = render(scene, integ)
    assert_finite(img, integ, f"{kind}, floor alpha {alpha}")
    assert img.mean() > 0
    if kind == "bslc_bpt" and alpha <= 0.2:
        assert integ.last_stats["eligible_vertices"] > 0


@pytest.mark.parametrize("kind", INTEGRATORS)
@pytest.mark.parametrize("alpha", ROUGHNESS)
def test_roughness_at_light_vertices(kind, alpha):
    """The camera sees only the diffuse wall (narrow view); the light's first hits are on the
    GGX floor below it, so the cached light vertices are glossy and connect to diffuse eye
    vertices (the eye subpaths also reach the floor at their second vertex)."""
    scene = mi.load_dict(floor_wall_scene(ggx(alpha), diffuse(), fov=20.0, target=(0, 1, -1.5)))
    integ = integrator(kind)
    img = render(scene, integ)
    assert_finite(img, integ, f"{kind}, light-side alpha {alpha}")
    assert img.mean() > 0


# ------------------------------------------------------------------------------------------------
# Grazing incidence

@pytest.mark.parametrize("kind", INTEGRATORS)
@pytest.mark.parametrize("angle", (89.9, 89.99))
@pytest.mark.parametrize("alpha", (1e-3, 0.05, 0.5))
def test_grazing_view(kind, angle, alpha):
    """Camera rays meet a large GGX plane at ``angle`` degrees from its normal (the field of view
    spans a twentieth of the remaining angle, so every pixel grazes)."""
    graze = np.radians(90.0 - angle)
    dist = 10.0
    height = dist * np.tan(graze)
    scene = mi.load_dict({
        "type": "scene",
        "sensor": camera([0, height, 0], [0, 0, -dist], fov=float(np.degrees(graze)) / 20,
                         near=1e-4),
        "plane": {"type": "rectangle", "to_world": T().rotate([1, 0, 0], -90).scale(100),
                  "bsdf": ggx(alpha)},
        "light": {"type": "rectangle",
                  "to_world": T().translate([0, 2, -dist]).rotate([1, 0, 0], 90).scale(2),
                  "emitter": area_light()},
    })
    integ = integrator(kind)
    img = render(scene, integ)
    assert_finite(img, integ, f"{kind}, grazing {angle} deg, alpha {alpha}")


# ------------------------------------------------------------------------------------------------
# Scene scale

SCALE_REPLICAS = 4


def scale_images(kind: str, s: float, seeds=range(SCALE_REPLICAS), spp: int = 2) -> np.ndarray:
    scene = mi.load_dict(floor_wall_scene(ggx(0.05), diffuse(), s=s))
    integ = integrator(kind, scale=s) if kind != "path" else mi.load_dict(
        {"type": "path", "max_depth": 6})
    images = []
    for seed in seeds:
        images.append(render(scene, integ, seed=seed, spp=spp))
        if kind != "path":
            assert_finite(images[-1], integ, f"{kind}, scale {s}, seed {seed}")
    return np.stack(images)


def assert_paired_agree(test: np.ndarray, ref: np.ndarray, name: str, blocks=(2, 2),
                        alpha: float = 1e-3) -> None:
    """Paired t-test of block means over replicas rendered with the same seeds.

    The difference of two renders with one seed is ~0 where the paths coincide and has the
    spread of an unpaired difference where float rounding made them diverge; either way its
    per-seed spread is its noise. Bonferroni over blocks, channels and the whole-image mean.
    """
    from scipy import stats
    k = test.shape[0]
    by, bx = blocks
    _, h, w, c = test.shape

    def means(x):
        blk = x.reshape(k, by, h // by, bx, w // bx, c).mean(axis=(2, 4)).reshape(k, -1)
        return np.concatenate([blk, x.mean(axis=(1, 2, 3))[:, None]], axis=1)

    d = means(test) - means(ref)
    se = d.std(axis=0, ddof=1) / np.sqrt(k)
    thr = stats.t.ppf(1 - alpha / (2 * d.shape[1]), k - 1)
    # A floor for identical renders (se = 0): float rounding of the scaled coordinates.
    tol = thr * se + 1e-5 * np.abs(means(ref).mean(axis=0))
    bad = np.abs(d.mean(axis=0)) > tol
    assert not bad.any(), (f"{name}: paired means disagree (last = whole image):\n"
                           f"diff {d.mean(axis=0)[bad]}\ntol {tol[bad]}\n"
                           f"ref {means(ref).mean(axis=0)[bad]}")


@pytest.fixture(scope="module")
def unscaled():
    return {kind: scale_images(kind, 1.0) for kind in INTEGRATORS}


@pytest.mark.parametrize("kind", INTEGRATORS)
@pytest.mark.parametrize("s", (1e-4, 1e-3, 1e4))
def test_scene_scale(kind, s, unscaled):
    """Scaling shapes, camera and light by ``s`` leaves an area-lit image unchanged, and the same
    seeds give nearly the same image (lvc_bpt is scale invariant up to float rounding; bslc_bpt
    with ``c`` scaled by ``s^2``): paired block means must agree within their per-seed spread.

    Mitsuba's own ray offsets are absolute below scale 1 (its ``path`` image doubles at 1e-4 in
    this scene); the integrators spawn rays with scene-relative offsets (bsblc_mi/rays.py)."""
    assert_paired_agree(scale_images(kind, s), unscaled[kind], f"{kind}_scale_{s:g}")


@pytest.mark.slow  # statistical, about 1 min
def test_light_tracing_far_from_the_origin():
    """Light tracing alone on a 2-unit box moved to (200, 120, -80), against Mitsuba's ``path``
    on the box at the origin. Mitsuba's ray offsets grow with ``max|p|`` (2 cm there); light
    subpaths that started that far from the lamp left the walls' tops dark (-2.2% and -2.7% in
    the corner blocks, +3.3% two rows below; -13.5% at (500, 300, -200)). They now start with
    a small offset (rays.emission_origin)."""
    from _stats import compare_regions, diffuse_box, render_replicas
    box = diffuse_box(res=32, spp=4)
    moved = dict(box)
    shift = mi.ScalarTransform4f().translate([200.0, 120.0, -80.0])
    for key, value in box.items():
        if isinstance(value, dict) and "to_world" in value:
            moved[key] = dict(value, to_world=shift @ value["to_world"])
    ref = render_replicas(mi.load_dict(box), mi.load_dict({"type": "path", "max_depth": 5}),
                          8, 512, seed=5000)
    test = render_replicas(mi.load_dict(moved), integrator("lvc_bpt", max_depth=5,
                                                           debug_technique="light_tracing"),
                           8, 256, seed=0)
    result = compare_regions(test, ref, (4, 4))
    assert result.passed, result.report()
    assert result.min_detectable_rel < 0.04, result.report()


# ------------------------------------------------------------------------------------------------
# Coincident vertices, degenerate geometry, enclosed lights, radiance extremes

@pytest.mark.parametrize("kind", INTEGRATORS)
@pytest.mark.parametrize("gap", (1e-7, 1e-5, 1e-3))
@pytest.mark.parametrize("floor", ("diffuse", "ggx"))
def test_light_touching_surface(kind, gap, floor):
    """An area light ``gap`` above the floor: light vertices almost coincide with the light and
    with the eye vertices next to it (d^2 -> 0 in the geometry terms and in bslc's P)."""
    bsdf = diffuse() if floor == "diffuse" else ggx(0.05)
    scene = mi.load_dict({
        "type": "scene",
        "sensor": camera([0, 1.5, 1.5], [0, 0, 0], fov=30),
        "floor": {"type": "rectangle", "to_world": T().rotate([1, 0, 0], -90).scale(2),
                  "bsdf": bsdf},
        "light": {"type": "rectangle",
                  "to_world": T().translate([0, gap, 0]).rotate([1, 0, 0], 90).scale(0.3),
                  "emitter": area_light()},
    })
    integ = integrator(kind)
    img = render(scene, integ)
    assert_finite(img, integ, f"{kind}, light {gap} above a {floor} floor")
    assert img.mean() > 0


def triangle_mesh(name: str, positions, faces, bsdf: dict, emitter: dict | None = None) -> mi.Mesh:
    """A mesh from raw arrays (so that degenerate triangles survive: no loader checks them)."""
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    if emitter is not None:
        props["emitter"] = mi.load_dict(emitter)
    positions = np.asarray(positions, np.float32)
    faces = np.asarray(faces, np.uint32)
    mesh = mi.Mesh(name, len(positions), len(faces), props=props, has_vertex_normals=False,
                   has_vertex_texcoords=False)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(positions.ravel())
    params["faces"] = mi.UInt32(faces.ravel())
    params.update()
    return mesh


# A unit square floor (two triangles) and a zero-area triangle (collinear vertices) in one mesh.
DEGENERATE_POSITIONS = [[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1],
                        [-0.5, 0.2, 0], [0, 0.2, 0], [0.5, 0.2, 0]]
DEGENERATE_FACES = [[0, 2, 1], [0, 3, 2], [4, 5, 6]]


@pytest.mark.parametrize("kind", INTEGRATORS)
@pytest.mark.parametrize("bsdf", ("diffuse", "ggx"))
def test_degenerate_triangle(kind, bsdf):
    mesh = triangle_mesh("degenerate", DEGENERATE_POSITIONS, DEGENERATE_FACES,
                         diffuse() if bsdf == "diffuse" else ggx(0.05))
    scene = mi.load_dict({
        "type": "scene",
        "sensor": camera([0, 1.5, 2.0], [0, 0, 0], fov=45),
        "mesh": mesh,
        "light": {"type": "rectangle",
                  "to_world": T().translate([0, 1.5, 0]).rotate([1, 0, 0], 90).scale(0.3),
                  "emitter": area_light()},
    })
    integ = integrator(kind)
    img = render(scene, integ)
    assert_finite(img, integ, f"{kind}, mesh with a zero-area triangle ({bsdf})")
    assert img.mean() > 0


@pytest.mark.parametrize("kind", INTEGRATORS)
@pytest.mark.parametrize("light", (
    "degenerate_mesh", "tiny_rectangle"))
def test_zero_or_tiny_area_light(kind, light):
    """An emitting mesh whose one triangle is degenerate (area 0: the area density 1/A is
    infinite), or a rectangle of area 4e-12, next to an ordinary light."""
    if light == "degenerate_mesh":
        emitter = triangle_mesh("zero_area_light", [[-0.5, 1.2, 0], [0, 1.2, 0], [0.5, 1.2, 0]],
                                [[0, 1, 2]], diffuse(), area_light(1e3))
    else:
        emitter = {"type": "rectangle",
                   "to_world": T().translate([0.3, 1.2, 0]).rotate([1, 0, 0], 90).scale(1e-6),
                   "emitter": area_light(1e12)}
    scene = mi.load_dict({
        "type": "scene",
        "sensor": camera([0, 1.5, 2.0], [0, 0, 0], fov=45),
        "floor": {"type": "rectangle", "to_world": T().rotate([1, 0, 0], -90).scale(2),
                  "bsdf": ggx(0.05)},
        "odd_light": emitter,
        "light": {"type": "rectangle",
                  "to_world": T().translate([-0.5, 1.5, 0]).rotate([1, 0, 0], 90).scale(0.3),
                  "emitter": area_light()},
    })
    integ = integrator(kind)
    img = render(scene, integ)
    assert_finite(img, integ, f"{kind}, {light}")


@pytest.mark.parametrize("kind", INTEGRATORS)
def test_light_inside_closed_sphere(kind):
    """A spherical light inside a closed diffuse sphere: nothing escapes, so the image is black
    (the light paths bounce inside until roulette or max_depth ends them)."""
    scene = mi.load_dict({
        "type": "scene",
        "sensor": camera([0, 0, 4], [0, 0, 0], fov=40),
        "shell": {"type": "sphere", "radius": 1.0, "bsdf": diffuse([0.8, 0.8, 0.8])},
        "inner": {"type": "sphere", "radius": 0.2, "emitter": area_light()},
    })
    integ = integrator(kind, max_depth=-1)
    img = render(scene, integ)
    assert_finite(img, integ, f"{kind}, light inside a sphere")
    assert np.all(img == 0)


@pytest.mark.parametrize("kind", INTEGRATORS)
def test_zero_radiance(kind):
    if mi.is_spectral:
        pytest.skip("Mitsuba's spectral area emitter refuses zero radiance (no probability mass)")
    scene = mi.load_dict(floor_wall_scene(ggx(0.05), diffuse(), radiance=0.0))
    integ = integrator(kind)
    img = render(scene, integ)
    assert_finite(img, integ, f"{kind}, zero radiance")
    assert np.all(img == 0)


@pytest.mark.parametrize("kind", INTEGRATORS)
def test_huge_radiance(kind):
    """Radiance 1e30 (float max ~3.4e38): the pixel values are ~1e29 to 1e30; products of the
    throughput with geometry terms must not overflow. The image must be the unit-radiance image
    times 1e30 (same seeds: the paths do not depend on the radiance with a single light)."""
    big = mi.load_dict(floor_wall_scene(ggx(0.05), diffuse(), radiance=1e30))
    one = mi.load_dict(floor_wall_scene(ggx(0.05), diffuse(), radiance=1.0))
    integ = integrator(kind, rr_depth=10)  # roulette on the throughput would see the 1e30
    ref = render(one, integ, seed=3)
    img = render(big, integ, seed=3)
    assert_finite(img, integ, f"{kind}, radiance 1e30")
    assert np.allclose(img / 1e30, ref, rtol=1e-4, atol=1e-6 * ref.max())


# ------------------------------------------------------------------------------------------------
# Unlimited depth with Russian roulette

def closed_box(res: int = RES, albedo: float = 0.5, ball: bool = True) -> dict:
    """A closed diffuse box (camera and light inside): no path escapes, long paths matter."""
    box = {"type": "cube", "flip_normals": True, "to_world": T().scale(1.0),
           "bsdf": diffuse([albedo] * 3)}
    scene = {
        "type": "scene",
        "sensor": camera([0, 0, 0.9], [0, 0, -1], fov=70, res=res),
        "box": box,
        "light": {"type": "rectangle",
                  "to_world": T().translate([0, 0.99, 0]).rotate([1, 0, 0], 90).scale(0.3),
                  "emitter": area_light(5.0)},
    }
    if ball:  # a glossy ball: bslc_bpt's eligible vertices
        scene["ball"] = {"type": "sphere", "center": [0.2, -0.6, -0.3], "radius": 0.3,
                         "bsdf": ggx(0.05)}
    return scene


def test_unlimited_depth_matches_deep_fixed():
    """``max_depth=-1`` with roulette from depth 1 against ``max_depth=48`` without roulette
    (``rr_depth=48``): with albedo 0.5 paths longer than 48 carry < 1e-14 of the light, so the
    two expectations agree; roulette is throughput-based and must not bias (README). The box is
    diffuse only (a glossy ball's noise made a 10 % bias undetectable at this budget; with it,
    8 x 8 passes of path / rr / deep agreed within 3 %), so bslc_bpt would be lvc_bpt here
    (no eligible vertex: bit-identical, README); its unlimited depth is checked below."""
    scene = mi.load_dict(closed_box(ball=False))
    rr = integrator("lvc_bpt", max_depth=-1, rr_depth=1)
    deep = integrator("lvc_bpt", max_depth=48, rr_depth=48)
    k = 16
    spp = 16 if mi.is_spectral else 2  # spectral: one wavelength sample per pass (lvc_bpt.py)
    a = np.stack([render(scene, rr, seed=s, spp=spp) for s in range(k)])
    assert_finite(a[-1], rr, "max_depth=-1")
    b = np.stack([render(scene, deep, seed=100 + s, spp=spp) for s in range(k)])
    assert_finite(b[-1], deep, "max_depth=48")
    assert np.isfinite(a).all() and np.isfinite(b).all()
    assert_regions_agree(a, b, "lvc_bpt_rr_vs_deep", blocks=(2, 2), max_detectable_rel=0.08)


def test_unlimited_depth_bslc_finite():
    """bslc_bpt with unlimited depth and roulette from depth 1 on the box with the glossy ball."""
    scene = mi.load_dict(closed_box())
    integ = integrator("bslc_bpt", max_depth=-1, rr_depth=1)
    img = render(scene, integ, spp=2)
    assert_finite(img, integ, "bslc_bpt max_depth=-1")
    assert integ.last_stats["eligible_vertices"] > 0 and img.mean() > 0


# ------------------------------------------------------------------------------------------------
# Determinism



@pytest.mark.parametrize("kind,backend", [("lvc_bpt", None), ("bslc_bpt", "drjit"),
                                          ("bslc_bpt", "native")])
def test_same_seed_bit_identical(kind, backend):
    """The same seed gives the same bits: twice with one integrator object (its adapted state,
    e.g. the cache size guess and c, must not leak into the next render) and with a fresh one.
    ``bslc_c`` is automatic here, so c adapts within the render."""
    if backend == "native":
        from bsblc_mi import native
        if not native.available():
            pytest.skip("native extension not built")
    params = {} if backend is None else {"culling_backend": backend, "bslc_c": 0.0}
    scene = mi.load_dict(floor_wall_scene(ggx(0.05), diffuse()))
    integ = integrator(kind, **params)
    first = render(scene, integ, seed=7, spp=3)
    assert_finite(first, integ, f"{kind} {backend}")
    other = render(scene, integ, seed=8, spp=3)
    assert not np.array_equal(first, other)
    fresh = render(scene, integrator(kind, **params), seed=7, spp=3)
    assert np.array_equal(first, fresh)
    for _ in range(4):  # the failure seen was intermittent: several tries
        again = render(scene, integ, seed=7, spp=3)
        assert np.array_equal(first, again), float(np.abs(first - again).max())


@pytest.mark.parametrize("kind", INTEGRATORS)
def test_same_seed_bit_identical_multithreaded(kind):
    """As above at 128 x 128 in a closed box: the light-tracing splats (~60 k vertices) and the
    eye pass span several of Dr.Jit's CPU work blocks, so adds into one pixel from several
    threads would change the bits from run to run (they did, before lvc_bpt's ordered
    splats). Each strategy image is compared."""
    scene = mi.load_dict(closed_box(res=128))
    integ = integrator(kind, strategy_images=True)
    images = []
    for _ in range(4):
        render(scene, integ, seed=3, spp=2)
        images.append({k: np.asarray(v) for k, v in integ.strategy_images.items()})
    assert integ.last_stats["cache_vertices"] > 2 * 16384
    for again in images[1:]:
        for key, value in images[0].items():
            assert np.array_equal(value, again[key]), (key, float(np.abs(value - again[key]).max()))


@pytest.mark.parametrize("kind", INTEGRATORS)
def test_same_seed_bit_identical_with_a_gaussian_filter(kind):
    """Mitsuba's default filter (gaussian) adds each eye sample into several pixels, so adds of
    two threads meet in a pixel in every pass: those puts run in lane order on one thread
    (lvc_bpt.in_lane_order), and same-seed images are bit-identical with it too (before the
    ninth session every strategy image differed from run to run)."""
    scene_dict = closed_box(res=64)
    scene_dict["sensor"]["film"]["rfilter"] = {"type": "gaussian"}
    scene = mi.load_dict(scene_dict)
    integ = integrator(kind, strategy_images=True)
    images = []
    for _ in range(4):
        render(scene, integ, seed=3, spp=2)
        images.append({k: np.asarray(v) for k, v in integ.strategy_images.items()})
    for again in images[1:]:
        for key, value in images[0].items():
            assert np.array_equal(value, again[key]), (key, float(np.abs(value - again[key]).max()))


def test_backends_bit_identical():
    """Both culling backends accept the same pairs (CULLING_SPEC), so the images agree bit for
    bit."""
    from bsblc_mi import native
    if not native.available():
        pytest.skip("native extension not built")
    scene = mi.load_dict(floor_wall_scene(ggx(0.05), diffuse()))
    images = [render(scene, integrator("bslc_bpt", culling_backend=b), seed=5, spp=2)
              for b in ("drjit", "native")]
    assert np.array_equal(images[0], images[1])


# ------------------------------------------------------------------------------------------------
# Spectral variant

SPECTRAL_SCRIPT = textwrap.dedent("""
    import json, numpy as np, mitsuba as mi
    mi.set_variant("llvm_ad_spectral")
    import bsblc_mi  # registers the integrators for this variant
    import test_stress as ts
    out = {}
    for alpha in (1e-4, 0.05):
        scene = mi.load_dict(ts.floor_wall_scene(ts.ggx(alpha), ts.diffuse()))
        for kind in ts.INTEGRATORS:
            integ = ts.integrator(kind)
            img = np.asarray(mi.render(scene, integrator=integ, seed=0, spp=2))
            out[f"{kind}_{alpha}"] = [bool(np.isfinite(img).all()), float(img.mean()),
                                      int(integ.last_stats["nonfinite_samples"])]
    print("RESULT", json.dumps(out))
""")


def test_spectral_variant():
    """A small scene in ``llvm_ad_spectral`` (its own process: the variant is global)."""
    if "llvm_ad_spectral" not in mi.variants():
        pytest.skip("llvm_ad_spectral not built")
    here = os.path.dirname(os.path.abspath(__file__))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([here, os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, "-c", SPECTRAL_SCRIPT], capture_output=True, text=True,
                          env=env, cwd=here, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    import json
    line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")][-1]
    result = json.loads(line[len("RESULT "):])
    for key, (finite, mean, n_bad) in result.items():
        assert finite and n_bad == 0, (key, finite, mean, n_bad)
        assert mean > 0, key


# ------------------------------------------------------------------------------------------------
# Large cache (slow)

@pytest.mark.slow
@pytest.mark.parametrize("kind", INTEGRATORS)
def test_ten_million_vertex_cache(kind):
    """1024 x 1024 pixels, 4 light paths each, in a closed box: ~10 M cached vertices in one
    pass. Completes, finite; prints the peak resident memory (ru_maxrss)."""
    scene = mi.load_dict(closed_box(res=1024))
    n_light = 1024 * 1024 * 4
    # Accepted connections grow as c |C|: scale the fixed c down with the cache (BSLC_C is set
    # for RES x RES light paths), or the lobes would gather ~1e9 candidates.
    extra = {"bslc_c": BSLC_C * RES * RES / n_light} if kind == "bslc_bpt" else {}
    integ = integrator(kind, light_paths=4, max_depth=5, **extra)
    img = render(scene, integ, seed=0, spp=1)
    stats = integ.last_stats
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"\n{kind}: {stats['cache_vertices']} cached vertices, "
          f"{stats['bytes_per_cached_vertex']} B each, peak RSS {peak_mib:.0f} MiB, "
          f"render {stats['render_s']:.1f} s, stats {stats}")
    assert_finite(img, integ, f"{kind}, 10 M vertex cache")
    assert stats["cache_vertices"] >= 8_000_000
    if kind == "bslc_bpt":
        assert stats["accepted"] > 0 and stats["eligible_vertices"] > 0


def test_too_large_c_names_the_parameter():
    """A fixed ``bslc_c`` far too large for the cache gives a clear error naming the parameter
    (not Dr.Jit's array-size limit); the candidate budget follows ``memory_budget_mb``."""
    scene = mi.load_dict(closed_box())
    integ = integrator("bslc_bpt", bslc_c=1e6, memory_budget_mb=1.0)
    with pytest.raises(Exception) as info:
        render(scene, integ, spp=1)
    err = info.value
    while err.__cause__ is not None and "bslc_c" not in str(err):
        err = err.__cause__
    assert "bslc_c" in str(err) and "memory_budget_mb" in str(err), str(info.value)


@pytest.mark.slow
@pytest.mark.parametrize("kind", INTEGRATORS)
@pytest.mark.parametrize("alpha", ROUGHNESS)
def test_roughness_many_passes(kind, alpha):
    """The roughness sweep with more passes and a larger image (rare paths)."""
    scene = mi.load_dict(floor_wall_scene(ggx(alpha), diffuse()) | {
        "sensor": camera([0, 1, 3], [0, 0, 0], 40, res=64)})
    integ = integrator(kind, max_depth=-1)
    img = render(scene, integ, spp=32)
    assert_finite(img, integ, f"{kind}, alpha {alpha}, 32 passes")
