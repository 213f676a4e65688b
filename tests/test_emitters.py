"""Tests of bsblc_mi.emitters: the densities of EmitterTable for every supported emitter type,
against analytic values (point 1 / (4 pi), spot uniform cone, area cos / (pi A), infinite lights
over a disk of the scene's bounding-sphere radius) and against the weights of Mitsuba's own
``sample_ray``: ``weight * emission_pdf_w / pick == Le cos`` (area) or ``Le`` (others)."""
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from bsblc_mi.emitters import (AREA, DIRECTIONAL, DIRECTIONAL_AREA, ENVIRONMENT, POINT,
                               PROJECTOR, SPOT, EmitterTable, UnsupportedEmitterError,
                               light_point_interaction)

from _stats import diffuse_box, open_ground

N = 4096
SPOT_CUTOFF, SPOT_BEAM = 30.0, 20.0
LIGHT_HALF = 0.25
#: A projector of a strongly non-uniform 8 x 6 image down onto the box's floor.
_PROJECTED = (np.random.default_rng(4).random((6, 8, 3)) ** 3 + 0.01).astype(np.float32)
_PROJECTOR_TO_WORLD = mi.ScalarTransform4f().look_at(origin=[0.2, 0.7, 0.3],
                                                     target=[0, -1, -0.2], up=[0, 0, 1])


def projector_light(**change) -> dict:
    """The projector's dict, with a bitmap of its own: Mitsuba's spectral variants convert a
    ``mi.Bitmap`` given to a texture in place (to spectral coefficients), so a shared one made
    every later scene project another image (seen as same-seed renders that differed)."""
    return dict({"type": "projector", "fov": 50, "scale": 3.0, "to_world": _PROJECTOR_TO_WORLD,
                 "irradiance": {"type": "bitmap", "bitmap": mi.Bitmap(_PROJECTED.copy())}},
                **change)


def _samples(seed: int):
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(seed, N)
    return sampler


def _single_emitter(scene: mi.Scene):
    (emitter,) = scene.emitters()
    return emitter, mi.EmitterPtr(emitter)


SCENES = {
    "area": lambda env: diffuse_box(light_size=LIGHT_HALF, occluder=False),
    "point": lambda env: diffuse_box(area_light=False, occluder=False, emitter={
        "type": "point", "position": [0.1, 0.5, -0.2],
        "intensity": {"type": "rgb", "value": [2, 3, 4]}}),
    "spot": lambda env: diffuse_box(area_light=False, occluder=False, emitter={
        "type": "spot", "cutoff_angle": SPOT_CUTOFF, "beam_width": SPOT_BEAM,
        "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0.9, 0], target=[0.2, -1, 0.1],
                                                   up=[0, 0, 1]),
        "intensity": {"type": "rgb", "value": [5, 5, 5]}}),
    "directional": lambda env: open_ground(emitter={
        "type": "directional", "direction": [0.3, -1, -0.4],
        "irradiance": {"type": "rgb", "value": [1, 2, 3]}}),
    "constant": lambda env: open_ground(emitter={
        "type": "constant", "radiance": {"type": "rgb", "value": [0.5, 1, 2]}}),
    "envmap": lambda env: open_ground(emitter={"type": "envmap", "filename": env}),
    "sunsky": lambda env: open_ground(emitter={"type": "sunsky", "hour": 15.0}),
    "projector": lambda env: diffuse_box(area_light=False, occluder=False,
                                         emitter=projector_light()),
}

KINDS = {"area": AREA, "point": POINT, "spot": SPOT, "directional": DIRECTIONAL,
         "constant": ENVIRONMENT, "envmap": ENVIRONMENT, "sunsky": ENVIRONMENT,
         "projector": PROJECTOR}
DELTA = ("point", "spot", "directional", "projector")
FINITE = ("area", "point", "spot", "projector")


