"""Tests of bsblc_mi.rays: Mitsuba's ray spawning at unit scale, offsets relative below it."""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from bsblc_mi import rays


def interactions(scale: float = 1.0) -> mi.SurfaceInteraction3f:
    si = dr.zeros(mi.SurfaceInteraction3f, 3)
    si.p = mi.Point3f(mi.Float([0.3, -2.0, 0.0]) * scale, mi.Float([1.5, 0.1, 0.0]) * scale,
                      mi.Float([-0.2, 4.0, 0.0]) * scale)
    si.n = dr.normalize(mi.Normal3f([0.0, 0.3, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 0.0]))
    return si


def test_unit_floor_reproduces_mitsuba():
    """floor = 1 is Mitsuba's ``Interaction::spawn_ray`` / ``spawn_ray_to`` exactly."""
    si = interactions()
    d = dr.normalize(mi.Vector3f([0.1, 0.2, -0.4], [0.3, -0.1, 0.2], [-1.0, 0.5, -0.3]))
    ours, theirs = rays.spawn_ray(si, d, 1.0), si.spawn_ray(d)
    assert np.array_equal(np.asarray(ours.o), np.asarray(theirs.o))
    assert np.array_equal(np.asarray(ours.d), np.asarray(theirs.d))
    target = mi.Point3f(1.0, 2.0, 3.0)
    ours, theirs = rays.spawn_ray_to(si, target, 1.0), si.spawn_ray_to(target)
    for a, b in ((ours.o, theirs.o), (ours.d, theirs.d)):
        assert np.allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    assert np.allclose(np.asarray(ours.maxt), np.asarray(theirs.maxt), rtol=1e-6)


@pytest.mark.parametrize("scale", (1e-5, 1e-4, 1e-2))
def test_offsets_scale_with_the_scene(scale):
    """With floor = the scene extent, a scaled scene's offsets are the unscaled ones, scaled
    (Mitsuba's would be ~9e-5 absolute, as large as the scene at 1e-4)."""
    d = mi.Vector3f(0.0, 0.6, 0.8)
    unit = interactions()
    base = rays.offset_origin(unit.p, unit.n, d, 1.0) - unit.p
    si = interactions(scale)
    scaled = rays.offset_origin(si.p, si.n, d, scale) - si.p
    assert np.allclose(np.asarray(scaled) / scale, np.asarray(base), rtol=1e-3, atol=1e-12)
    mitsuba = si.spawn_ray(d).o - si.p
    assert np.max(np.abs(np.asarray(mitsuba))) > 0.1 / scale * np.max(np.abs(np.asarray(scaled)))


def test_offset_floor_is_min_of_one_and_extent():
    tiny = mi.load_dict({"type": "scene", "s": {"type": "rectangle", "to_world":
                                                 mi.ScalarTransform4f().scale(1e-3)}})
    assert rays.offset_floor(tiny) == pytest.approx(2e-3)
    big = mi.load_dict({"type": "scene", "s": {"type": "rectangle", "to_world":
                                                mi.ScalarTransform4f().scale(50.0)}})
    assert rays.offset_floor(big) == 1.0
    assert rays.offset_floor(mi.load_dict({"type": "scene"})) == 1.0


def test_shadow_ray_stops_short_of_the_target_relatively():
    si = interactions(1e-4)
    target = mi.Point3f(1e-4, 2e-4, 3e-4)
    ray = rays.spawn_ray_to(si, target, 1e-4)
    end = ray.o + ray.d * ray.maxt
    dist = np.linalg.norm(np.asarray(target - ray.o), axis=0)
    short = np.linalg.norm(np.asarray(target - end), axis=0)
    assert np.allclose(short / dist, mi.math.ShadowEpsilon, rtol=1e-2)
