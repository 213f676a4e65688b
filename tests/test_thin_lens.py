"""Tests of bsblc_mi.thin_lens: the thin lens rebuilt from a sensor's parameters samples as the
sensor does, and lets Dr.Jit record the kernels of a thin-lens scene."""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import bsblc_mi  # noqa: F401  (registers the integrators)
from bsblc_mi.thin_lens import ThinLens, kernel_camera

from _stats import diffuse_box, load_integrator


def thin_lens_camera(**extra) -> mi.Sensor:
    """A rotated thin lens with a crop window, a near clip and a non-square film."""
    return mi.load_dict({
        "type": "thinlens", "aperture_radius": 0.1, "focus_distance": 3.0, "fov": 40,
        "near_clip": 0.5, **extra,
        "to_world": mi.ScalarTransform4f().look_at(origin=[0.3, 0.2, 4], target=[0, 0, 0],
                                                   up=[0, 1, 0]),
        "film": {"type": "hdrfilm", "width": 40, "height": 30, "crop_offset_x": 5,
                 "crop_offset_y": 3, "crop_width": 20, "crop_height": 17}})


def uniform(rng, n, lo, hi) -> mi.Float:
    return mi.Float(rng.uniform(lo, hi, n).astype(np.float32))


def test_kernel_camera_is_a_thin_lens_only_for_thin_lenses():
    assert isinstance(kernel_camera(thin_lens_camera()), ThinLens)
    perspective = mi.load_dict({"type": "perspective"})
    assert kernel_camera(perspective) is perspective


def test_sample_ray_is_the_sensors():
    """Camera rays (origin on the near clip plane, direction, extent, wavelengths and their
    weight) are the sensor's, bit for bit."""
    sensor = thin_lens_camera()
    lens = ThinLens(sensor)
    rng = np.random.default_rng(1)
    n = 4096
    pos = mi.Point2f(uniform(rng, n, 0, 1), uniform(rng, n, 0, 1))
    aperture = mi.Point2f(uniform(rng, n, 0, 1), uniform(rng, n, 0, 1))
    theirs, w_theirs = sensor.sample_ray(0.5, 0.3, pos, aperture)
    ours, w_ours = lens.sample_ray(0.5, 0.3, pos, aperture)
    for a, b in ((theirs.o, ours.o), (theirs.d, ours.d), (theirs.maxt, ours.maxt),
                 (theirs.wavelengths, ours.wavelengths), (w_theirs, w_ours)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(dr.max(theirs.maxt)[0]) > 0


def test_sample_direction_is_the_sensors():
    """The camera connection of points in front of, beside and behind the camera, some nearer
    than the near clip: the same points are valid (pdf > 0) but for those nearer than the near
    clip (only to the sensor), and there the lens point, direction,
    distance, image position, density and importance agree with the sensor's to float32
    rounding."""
    sensor = thin_lens_camera()
    lens = ThinLens(sensor)
    rng = np.random.default_rng(2)
    n = 20000
    it = dr.zeros(mi.Interaction3f, n)
    it.p = mi.Point3f(uniform(rng, n, -1.5, 1.5), uniform(rng, n, -1.2, 1.2),
                      uniform(rng, n, -2, 4.5))
    aperture = mi.Point2f(uniform(rng, n, 0, 1), uniform(rng, n, 0, 1))
    theirs, w_theirs = sensor.sample_direction(it, aperture)
    ours, w_ours = lens.sample_direction(it, aperture)
    # Points nearer than the near clip, which no camera ray reaches, are invalid here and valid
    # to Mitsuba's thin lens (its perspective camera excludes them as well).
    depth = np.asarray(mi.AffineTransform4f(lens.to_local) @ it.p)[2]
    clipped = depth < 0.5
    valid = (np.asarray(theirs.pdf) > 0) & ~clipped
    assert 0.05 < valid.mean() < 0.95  # both kinds of points are tested
    assert np.any((np.asarray(theirs.pdf) > 0) & clipped)
    np.testing.assert_array_equal(valid, np.asarray(ours.pdf) > 0)
    assert np.all(np.asarray(w_ours)[:, ~valid] == 0)
    for a, b, atol in ((theirs.p, ours.p, 1e-6), (theirs.d, ours.d, 1e-6),
                       (theirs.dist, ours.dist, 1e-5), (theirs.uv, ours.uv, 1e-4),
                       (theirs.n, ours.n, 1e-6)):
        a, b = (np.broadcast_to(x, x.shape[:-1] + (n,))  # (the axis: one lane)
                for x in (np.asarray(a), np.asarray(b)))
        np.testing.assert_allclose(a[..., valid], b[..., valid], rtol=1e-5, atol=atol)
    for a, b in ((theirs.pdf, ours.pdf), (w_theirs[0], w_ours[0])):
        np.testing.assert_allclose(np.asarray(a)[valid], np.asarray(b)[valid], rtol=2e-5)


def thin_lens_box(aperture_radius: float) -> mi.Scene:
    scene = diffuse_box(res=16, spp=1, light_size=0.5)
    scene["sensor"].update({"type": "thinlens", "aperture_radius": aperture_radius,
                            "focus_distance": 3.0})
    return mi.load_dict(scene)


def test_thin_lens_kernels_are_recorded_and_follow_the_parameters():
    """A thin-lens scene's kernels are frozen (Mitsuba's own thin lens could not be recorded:
    they fell back to tracing), give the traced kernels' image, and a changed aperture radius
    reaches the replays: the image equals a fresh traced render with that radius."""
    scene = thin_lens_box(0.2)
    integ = load_integrator("lvc_bpt", max_depth=4)
    frozen = [np.asarray(mi.render(scene, integrator=integ, spp=2, seed=s)) for s in (1, 2, 3)]
    assert not any(kernel.traced for kernel in integ._frozen.values())
    with dr.scoped_set_flag(dr.JitFlag.KernelFreezing, False):
        traced = np.asarray(mi.render(scene, integrator=load_integrator("lvc_bpt", max_depth=4),
                                      spp=2, seed=3))
    np.testing.assert_array_equal(frozen[-1], traced)
    params = mi.traverse(scene)
    params[next(k for k in params.keys() if k.endswith("aperture_radius"))] = 0.6
    params.update()
    changed = np.asarray(mi.render(scene, integrator=integ, spp=2, seed=3))
    with dr.scoped_set_flag(dr.JitFlag.KernelFreezing, False):
        reference = np.asarray(mi.render(thin_lens_box(0.6), integrator=load_integrator(
            "lvc_bpt", max_depth=4), spp=2, seed=3))
    assert not np.array_equal(changed, frozen[-1])
    np.testing.assert_array_equal(changed, reference)


def test_thin_lens_with_a_deep_near_clip_matches_path():
    """Inside a closed box, a near clip of 1.2 hides the walls next to the camera from its rays:
    light tracing must not splat them either (with Mitsuba's thin lens it did)."""
    from test_lvc_bpt import RES, SPP, compare
    scene = diffuse_box(res=RES, spp=SPP, light_size=0.5, closed=True)
    scene["sensor"].update({"type": "thinlens", "aperture_radius": 0.05, "focus_distance": 1.5,
                            "near_clip": 1.2})
    compare(mi.load_dict(scene), "path", "thin_lens_near_clip", max_depth=3)