@pytest.fixture(scope="module", params=list(SCENES))
def case(request, env_file):
    name = request.param
    scene = mi.load_dict(SCENES[name](env_file))
    return name, scene, EmitterTable(scene)


def _disk_radius(scene: mi.Scene) -> float:
    # Mitsuba's infinite emitters enlarge the bounding sphere by a relative RayEpsilon.
    return float(scene.bbox().bounding_sphere().radius)


def _analytic_emission_pdf(name, scene, ray, it) -> np.ndarray:
    """Independent emission density of ``ray`` (pick excluded, single emitter)."""
    if name == "point":
        return np.full(N, 1.0 / (4 * math.pi))
    if name == "spot":
        return np.full(N, 1.0 / (2 * math.pi * (1 - math.cos(math.radians(SPOT_CUTOFF)))))
    if name == "area":
        n = np.array([0.0, -1.0, 0.0])
        cos = np.abs(n @ np.asarray(ray.d, dtype=np.float64))
        return cos / math.pi / (2 * LIGHT_HALF) ** 2
    disk = 1.0 / (math.pi * _disk_radius(scene) ** 2)
    if name == "directional":
        return np.full(N, disk)
    if name == "constant":
        return np.full(N, disk / (4 * math.pi))
    return None  # envmap, sunsky: checked through Mitsuba's weights only


def test_kind_flags(case):
    name, scene, table = case
    _, ptr = _single_emitter(scene)
    active = mi.Bool(True)
    kind = table.lookup(ptr, active)[0]
    assert int(dr.ravel(kind)[0]) == KINDS[name]
    assert bool(table.is_delta(ptr, active)[0]) == (name in DELTA)
    assert bool(table.is_finite(ptr, active)[0]) == (name in FINITE)
    assert float(dr.ravel(table.lookup(ptr, active)[3])[0]) == pytest.approx(1.0)


