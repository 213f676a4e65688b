"""What the bidirectional integrators can render: the sensors and media of a scene that they
would otherwise render wrongly without an error (each found by a test against ``path``), and the
light vertex record its BSDFs need.

``check_scene`` and ``vertex_layout`` run once per scene and sensor (``LVCBPTIntegrator.render``);
the textured-light limit lives with the emitter densities (``emitters.py``).
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

from .vertex_cache import LightVertices, LightVerticesWithDerivatives


class UnsupportedSensorError(ValueError):
    """A sensor the bidirectional integrators cannot connect light subpaths to."""


#: Sensors whose ``sample_direction`` (light tracing, t = 1) and importance the integrators use.
SUPPORTED_SENSORS = {"PerspectiveCamera": "perspective", "ThinLensCamera": "thinlens"}


def _named(obj, kind: str) -> str:
    """``kind 'id'``, or ``a Class kind`` for an object without an id (one made by a dict)."""
    return f"{kind} '{obj.id()}'" if obj.id() else f"a {obj.class_name()} {kind}"


class UnsupportedSceneError(ValueError):
    """A scene feature the bidirectional integrators do not simulate (participating media)."""


def check_no_media(scene: mi.Scene, sensor: mi.Sensor, name: str) -> None:
    """Raises ``UnsupportedSceneError`` where the sensor, an emitter or a shape has a medium:
    the subpaths would pass through it as through vacuum, a silently wrong image."""
    owners = [(sensor, "sensor", sensor.get_medium())]
    owners += [(e, "emitter", e.get_medium()) for e in scene.emitters()]
    owners += [(shape, "shape", medium) for shape in scene.shapes()
               for medium in (shape.interior_medium(), shape.exterior_medium())]
    for owner, kind, medium in owners:
        if medium is not None:
            raise UnsupportedSceneError(
                f"{name}: {_named(owner, kind)} has a participating medium, which the "
                "bidirectional integrators do not simulate (they would render it as vacuum); "
                "render scenes with media with Mitsuba's 'volpath'")


def _perturbs_frame(bsdf: mi.BSDF) -> bool:
    """Whether ``bsdf`` is, or wraps, a bump or normal map (Mitsuba's ``bumpmap`` has a
    ``scale`` of its own; ``normalmap`` only its child ``normalmap``)."""
    if bsdf.class_name() in ("BumpMap", "NormalMap"):
        return True
    params = mi.traverse(bsdf)
    return any(params.properties[key][2].class_name() == "BumpMap"
               or "normalmap" in key.split(".")[:-1] for key in params.keys())


def _frame_perturbing_bsdfs(scene: mi.Scene) -> list:
    """(shape, BSDF) of each distinct BSDF of the scene that is or contains a bump or normal
    map."""
    found, seen = [], set()
    for shape in scene.shapes():
        bsdf = shape.bsdf()
        if bsdf is not None and id(bsdf) not in seen:
            seen.add(id(bsdf))
            if _perturbs_frame(bsdf):
                found.append((shape, bsdf))
    return found


def vertex_layout(scene: mi.Scene):
    """The light vertex record a scene needs (vertex_cache.py): ``LightVerticesWithDerivatives``
    where a BSDF is or contains a bump or normal map, which perturb the shading frame with the
    surface's uv derivatives (without them a bump-mapped box rendered 25% too dark against
    ``path``, measured), else the smaller ``LightVertices``."""
    return LightVerticesWithDerivatives if _frame_perturbing_bsdfs(scene) else LightVertices


def is_reciprocal_in_support(bsdf: mi.BSDF, pairs: int = 4096) -> bool:
    """Whether ``bsdf``, on a flat patch with uv derivatives and random uvs, is non-zero for
    a pair of directions exactly where it is for the swapped pair.

    Mitsuba 3.9 bends a bump or normal map's shading normal toward the incident direction
    where it faces away from it (``flip_invalid_normals``, on by default): the BSDF is then
    non-reciprocal (about 20% of random reflection pairs differ in support). Light subpaths
    sample it from the light's side, where it is zero in directions the eye's side would
    reach, so they miss part of the transport: light tracing alone came out 2.5% too dark
    against ``path`` on a strongly bump-mapped box (with MIS -0.15%, up to 2% in parts of it;
    Mitsuba's own ``ptracer``: +7%), and a bump-mapped mirror, whose reflection no longer
    maps a reflected direction back, +1 to 2% on the floor it lights. Without the flip the
    supports agree and reflections are involutions."""
    sampler = mi.PCG32(pairs, 0x62756D70)

    def hemisphere():
        return mi.warp.square_to_uniform_hemisphere(
            mi.Point2f(sampler.next_float32(), sampler.next_float32()))

    si = dr.zeros(mi.SurfaceInteraction3f, pairs)
    si.n = mi.Normal3f(0, 0, 1)
    si.sh_frame = mi.Frame3f(mi.Vector3f(1, 0, 0), mi.Vector3f(0, 1, 0), mi.Vector3f(0, 0, 1))
    si.dp_du, si.dp_dv = mi.Vector3f(1, 0, 0), mi.Vector3f(0, 1, 0)
    si.uv = mi.Point2f(sampler.next_float32(), sampler.next_float32())
    si.t = 1.0
    a, b = hemisphere(), hemisphere()
    ctx = mi.BSDFContext()
    si.wi = a
    forward = dr.max(bsdf.eval(ctx, si, b)) > 0
    si.wi = b
    backward = dr.max(bsdf.eval(ctx, si, a)) > 0
    if dr.any(forward ^ backward):
        return False
    # Delta lobes: a mirror or refraction must map its sampled direction back (the flip
    # breaks that too). The first sample number picks reflection (0) or transmission (~1).
    for lobe in (0.0, 0.999):
        si.wi = a
        there, w_there = bsdf.sample(ctx, si, mi.Float(lobe), mi.Point2f(0.5, 0.5))
        si.wi = there.wo
        back, w_back = bsdf.sample(ctx, si, mi.Float(lobe), mi.Point2f(0.5, 0.5))
        delta = (mi.has_flag(there.sampled_type, mi.BSDFFlags.Delta)
                 & (back.sampled_type == there.sampled_type)  # not total internal reflection
                 & (dr.max(w_there) > 0) & (dr.max(w_back) > 0))
        if dr.any(delta & (dr.norm(back.wo - a) > 1e-3)):
            return False
    return True


def non_reciprocal_warnings(scene: mi.Scene, name: str) -> list:
    """A message for each bump- or normal-mapped BSDF of the scene that
    ``is_reciprocal_in_support`` finds non-reciprocal."""
    return [f"{name}: {_named(bsdf, 'BSDF')} of {_named(shape, 'shape')} is a bump or normal "
            "map that flips invalid normals (Mitsuba's default), which makes it "
            "non-reciprocal: light transport through it can differ from 'path' by a few "
            "percent in places; set flip_invalid_normals=false on the bumpmap or normalmap "
            "for agreement with 'path'"
            for shape, bsdf in _frame_perturbing_bsdfs(scene)
            if not is_reciprocal_in_support(bsdf)]


def sampler_warnings(sensor: mi.Sensor, name: str) -> list:
    """A message where the sensor's sampler is not ``independent``: each pass takes one sample
    per pixel from the integrators' own independent sampler (a stratified sampler stratifies the
    samples of one render call, not of separate passes), so its type is not used, only its
    sample count."""
    kind = sensor.sampler().class_name()
    if kind == "IndependentSampler":
        return []
    return [f"{name}: the sensor's {kind} is used for its sample count only; each pass draws "
            "its random numbers from an independent sampler (one sample per pixel and pass), so "
            "there is no stratification over the passes"]


def check_sensor(sensor: mi.Sensor, name: str) -> None:
    """Raises ``UnsupportedSensorError`` for a sensor light tracing cannot connect to, or with a
    film other than ``hdrfilm`` (``specfilm``'s image blocks take its own channels)."""
    if sensor.film().class_name() != "HDRFilm":
        raise UnsupportedSensorError(
            f"{name}: the film '{sensor.film().class_name()}' is not supported (its image "
            "blocks are not RGB/spectral ones); use an 'hdrfilm' (any pixel_format)")
    if sensor.class_name() not in SUPPORTED_SENSORS:
        raise UnsupportedSensorError(
            f"{name}: the sensor '{sensor.class_name()}' is not supported: light tracing "
            "connects cached light vertices to the camera, which needs a camera that can be "
            f"sampled from a point ({', '.join(SUPPORTED_SENSORS.values())})")


def has_spectral_response(sensor: mi.Sensor) -> bool:
    """Whether a sensor samples wavelengths by a spectral response of its own (``srf``, in
    spectral variants): Mitsuba exposes it only through the wavelengths it samples, which then
    differ from those of a sensor without one."""
    if not mi.is_spectral:
        return False
    plain = mi.load_dict({"type": "perspective"})
    it = dr.zeros(mi.SurfaceInteraction3f, 3)
    u = mi.Float([0.1, 0.5, 0.9])
    own, _ = sensor.sample_wavelengths(it, u)
    default, _ = plain.sample_wavelengths(it, u)
    return bool(dr.any(dr.max(dr.abs(own - default)) > 1e-3)[0])


def check_scene(scene: mi.Scene, sensor: mi.Sensor, name: str) -> None:
    """All of the checks above; ``name`` (the integrator's) starts each message."""
    check_sensor(sensor, name)
    check_no_media(scene, sensor, name)
