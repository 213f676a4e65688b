"""Spawning rays from surface points with an offset that scales with the scene.

Mitsuba offsets a spawned ray's origin along the geometric normal by
``(1 + max|p|) * RayEpsilon`` (``Interaction::spawn_ray``): an absolute 9e-5 near the origin. In
a scene a few 1e-4 units across that offset is as large as the scene, and even Mitsuba's ``path``
image changes (MITSUBA_NOTES; tests/test_stress.py). The integrators here spawn every ray with
``(floor + max|p|) * RayEpsilon`` instead, where ``floor = min(1, scene extent)``: the same
offsets as Mitsuba for scenes of unit size and larger, and offsets relative to the scene for
smaller ones, so a scene scaled by 1e-4 renders the image of the unscaled one. (Area emitters'
``sample_ray`` offsets its origin the same absolute way; light subpaths restart it from the
sampled point with a much smaller offset, ``emission_origin``.)
"""
from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np


def scene_bounds(scene: mi.Scene) -> tuple:
    """(lo, hi) corners (numpy) of a box around every shape, or ``None`` for a scene without
    bounded shapes. Mitsuba 3.9 merges shapes that share a BSDF into a mesh whose bounding box
    is empty, and ``scene.bbox()`` leaves it out: such meshes are bounded by their vertices."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for shape in scene.shapes():
        box = shape.bbox()
        if box.valid():
            lo, hi = np.minimum(lo, np.asarray(box.min)), np.maximum(hi, np.asarray(box.max))
            continue
        params = mi.traverse(shape) if shape.is_mesh() else {}
        if "vertex_positions" in params:
            positions = np.asarray(params["vertex_positions"]).reshape(-1, 3)
            if len(positions):
                lo, hi = np.minimum(lo, positions.min(0)), np.maximum(hi, positions.max(0))
    return (lo, hi) if np.all(np.isfinite(lo)) else None


#: Default of a ``bounds`` argument: compute ``scene_bounds`` (a caller that has them passes them).
SCENE_BOUNDS = object()


def offset_floor(scene: mi.Scene, bounds=SCENE_BOUNDS) -> float:
    """The offset's scale for points near the origin: ``min(1, largest extent of the scene)``."""
    if bounds is SCENE_BOUNDS:
        bounds = scene_bounds(scene)
    extent = float(np.max(bounds[1] - bounds[0])) if bounds is not None else 1.0
    return min(1.0, extent) if extent > 0 and math.isfinite(extent) else 1.0


def offset_origin(p: mi.Point3f, n: mi.Normal3f, d: mi.Vector3f, floor: float,
                  epsilon: float = float(mi.math.RayEpsilon)) -> mi.Point3f:
    """``p`` moved along the geometric normal ``n`` to the side of ``d``, by ``epsilon``
    relative (Mitsuba's RayEpsilon unless told)."""
    mag = (floor + dr.max(dr.abs(p))) * epsilon
    mag = dr.mulsign(mag, dr.dot(n, d))
    return dr.fma(mag, n, p)


#: Relative offset of a light subpath's first origin: 2^-18, 32 to 64 float32 ulps, against
#: 750 to 1500 for Mitsuba's RayEpsilon (``emission_origin``).
EMISSION_EPSILON = 2.0 ** -18


def emission_origin(p: mi.Point3f, n: mi.Normal3f, d: mi.Vector3f, floor: float) -> mi.Point3f:
    """The first origin of a light subpath from the point ``p`` of an area light: offset as
    ``offset_origin`` but by ``EMISSION_EPSILON``. A ray that leaves a light's surface into its
    emitting side cannot meet that surface again but by rounding, and Mitsuba's offset grows
    with ``max|p|``: 4.5 cm for a 2-unit box moved to (500, 300, -200), which started the light
    subpaths below the lamp and left the walls' tops dark to light tracing (-13.5% in the
    image's corner blocks; -3% and within the noise with this offset; Mitsuba's ``ptracer``
    shows the same -13.5%)."""
    return offset_origin(p, n, d, floor, EMISSION_EPSILON)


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


# --- hide_emitters: camera rays see through emitters -----------------------------------------
# Mitsuba's ``path`` and ``volpath`` with ``hide_emitters`` let a camera ray pass through every
# emitter it meets before a surface and render what lies behind it (a light in front of a lit
# wall shows the wall, measured; ``ptracer`` renders it black). The integrators here follow
# ``path``: the eye subpath starts behind those emitters, and light tracing's ray to the camera
# (the reversed camera ray) passes them.

@dr.syntax
def past_hidden_emitters(scene: mi.Scene, ray: mi.Ray3f, floor: float) -> mi.Ray3f:
    """``ray`` restarted behind the emitters it hits before any other surface."""
    si = scene.ray_intersect(ray, mi.RayFlags.Minimal, coherent=True)
    hidden = si.is_valid() & (si.emitter(scene) != None)  # noqa: E711
    while dr.hint(hidden, label="past hidden emitters"):
        ray[hidden] = spawn_ray(si, ray.d, floor)
        si = scene.ray_intersect(ray, mi.RayFlags.Minimal, coherent=False, active=hidden)
        hidden &= si.is_valid() & (si.emitter(scene) != None)  # noqa: E711
    return ray


@dr.syntax
def camera_sees(scene: mi.Scene, it: mi.Interaction3f, camera: mi.Point3f, floor: float,
                active: mi.Bool) -> mi.Bool:
    """Whether nothing but emitters lies between ``it`` and the camera point ``camera``."""
    ray = spawn_ray_to(it, camera, floor)
    visible = mi.Bool(active)
    searching = mi.Bool(active)
    while dr.hint(searching, label="camera visibility past emitters"):
        si = scene.ray_intersect(ray, mi.RayFlags.Minimal, coherent=False, active=searching)
        hit = searching & si.is_valid()
        visible &= ~hit | (si.emitter(scene) != None)  # noqa: E711
        searching = hit & visible
        ray[searching] = spawn_ray_to(si, camera, floor)
    return visible


def near_clip_point(sensor: mi.Sensor, lens: mi.Point3f, p: mi.Point3f) -> mi.Point3f:
    """Where the segment from ``p`` to the camera's lens point ``lens`` crosses the camera's
    near clip plane (``near_clip`` along its viewing axis), where Mitsuba's camera rays start:
    a shadow ray toward the camera ends there."""
    near = sensor.near_clip()
    axis = mi.Vector3f(dr.normalize(sensor.world_transform() @ mi.Vector3f(0, 0, 1)))
    d = dr.normalize(p - lens)
    cos = dr.dot(d, axis)
    return dr.select(cos > 0, lens + d * (near / cos), lens)