def test_emission_pdf_matches_analytic_and_sample_ray_weight(case):
    """Rays from Mitsuba's ``sample_ray``: the table's density equals the analytic one, and
    Mitsuba's weight times it gives back the emitted radiance (times the light's cosine)."""
    name, scene, table = case
    emitter, _ = _single_emitter(scene)
    ptr = dr.full(mi.EmitterPtr, emitter, N)
    sampler = _samples(3)
    pos, direction = sampler.next_2d(), sampler.next_2d()
    ray, weight = emitter.sample_ray(0.0, 0.5, pos, direction)
    active = dr.all(weight > 0)
    finite = name in FINITE
    it = light_point_interaction(ray, mi.Bool(not finite))
    if name == "area":
        ps, _ = emitter.sample_position(0.0, pos)
        cos_light = dr.abs(dr.dot(ps.n, ray.d))
        # sample_ray spawns the ray a ray-epsilon off the light
        np.testing.assert_allclose(np.asarray(ps.p), np.asarray(ray.o), atol=1e-3)
    else:
        cos_light = mi.Float(1.0)
    pdf = np.asarray(table.emission_pdf_w(ptr, it, ray.d, cos_light, active), dtype=np.float64)
    ok = np.asarray(active, dtype=bool)
    assert ok.mean() > 0.5
    expected = _analytic_emission_pdf(name, scene, ray, it)
    if expected is not None:
        np.testing.assert_allclose(pdf[ok], expected[ok], rtol=2e-3)
    if mi.is_spectral:
        # sample_ray's weight belongs to its own wavelength sample (with 1 / pdf(lambda)); the
        # light pass re-evaluates the emission at the pass's wavelengths instead
        # (lvc_bpt.trace_light_paths), which the spectral convergence tests check.
        return
    # Le along the ray, from Mitsuba's evaluation routines
    if name == "area":
        si = dr.zeros(mi.SurfaceInteraction3f, N)
        si.p, si.n, si.sh_frame = ray.o, ps.n, mi.Frame3f(ps.n)
        si.wi = si.to_local(ray.d)
        le = emitter.eval(si) * cos_light
    elif name in ("constant", "envmap", "sunsky"):
        si = dr.zeros(mi.SurfaceInteraction3f, N)
        si.wi = ray.d  # an escaped eye ray's wi: the environment lies along -wi
        le = emitter.eval(si) + mi.Spectrum(dr.zeros(mi.Float, N))
    else:
        le = None  # delta lights: the intensity (times the spot falloff) is checked below
    recon = np.asarray(weight * mi.Float(pdf), dtype=np.float64)
    if le is not None:
        le = np.asarray(le, dtype=np.float64)
        if name in ("envmap", "sunsky"):
            # A few samples on texel borders or near the poles differ by a few percent between
            # Mitsuba's warp density and its sample weight (float32); the rest agree tightly.
            close = np.all(np.isclose(recon, le, rtol=5e-3, atol=1e-6), axis=0)
            assert close[ok].mean() > 0.998, close[ok].mean()
        else:
            np.testing.assert_allclose(recon[:, ok], le[:, ok], rtol=5e-3, atol=1e-6)
    elif name == "point":
        np.testing.assert_allclose(recon[:, ok], np.array([[2], [3], [4]]) * np.ones((1, ok.sum())),
                                   rtol=1e-4)
    elif name == "spot":
        # inside the beam width the falloff is 1
        axis = np.array([0.2, -1.9, 0.1]) / np.linalg.norm([0.2, -1.9, 0.1])
        inside = ok & (axis @ np.asarray(ray.d, dtype=np.float64)
                       > math.cos(math.radians(SPOT_BEAM)) + 1e-3)
        assert inside.sum() > N // 8
        np.testing.assert_allclose(recon[:, inside], 5.0, rtol=1e-4)
    elif name == "directional":
        np.testing.assert_allclose(recon[:, ok], np.array([[1], [2], [3]]) * np.ones((1, ok.sum())),
                                   rtol=2e-3)
    elif name == "projector":
        # The intensity along the ray, by another of Mitsuba's routines: the NEE weight from a
        # point one unit along it (I / 1^2).
        it = dr.zeros(mi.Interaction3f, N)
        it.p = ray.o + ray.d
        _, intensity = emitter.sample_direction(it, mi.Point2f(0.5))
        np.testing.assert_allclose(recon[:, ok], np.asarray(intensity, np.float64)[:, ok],
                                   rtol=2e-3)


def test_direct_pdf_matches_nee(case):
    """The NEE density of the table equals ``sample_emitter_direction``'s own: solid angle for
    area and environment lights (analytic for the area light: d^2 / (A cos)), the pick
    probability for delta lights."""
    name, scene, table = case
    ref = dr.zeros(mi.SurfaceInteraction3f, N)
    sampler = _samples(5)
    u = sampler.next_2d()
    # receivers on the floor (y = -1 in the box, 0 on the ground)
    floor_y = -1.0 if name in FINITE else 0.0
    ref.p = mi.Point3f(1.6 * u.x - 0.8, floor_y + 1e-3, 1.6 * u.y - 0.8)
    ref.n = mi.Normal3f(0, 1, 0)
    ref.sh_frame = mi.Frame3f(ref.n)
    ref.wi = mi.Vector3f(0, 0, 1)
    ds, _ = scene.sample_emitter_direction(ref, sampler.next_2d(), False)
    ok = np.asarray(ds.pdf > 0, dtype=bool) if name not in DELTA else np.ones(N, dtype=bool)
    pdf = np.asarray(table.direct_pdf(scene, ref, ds, mi.Bool(True)), dtype=np.float64)
    if name in DELTA:
        np.testing.assert_allclose(pdf, 1.0)
        assert bool(dr.all(ds.delta))
        return
    np.testing.assert_allclose(pdf[ok], np.asarray(ds.pdf, dtype=np.float64)[ok], rtol=2e-3)
    if name == "area":
        cos = np.abs(np.sum(np.asarray(ds.n, dtype=np.float64) * np.asarray(ds.d), axis=0))
        dist = np.asarray(ds.dist, dtype=np.float64)
        np.testing.assert_allclose(pdf[ok], (dist ** 2 / (cos * (2 * LIGHT_HALF) ** 2))[ok],
                                   rtol=2e-3)
    if name == "constant":
        np.testing.assert_allclose(pdf[ok], 1 / (4 * math.pi), rtol=1e-4)


