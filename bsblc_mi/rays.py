"""Spawning rays from surface points with an offset that scales with the scene.

Mitsuba offsets a spawned ray's origin along the geometric normal by
``(1 + max|p|) * RayEpsilon`` (``Interaction::spawn_ray``): an absolute 9e-5 near the origin. In
a scene a few 1e-4 units across that offset is as large as the scene, and even Mitsuba's ``path``
image changes (MITSUBA_NOTES; tests/test_stress.py). The integrators here spawn every ray with
``(floor + max|p|) * RayEpsilon`` instead, where ``floor = min(1, scene extent)``: the same
offsets as Mitsuba for scenes of unit size and larger, and offsets relative to the scene for
smaller ones, so a scene scaled by 1e-4 renders the image of the unscaled one. (Area emitters'
``sample_ray`` offsets its origin the same absolute way; light subpaths restart it from the
sampled point, lvc_bpt.py.)
"""
from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi


def offset_floor(scene: mi.Scene) -> float:
    """The offset's scale for points near the origin: ``min(1, largest extent of the scene)``."""
    bbox = scene.bbox()
    extent = float(dr.max(bbox.max - bbox.min)) if bbox.valid() else 1.0
    return min(1.0, extent) if extent > 0 and math.isfinite(extent) else 1.0


def offset_origin(p: mi.Point3f, n: mi.Normal3f, d: mi.Vector3f, floor: float) -> mi.Point3f:
    """``p`` moved along the geometric normal ``n`` to the side of ``d``."""
    mag = (floor + dr.max(dr.abs(p))) * mi.math.RayEpsilon
    mag = dr.mulsign(mag, dr.dot(n, d))
    return dr.fma(mag, n, p)


def spawn_ray(it: mi.Interaction3f, d: mi.Vector3f, floor: float) -> mi.Ray3f:
    """A ray from ``it`` in direction ``d`` (as ``Interaction::spawn_ray``)."""
    return mi.Ray3f(offset_origin(it.p, it.n, d, floor), d, dr.largest(mi.Float), it.time, it.wavelengths)


def spawn_ray_to(it: mi.Interaction3f, target: mi.Point3f, floor: float) -> mi.Ray3f:
    """A shadow ray from ``it`` that stops just short of ``target`` (as
    ``Interaction::spawn_ray_to``: ``maxt = dist * (1 - ShadowEpsilon)``, relative)."""
    o = offset_origin(it.p, it.n, target - it.p, floor)
    d = target - o
    dist = dr.norm(d)
    return mi.Ray3f(o, d / dist, dist * (1.0 - mi.math.ShadowEpsilon), it.time, it.wavelengths)
