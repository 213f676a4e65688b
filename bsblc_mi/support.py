"""What the bidirectional integrators can render: the sensors, media and BSDFs of a scene that
they would otherwise render wrongly without an error (each found by a test against ``path``).

``check_scene`` runs once per scene and sensor (``LVCBPTIntegrator.render``); the textured-light
limit lives with the emitter densities (``emitters.py``).
"""
from __future__ import annotations

import mitsuba as mi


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


class UnsupportedBSDFError(ValueError):
    """A BSDF the bidirectional integrators cannot evaluate at cached light vertices."""


def _perturbs_frame(bsdf: mi.BSDF) -> bool:
    """Whether ``bsdf`` is, or wraps, a bump or normal map (Mitsuba's ``bumpmap`` has a
    ``scale`` of its own; ``normalmap`` only its child ``normalmap``)."""
    if bsdf.class_name() in ("BumpMap", "NormalMap"):
        return True
    params = mi.traverse(bsdf)
    return any(params.properties[key][2].class_name() == "BumpMap"
               or "normalmap" in key.split(".")[:-1] for key in params.keys())


def check_bsdfs(scene: mi.Scene, name: str) -> None:
    """Raises ``UnsupportedBSDFError`` for bump and normal maps: they perturb the shading frame
    with the surface's uv derivatives (``dp_du``, ``dp_dv``), which the light vertex cache
    does not store, so connections and light tracing would evaluate them wrongly at cached
    vertices (-25% against ``path`` on a bump-mapped box, measured)."""
    seen = set()
    for shape in scene.shapes():
        bsdf = shape.bsdf()
        if bsdf is None or id(bsdf) in seen:
            continue
        seen.add(id(bsdf))
        if _perturbs_frame(bsdf):
            raise UnsupportedBSDFError(
                f"{name}: {_named(bsdf, 'BSDF')} of {_named(shape, 'shape')} is or contains a "
                "bump or normal map, which the bidirectional integrators do not support (the "
                "light vertex cache does not store the uv derivatives they need); remove it or "
                "render the scene with 'path'")


def check_sensor(sensor: mi.Sensor, name: str) -> None:
    """Raises ``UnsupportedSensorError`` for a sensor light tracing cannot connect to."""
    if sensor.class_name() not in SUPPORTED_SENSORS:
        raise UnsupportedSensorError(
            f"{name}: the sensor '{sensor.class_name()}' is not supported: light tracing "
            "connects cached light vertices to the camera, which needs a camera that can be "
            f"sampled from a point ({', '.join(SUPPORTED_SENSORS.values())})")


def check_scene(scene: mi.Scene, sensor: mi.Sensor, name: str) -> None:
    """All of the checks above; ``name`` (the integrator's) starts each message."""
    check_sensor(sensor, name)
    check_no_media(scene, sensor, name)
    check_bsdfs(scene, name)