@pytest.mark.parametrize("flip", [True, False])
def test_direct_pdf_of_a_sphere_light_matches_its_sampler(flip):
    """A sphere light's NEE density equals the one its ``sample_direction`` used, also from
    points on the sphere itself (an emitting sphere that receives its own light, or a point
    just outside a lamp) and from points at a distance. Mitsuba's ``pdf_direction`` decides
    inside or outside by another test and disagrees for many points on the sphere, which biased
    the MIS sums (the sphere furnace in test_lvc_bpt.py)."""
    scene = mi.load_dict({"type": "scene", "second": {  # the light is not emitter 0
        "type": "point", "position": [5, 5, 5], "intensity": {"type": "rgb", "value": 1}},
        "sphere": {"type": "sphere", "flip_normals": flip,
                   "to_world": mi.ScalarTransform4f().translate([0.3, -0.2, 0.1]).scale(1.3),
                   "emitter": {"type": "area"}}})
    table = EmitterTable(scene)
    sphere = next(s for s in scene.shapes() if s.is_emitter())
    sampler = _samples(9)
    on_sphere = sphere.sample_position(0.0, sampler.next_2d())
    ref = dr.zeros(mi.SurfaceInteraction3f, N)
    # half of the points on the sphere (as sampled: some fall numerically outside), half at
    # 1.5 to 3 radii from its centre (outside, so that the cone is sampled)
    lane = dr.arange(mi.UInt32, N)
    scale = dr.select(lane < N // 2, 1.0, 1.5 + 1.5 * sampler.next_1d())
    ref.p = mi.Point3f(0.3, -0.2, 0.1) + (on_sphere.p - mi.Point3f(0.3, -0.2, 0.1)) * scale
    ref.n = on_sphere.n
    ds, _ = scene.sample_emitter_direction(ref, sampler.next_2d(), False)
    pdf = np.asarray(table.direct_pdf(scene, ref, ds, mi.Bool(True)), dtype=np.float64)
    on_light = np.asarray(ds.emitter == mi.EmitterPtr(sphere.emitter()), dtype=bool)
    np.testing.assert_allclose(pdf[~on_light], 0.5)  # the point light: its pick probability
    # The light emits on the side its normal faces: elsewhere its density is 0, as Mitsuba's
    # pdf_emitter_direction has it (the sample's weight is 0 there, its pdf is not).
    ok = on_light & np.asarray((ds.pdf > 0) & (dr.dot(ds.d, ds.n) < 0), dtype=bool)
    assert ok[: N // 2].sum() > 100 and ok[N // 2:].sum() >= (0 if flip else 100)
    np.testing.assert_allclose(pdf[ok], np.asarray(ds.pdf, dtype=np.float64)[ok], rtol=1e-5)
    assert np.all(pdf[on_light & ~ok] == 0)


def test_pick_probability_with_two_emitters():
    """Sampling weights 1 and 3: the table's pick pmf equals Mitsuba's ``pdf_emitter``."""
    scene = mi.load_dict(diffuse_box(occluder=False, emitter={
        "type": "point", "position": [0, 0.5, 0], "sampling_weight": 3.0,
        "intensity": {"type": "rgb", "value": [1, 1, 1]}}))
    table = EmitterTable(scene)
    for i, e in enumerate(scene.emitters()):
        pick = float(dr.ravel(table.lookup(mi.EmitterPtr(e), mi.Bool(True))[3])[0])
        assert pick == pytest.approx(float(dr.ravel(scene.pdf_emitter(mi.UInt32(i)))[0]), rel=1e-6)
    assert sorted(float(dr.ravel(table.lookup(mi.EmitterPtr(e), mi.Bool(True))[3])[0])
                  for e in scene.emitters()) == pytest.approx([0.25, 0.75])


@pytest.mark.parametrize("fov", [30.0, 70.0])
def test_projector_of_a_uniform_image_has_the_analytic_density(fov):
    """A projector of a constant irradiance draws its image uniformly: the density of a
    direction at the angle theta to its axis is ``1 / (A cos^3 theta)`` with the image area
    ``A = (2 tan(fov / 2))^2`` on the plane at unit distance (a square image), and 0 outside
    the image."""
    scene = mi.load_dict(diffuse_box(area_light=False, occluder=False, emitter={
        "type": "projector", "fov": fov, "irradiance": 2.0,
        "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0.5, 0], target=[0, -1, 0],
                                                   up=[0, 0, 1])}))
    table = EmitterTable(scene)
    emitter, _ = _single_emitter(scene)
    ptr = dr.full(mi.EmitterPtr, emitter, N)
    d = mi.warp.square_to_uniform_hemisphere(_samples(7).next_2d())
    d = mi.Vector3f(d.x, -d.z, d.y)  # the hemisphere around the axis (0, -1, 0)
    it = light_point_interaction(mi.Ray3f(mi.Point3f(0, 0.5, 0), d), mi.Bool(False))
    pdf = np.asarray(table.emission_pdf_w(ptr, it, d, mi.Float(1.0), mi.Bool(True)), np.float64)
    dn = np.asarray(d, np.float64)
    cos = -dn[1]
    half = math.tan(math.radians(fov) / 2)
    inside = (np.abs(dn[0] / cos) < half * 0.999) & (np.abs(dn[2] / cos) < half * 0.999)
    outside = (np.abs(dn[0] / cos) > half * 1.001) | (np.abs(dn[2] / cos) > half * 1.001)
    assert inside.sum() > N // 40 and outside.sum() > N // 40
    np.testing.assert_allclose(pdf[inside], 1.0 / ((2 * half) ** 2 * cos[inside] ** 3), rtol=1e-4)
    assert np.all(pdf[outside] == 0)


@pytest.mark.parametrize("change, message", [
    ({"to_world": _PROJECTOR_TO_WORLD @ mi.ScalarTransform4f().scale(2)}, "scales"),
    ({"irradiance": {"type": "checkerboard"}}, "Checkerboard")])
def test_projector_that_mitsuba_cannot_render_consistently_is_rejected(change, message):
    """A scaled projector (Mitsuba's path renders 2x what its ptracer does at scale 2: its
    sample_direction grows with the scale, its sample_ray does not) and a procedural image
    (Mitsuba's projector cannot sample it) raise with the reason and the fix."""
    scene = mi.load_dict(diffuse_box(area_light=False, occluder=False,
                                     emitter=projector_light(**change)))
    with pytest.raises(UnsupportedEmitterError, match=f"projector.*{message}.*(remove|use)"):
        EmitterTable(scene)


_SPOT_POSE = mi.ScalarTransform4f().look_at(origin=[0, 1.5, 0], target=[0, 0, 0], up=[0, 0, 1])
_SKY_POSE = mi.ScalarTransform4f().rotate([1, 0, 0], 90)


def _envmap(to_world) -> dict:
    image = np.ones((8, 16, 3), np.float32)
    image[:4] = 3.0
    return {"type": "envmap", "bitmap": mi.Bitmap(image), "to_world": to_world}


@pytest.mark.parametrize("emitter, message", [
    ({"type": "spot", "to_world": _SPOT_POSE @ mi.ScalarTransform4f().scale([1, 3, 1])},
     "'spot' light whose to_world scales its axes .lengths 1, 3, 1.*uniform scale is fine"),
    ({"type": "directional", "to_world": _SPOT_POSE @ mi.ScalarTransform4f().scale(2)},
     "'directional' light whose to_world scales.*rotation only"),
    (lambda: _envmap(_SKY_POSE @ mi.ScalarTransform4f().scale(2)),
     "'envmap' light whose to_world scales.*rotation only"),
    ({"type": "sunsky", "to_world": _SKY_POSE @ mi.ScalarTransform4f().scale([1, 1, 2])},
     "'sunsky' light whose to_world scales.*rotation only"),
    ({"type": "directional", "to_world": mi.ScalarTransform4f(  # unit axes, not orthogonal
        [[1, 0.6, 0, 0], [0, 0.8, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])},
     "'directional' light whose to_world shears its axes"),
    ({"type": "spot", "to_world": _SPOT_POSE @ mi.ScalarTransform4f().rotate([0.3, 1, 0.2], 30)},
     "'spot' light whose to_world scales.*unit axis")],
    ids=["spot non-uniform", "directional", "envmap", "sunsky", "shear", "rotate axis"])
def test_light_that_mitsuba_renders_inconsistently_when_scaled_is_rejected(emitter, message):
    """Scaled, these lights' sampled directions keep the scale's length in Mitsuba 3.9, and
    its path and ptracer disagree (emitters._POSE_ONLY gives the measured means): a clear
    error instead of an image that matches neither."""
    emitter = emitter() if callable(emitter) else emitter
    scene = mi.load_dict(open_ground(emitter=emitter))
    with pytest.raises(UnsupportedEmitterError, match=message):
        EmitterTable(scene)


@pytest.mark.parametrize("emitter", [
    {"type": "spot", "to_world": _SPOT_POSE @ mi.ScalarTransform4f().scale(2)},
    {"type": "spot", "to_world": _SPOT_POSE},
    {"type": "directional", "direction": [0.3, -1, 0.2]},
    {"type": "directional", "to_world": _SPOT_POSE},
    lambda: _envmap(_SKY_POSE @ mi.ScalarTransform4f().rotate([0, 1, 0], 30)),
    {"type": "sunsky", "to_world": _SKY_POSE},
    {"type": "constant"},
    {"type": "directional", "to_world": mi.ScalarTransform4f(  # a rotation to three decimals
        [[0.707, -0.707, 0, 0], [0.707, 0.707, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])},
    {"type": "spot", "to_world": _SPOT_POSE @ mi.ScalarTransform4f().scale([-1, 1, 1])}],
    ids=["spot uniform scale", "spot", "directional", "directional pose", "envmap", "sunsky",
         "constant", "three decimals", "reflection"])
def test_light_with_a_pose_is_accepted(emitter):
    emitter = emitter() if callable(emitter) else emitter
    EmitterTable(mi.load_dict(open_ground(emitter=emitter)))


def test_unsupported_emitter_is_rejected():
    scene = mi.load_dict(open_ground(emitter={"type": "timed_sunsky"}))
    with pytest.raises(UnsupportedEmitterError, match="not supported"):
        EmitterTable(scene)


def directional_area_box(res: int = 32, spp: int = 4) -> dict:
    """The diffuse box lit by a 0.6 x 0.6 directional area light under its ceiling, which
    emits straight down (radiance 5)."""
    d = diffuse_box(res=res, spp=spp, area_light=False)
    d["collimated"] = {
        "type": "rectangle", "emitter": {"type": "directionalarea",
                                         "radiance": {"type": "rgb", "value": [5, 4, 3]}},
        "to_world": mi.ScalarTransform4f().translate([0, 0.99, 0]).rotate([1, 0, 0], 90)
        .scale([0.3, 0.3, 1])}
    return d


def test_directional_area_light_densities():
    """A directional area light: delta (its direction) and finite; its rays start at a point
    drawn by area (density 1 / A), where Mitsuba's weight times that density gives back the
    radiance, which the table also evaluates from the light's texture; NEE cannot sample it
    (direct density 0, as Mitsuba's own pdf 0)."""
    scene = mi.load_dict(directional_area_box())
    table = EmitterTable(scene)
    emitter, _ = _single_emitter(scene)
    ptr = dr.full(mi.EmitterPtr, emitter, N)
    active = mi.Bool(True)
    assert int(dr.ravel(table.lookup(ptr, active)[0])[0]) == DIRECTIONAL_AREA
    assert np.all(np.asarray(table.is_delta(ptr, active) & table.is_finite(ptr, active)))
    assert np.all(np.asarray(table.has_surface_point(ptr, active)))
    sampler = _samples(3)
    pos = sampler.next_2d()
    ray, weight = emitter.sample_ray(0.0, 0.5, pos, sampler.next_2d())
    ps, _ = emitter.sample_position(0.0, pos)
    np.testing.assert_allclose(np.asarray(ps.p), np.asarray(ray.o), atol=1e-3)
    np.testing.assert_allclose(np.asarray(ray.d) * np.ones((1, N)), np.asarray(ps.n) * np.ones((1, N)),
                               atol=1e-6)
    it = light_point_interaction(ray, mi.Bool(False))
    pdf = np.asarray(table.emission_pdf_w(ptr, it, ray.d, mi.Float(1.0), active), np.float64)
    np.testing.assert_allclose(pdf, 1.0 / 0.6 ** 2, rtol=1e-5)
    si = mi.SurfaceInteraction3f(ps, ray.wavelengths)
    radiance = table.directional_area_radiance(ptr, si, active)  # at sample_ray's wavelengths
    if mi.is_spectral:  # (sample_ray's weight holds 1 / pdf(lambda))
        assert np.all(np.asarray(radiance) > 0)
    else:
        np.testing.assert_allclose(np.asarray(weight * mi.Float(pdf)),
                                   np.array([[5], [4], [3]]) * np.ones((1, N)), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(radiance), np.asarray(weight * mi.Float(pdf)),
                                   rtol=1e-5)
    ref = dr.zeros(mi.SurfaceInteraction3f, N)
    ref.p = mi.Point3f(1.6 * pos.x - 0.8, -1.0 + 1e-3, 1.6 * pos.y - 0.8)
    ref.n = mi.Normal3f(0, 1, 0)
    ds, nee_weight = scene.sample_emitter_direction(ref, sampler.next_2d(), False)
    assert np.all(np.asarray(ds.pdf) == 0) and np.all(np.asarray(nee_weight) == 0)
    ds.emitter = ptr
    assert np.all(np.asarray(table.direct_pdf(scene, ref, ds, active)) == 0)


def test_scene_without_emitter_is_rejected():
    d = diffuse_box(area_light=False, occluder=False)
    with pytest.raises(ValueError, match="no emitter"):
        EmitterTable(mi.load_dict(d))


def _textured_light_scene(shape: str) -> mi.Scene:
    texels = np.full((8, 8, 3), 0.05, dtype=np.float32)  # in [0, 1]: spectral upsampling
    texels[:4, :4] = 1.0
    texels[6:, 2:5] = 0.005
    return mi.load_dict({"type": "scene", "light": {
        "type": shape,
        "to_world": mi.ScalarTransform4f().translate([0, 1, 0]).rotate([1, 0, 0], 90).scale(0.5),
        "emitter": {"type": "area", "radiance": {"type": "bitmap",
                                                   "bitmap": mi.Bitmap(texels)}}}})


@pytest.mark.parametrize("shape", ["rectangle", "cube"])
def test_textured_area_light_densities_match_its_sampler(shape):
    """A textured area light samples its points by the texture: the emission density's
    position part equals ``sample_position``'s density (which varies 200x over this light in
    RGB; the uniform 1 / area used before was off by up to 57x), ``sample_ray``'s weight times
    the density gives back ``Le cos`` at the point, and the NEE density equals
    ``sample_emitter_direction``'s."""
    scene = _textured_light_scene(shape)
    table = EmitterTable(scene)
    emitter, _ = _single_emitter(scene)
    assert table.has_textured
    ptr = dr.full(mi.EmitterPtr, emitter, N)
    sampler = _samples(3)
    pos, direction = sampler.next_2d(), sampler.next_2d()
    ray, weight = emitter.sample_ray(0.0, 0.5, pos, direction)
    ps, _ = emitter.sample_position(0.0, pos)
    cos_light = dr.abs(dr.dot(ps.n, ray.d))
    it = light_point_interaction(ray, mi.Bool(False))
    pdf = table.emission_pdf_w(ptr, it, ray.d, cos_light, mi.Bool(True), ps)
    ok = np.asarray((ps.pdf > 0) & (cos_light > 1e-3), dtype=bool)
    assert ok.mean() > 0.9
    position = np.asarray(pdf * dr.pi / cos_light, dtype=np.float64)
    np.testing.assert_allclose(position[ok], np.asarray(ps.pdf, dtype=np.float64)[ok], rtol=1e-4)
    assert np.max(np.asarray(ps.pdf)[ok]) > 5 * np.min(np.asarray(ps.pdf)[ok])  # textured
    if not mi.is_spectral:  # spectral: sample_ray's weight has its own wavelengths
        si = dr.zeros(mi.SurfaceInteraction3f, N)
        si.p, si.n, si.uv, si.sh_frame = ps.p, ps.n, ps.uv, mi.Frame3f(ps.n)
        si.wi = si.to_local(ray.d)
        le = np.asarray(emitter.eval(si) * cos_light, dtype=np.float64)
        recon = np.asarray(weight * pdf, dtype=np.float64)
        np.testing.assert_allclose(recon[:, ok], le[:, ok], rtol=5e-3, atol=1e-6)
    # NEE from receivers around the light, facing it
    ref = dr.zeros(mi.SurfaceInteraction3f, N)
    around = mi.warp.square_to_uniform_sphere(sampler.next_2d())
    ref.p = mi.Point3f(0, 1, 0) + 2.0 * around
    ref.n = mi.Normal3f(-around)
    ds, _ = scene.sample_emitter_direction(ref, sampler.next_2d(), False)
    nee_ok = np.asarray(ds.pdf > 0, dtype=bool)
    assert nee_ok.mean() > 0.1
    direct = np.asarray(table.direct_pdf(scene, ref, ds, mi.Bool(True)), dtype=np.float64)
    np.testing.assert_allclose(direct[nee_ok], np.asarray(ds.pdf, dtype=np.float64)[nee_ok],
                               rtol=1e-4)


@pytest.mark.parametrize("shape", ["sphere", "disk", "cylinder"])
def test_textured_area_light_on_an_analytic_shape_is_rejected(shape):
    with pytest.raises(UnsupportedEmitterError, match="textured.*use a mesh"):
        EmitterTable(_textured_light_scene(shape))


def test_infinite_lights_use_the_scenes_sphere_next_to_a_sphere_light():
    """A sphere area light's own centre and radius (read for its NEE density) once replaced the
    scene's bounding sphere that a constant light emits from, when it came first."""
    from bsblc_mi.emitters import scene_bounding_sphere
    scene = mi.load_dict({
        "type": "scene",
        "lamp": {"type": "sphere", "center": [0.5, 0.5, 0.0], "radius": 0.05,
                 "emitter": {"type": "area"}},
        "floor": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(3)},
        "sky": {"type": "constant"}})
    table = EmitterTable(scene)
    center, radius = scene_bounding_sphere(scene)
    assert radius > 4
    assert float(table.bsphere_radius[0]) == pytest.approx(radius)
    np.testing.assert_allclose(np.asarray(table.bsphere_center).ravel(), center, atol=1e-6)
    sky = int(dr.reinterpret_array(mi.UInt32, mi.EmitterPtr(scene.environment()))[0])
    assert float(table.inv_area[sky]) == pytest.approx(1.0 / (np.pi * radius ** 2))
