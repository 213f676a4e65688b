"""Emitter densities for bidirectional MIS.

Mitsuba's ``sample_ray`` returns a ray and one combined weight; BPT needs the separate densities
of every technique that can start a path at a light (ALGORITHM.md 2):

- ``emission_pdf_w``: density of emitting the ray (position density times direction density,
  solid angle), including the emitter pick probability;
- ``direct_pdf``: the next-event density of the light point as seen from a receiver (solid angle
  for area and environment lights, the pick probability alone for delta-position lights);
- whether the light is delta (point, spot, projector, directional, directional area) and
  finite (not at infinity).

Mitsuba's own sampling routines are used for every random decision (``sample_ray``,
``sample_emitter_direction``); this module only rebuilds the densities those routines imply, per
emitter type, from a small table indexed by the emitter's registry id. The one exception is
where an infinite light's ray starts (``scene_bounding_sphere``). ``tests/test_emitters.py``
checks each type against Mitsuba's combined weights.
"""
from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .rays import SCENE_BOUNDS, scene_bounds

# Emitter kinds of the table; anything else is rejected with a clear error.
AREA, POINT, SPOT, DIRECTIONAL, ENVIRONMENT, DIRECTIONAL_AREA, PROJECTOR = range(7)

_KIND_OF_CLASS = {
    "AreaLight": AREA,
    "PointLight": POINT,
    "SpotLight": SPOT,
    "DirectionalEmitter": DIRECTIONAL,
    "ConstantBackgroundEmitter": ENVIRONMENT,
    "EnvironmentMapEmitter": ENVIRONMENT,
    # Sun and sky: an environment whose own sample_ray, pdf_direction and eval agree (tested
    # against path, light tracing alone as well); Mitsuba 3.9's timed_sunsky fails in its path.
    "SunskyEmitter": ENVIRONMENT,
    # A shape that emits along its normal only (collimated): a point drawn by area, a delta
    # direction. Neither an eye path nor NEE can reach it (Mitsuba's path renders it black):
    # only light subpaths, with light tracing and the cache connections, carry its light.
    "DirectionalArea": DIRECTIONAL_AREA,
    # A pinhole that projects its irradiance texture: a delta position whose directions are
    # drawn by the texture (_projector_pdf).
    "Projector": PROJECTOR,
}


class UnsupportedEmitterError(ValueError):
    """The scene holds an emitter type whose densities this integrator does not know."""


def scene_bounding_sphere(scene: mi.Scene, bounds=SCENE_BOUNDS) -> tuple:
    """(centre, radius) of a sphere around every shape of the scene, slightly enlarged as
    Mitsuba's infinite lights enlarge theirs.

    Mitsuba 3.9 merges rectangles (and meshes) that share a BSDF into one mesh whose bounding
    box is empty, so ``scene.bbox()``, and the sphere its infinite lights emit from, leave them
    out: light subpaths from a constant or directional light missed a box's walls (-44% to
    -100% against ``path``). ``rays.scene_bounds`` bounds such meshes by their vertices.
    (Mitsuba's environment map also places its ray origins wrongly when rotated, +15%: the
    integrators start those rays themselves, ``infinite_ray_origin``.)"""
    if bounds is SCENE_BOUNDS:
        bounds = scene_bounds(scene)
    if bounds is None:
        return [0.0, 0.0, 0.0], 1.0  # no bounded shape: nothing to light
    lo, hi = bounds
    center = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(hi - center))
    eps = float(mi.math.RayEpsilon)
    return center.tolist(), max(radius * (1.0 + eps), eps)


class EmitterTable:
    """Per-emitter constants needed for the densities, gathered by registry id inside kernels.

    Args:
        scene: the scene whose emitters are tabulated.
        bounds: its ``rays.scene_bounds``, where the caller has them already.
    """

    def __init__(self, scene: mi.Scene, bounds=SCENE_BOUNDS):
        emitters = scene.emitters()
        if not emitters:
            raise ValueError("the scene has no emitter: add a light source (e.g. an area light)")
        ids = [int(self._index(mi.EmitterPtr(e))[0]) for e in emitters]
        size = max(ids) + 1
        kind = [0] * size
        inv_area = [0.0] * size
        cone_pdf = [0.0] * size
        weight = [0.0] * size
        sphere_center = [[0.0] * size for _ in range(3)]
        sphere_radius = [0.0] * size     # 0: the light's shape is not a sphere
        sphere_outside2 = [0.0] * size   # squared distance beyond which it samples a cone
        textured = [0] * size            # 1: an area light with spatially varying radiance
        position = [[0.0] * size for _ in range(3)]  # a projector's pinhole
        self.projectors = []             # (registry id, irradiance texture) of each projector
        self.directional_areas = []      # (registry id, radiance texture)
        total_weight = sum(float(e.sampling_weight()) for e in emitters)
        for e, i in zip(emitters, ids):
            name = e.class_name()
            if name not in _KIND_OF_CLASS:
                raise UnsupportedEmitterError(
                    f"emitter type '{name}' is not supported by the bidirectional integrators "
                    f"(supported: area, point, spot, projector, directional, directionalarea, "
                    f"constant, envmap, sunsky)")
            kind[i] = _KIND_OF_CLASS[name]
            if name in _POSE_ONLY:
                _check_pose(e, *_POSE_ONLY[name])
            weight[i] = float(e.sampling_weight()) / total_weight
            if kind[i] == DIRECTIONAL_AREA:
                # Its eval is 0 (a delta direction): the radiance at a pass's wavelengths comes
                # from its texture (directional_area_radiance).
                self.directional_areas.append((i, _texture(e, "radiance")))
            if kind[i] in (AREA, DIRECTIONAL_AREA):
                shape = e.get_shape()
                try:
                    area = float(dr.sum(shape.surface_area())[0])
                except RuntimeError as error:  # e.g. 'ellipsoids': "not implemented"
                    raise UnsupportedEmitterError(
                        f"an area light on a '{shape.class_name()}' shape is not supported: "
                        f"Mitsuba cannot give its surface area ({error})") from None
                # A zero-area light emits nothing: zero densities make its paths inactive.
                inv_area[i] = 1.0 / area if area > 0 else 0.0
                if kind[i] == DIRECTIONAL_AREA:
                    continue
                # A textured light samples its points by the texture (also for NEE, where
                # Mitsuba's pdf_direction agrees with it), not by the shape.
                textured[i] = int(mi.has_flag(e.flags(), mi.EmitterFlags.SpatiallyVarying))
                if textured[i] and not shape.is_mesh():
                    # Mitsuba 3.9's densities of a textured light on these shapes disagree with
                    # its own sampler (cylinder by up to 3x, sphere NaN; a disk's aborts Dr.Jit).
                    raise UnsupportedEmitterError(
                        f"an area light with a textured (spatially varying) radiance on a "
                        f"'{shape.class_name()}' shape is not supported: Mitsuba's densities for "
                        "it disagree with its sampler; use a mesh ('rectangle', 'cube', 'obj', "
                        "'ply', ...) for a textured light, or a uniform radiance")
                if shape.shape_type() == int(mi.ShapeType.Sphere) and not textured[i]:
                    center, radius, outside2 = self._sphere(shape)
                    for k in range(3):
                        sphere_center[k][i] = center[k]
                    sphere_radius[i], sphere_outside2[i] = radius, outside2
            elif kind[i] == PROJECTOR:
                origin, inv_area[i], texture = self._projector(e)
                for k in range(3):
                    position[k][i] = origin[k]
                self.projectors.append((i, texture))
            elif kind[i] == SPOT:
                cutoff = float(dr.ravel(mi.traverse(e)["cutoff_angle"])[0])
                cos_cutoff = math.cos(math.radians(cutoff))
                cone_pdf[i] = 1.0 / (2.0 * math.pi * (1.0 - cos_cutoff))
        self.has_infinite = any(k in (DIRECTIONAL, ENVIRONMENT) for k in kind)
        # Infinite lights emit from a disk of the scene's bounding-sphere radius (only scenes
        # with one need the sphere).
        bsphere_center, bsphere_radius = (scene_bounding_sphere(scene, bounds) if self.has_infinite
                                          else ([0.0] * 3, 1.0))
        for i, k in enumerate(kind):
            if k in (DIRECTIONAL, ENVIRONMENT):
                inv_area[i] = 1.0 / (math.pi * bsphere_radius ** 2)
        self.bsphere_center = mi.Point3f(bsphere_center)
        self.bsphere_radius = mi.Float(bsphere_radius)
        self.kind = mi.UInt32(kind)
        self.inv_area = mi.Float(inv_area)
        self.cone_pdf = mi.Float(cone_pdf)
        self.pick_pmf = mi.Float(weight)
        self.sphere_center = mi.Point3f(*sphere_center)
        self.sphere_radius = mi.Float(sphere_radius)
        self.sphere_outside2 = mi.Float(sphere_outside2)
        self.has_sphere = any(r > 0 for r in sphere_radius)
        self.textured = mi.UInt32(textured)
        self.position = mi.Point3f(*position)
        self.has_textured = any(textured)
        self.has_area = AREA in kind
        self.environment = scene.environment()

    def arrays(self) -> tuple:
        """The table's arrays (the implicit inputs of a frozen kernel that reads it)."""
        return (self.kind, self.inv_area, self.cone_pdf, self.pick_pmf, self.sphere_center,
                self.sphere_radius, self.sphere_outside2, self.textured, self.position,
                self.bsphere_center, self.bsphere_radius)

    def infinite_ray_origin(self, d: mi.Vector3f, sample: mi.Point2f) -> mi.Point3f:
        """Where an infinite light's ray along ``d`` starts: a uniform point of the disk of the
        scene's bounding sphere (``scene_bounding_sphere``) facing ``d``, one radius behind the
        centre, as Mitsuba's ``sample_ray`` of these lights does with its own sphere."""
        offset = mi.warp.square_to_uniform_disk_concentric(sample)
        frame = mi.Frame3f(d)
        return self.bsphere_center + (frame.s * offset.x + frame.t * offset.y - d) * self.bsphere_radius

    @staticmethod
    def _sphere(shape: mi.Shape) -> tuple:
        """Centre, radius and the squared distance from the centre beyond which Mitsuba's sphere
        samples a direction in its cone (``sample_direction``: ``r (1 + RayEpsilon)`` with
        flipped normals, ``r (1 - RayEpsilon)`` without), from the shape's ``to_world`` as the
        sphere derives them."""
        m = _to_world(shape)
        center = (m[12], m[13], m[14])
        radius = math.sqrt(m[0] ** 2 + m[1] ** 2 + m[2] ** 2)
        eps = float(mi.math.RayEpsilon)
        adjusted = radius * (1.0 + eps if shape.has_flipped_normals() else 1.0 - eps)
        return center, radius, adjusted ** 2

    @staticmethod
    def _projector(emitter: mi.Emitter) -> tuple:
        """A projector's pinhole, the inverse area of its image on the plane at unit distance,
        and its irradiance texture (whose ``pdf_position`` is the density of its uv samples).

        The area comes from Mitsuba's own mapping of directions to the image (the uv its
        ``sample_direction`` gives for points one unit along the axis and slightly off it):
        the projector does not expose its field of view."""
        texture = _texture(emitter, "irradiance")
        m = _to_world(emitter)
        origin = (m[12], m[13], m[14])
        # A procedural image: Mitsuba's projector cannot sample it (its ptracer fails too). The
        # probe also builds the image's sampling distribution, which Mitsuba builds on first use:
        # built inside a recording, Dr.Jit cannot record the light kernel (it was traced).
        try:
            si = dr.zeros(mi.SurfaceInteraction3f, 1)
            texture.sample_spectrum(si, dr.zeros(type(si.wavelengths), 1))
            texture.sample_position(mi.Point2f(0.5))
        except RuntimeError as error:
            raise UnsupportedEmitterError(
                f"a 'projector' with a '{texture.class_name()}' image is not supported: Mitsuba "
                f"cannot sample its directions ({str(error).splitlines()[0]}); use a 'bitmap' "
                "image or a constant irradiance") from None
        step = 0.5  # (the map is linear; Mitsuba gives the uv of points outside the image too)
        local = [(0.0, 0.0), (step, 0.0), (0.0, step)]  # (x, y) on the plane z = 1
        it = dr.zeros(mi.Interaction3f, 3)
        it.p = mi.Point3f(*[mi.Float([origin[r] + m[r] * x + m[4 + r] * y + m[8 + r]
                                      for x, y in local]) for r in range(3)])
        ds, _ = emitter.sample_direction(it, mi.Point2f(0.5))
        uv = np.asarray(ds.uv, dtype=np.float64)
        width, height = step / abs(uv[0, 1] - uv[0, 0]), step / abs(uv[1, 2] - uv[1, 0])
        return origin, 1.0 / (width * height), texture

    def emitted(self, emitter: mi.EmitterPtr, ray: mi.Ray3f, ps_light: mi.PositionSample3f,
                wavelengths, time) -> mi.Spectrum:
        """Emitted radiance (area, directional area, environment), intensity (point, spot,
        projector) or irradiance (directional) along a light subpath's first ``ray`` at
        ``wavelengths`` (``ps_light``: its point on an area light)."""
        kind = self.lookup(emitter, True)[0]
        n = dr.width(ray.o)
        is_area = kind == AREA
        si = mi.SurfaceInteraction3f(ps_light, wavelengths)
        si.wi = dr.select(is_area, si.to_local(ray.d), ray.d)  # environment: world, toward the scene
        si.time = time
        value = emitter.eval(si, is_area | (kind == ENVIRONMENT))
        # Delta lights: Mitsuba's NEE weight from a point one unit along the ray is I / 1^2
        # (point, spot, projector) or the irradiance (directional); its pdf is 1 (delta).
        it = dr.zeros(mi.Interaction3f, n)
        it.p = ray.o + ray.d
        it.time = time
        it.wavelengths = wavelengths
        delta = _kind_in(kind, POINT, SPOT, PROJECTOR, DIRECTIONAL)
        _, w_delta = emitter.sample_direction(it, mi.Point2f(0.5), delta)
        value = dr.select(delta, w_delta, value)
        if self.directional_areas:
            collimated = kind == DIRECTIONAL_AREA
            value = dr.select(collimated, self.directional_area_radiance(emitter, si, collimated),
                              value)
        return value

    def directional_area_radiance(self, emitter: mi.EmitterPtr, si: mi.SurfaceInteraction3f,
                                  active: mi.Bool) -> mi.Spectrum:
        """The radiance of a directional area light at ``si`` (its point, wavelengths)."""
        idx = self._index(emitter)
        value = dr.zeros(mi.Spectrum, dr.width(idx))
        for i, texture in self.directional_areas:
            mine = active & (idx == i)
            value = dr.select(mine, texture.eval(si, mine), value)
        return value

    def _projector_pdf(self, emitter: mi.EmitterPtr, d_out: mi.Vector3f, inv_image_area: mi.Float,
                       active: mi.Bool) -> mi.Float:
        """Solid-angle density of a projector's direction ``d_out`` (pick excluded): the uv
        density of its texture times ``du dv / dw = 1 / (A cos^3 theta)``, for the image area
        ``A`` on the plane at unit distance and the angle ``theta`` to the axis (the uv of the
        direction, and the axis, from Mitsuba's ``sample_direction``)."""
        idx = self._index(emitter)
        it = dr.zeros(mi.Interaction3f, dr.width(d_out))
        it.p = dr.gather(mi.Point3f, self.position, idx, active) + d_out
        ds, _ = emitter.sample_direction(it, mi.Point2f(0.5), active)
        cos_theta = dr.dot(dr.normalize(ds.n), d_out)  # (the axis as to_world maps it)
        inside = active & (cos_theta > 0) & dr.all((ds.uv >= 0) & (ds.uv <= 1))
        pdf_uv = mi.Float(0.0)
        for i, texture in self.projectors:  # (a scene holds few projectors)
            mine = inside & (idx == i)
            pdf_uv = dr.select(mine, texture.pdf_position(ds.uv, mine), pdf_uv)
        return dr.select(inside, pdf_uv * inv_image_area / (cos_theta * dr.square(cos_theta)),
                         0.0)

    @staticmethod
    def _index(emitter: mi.EmitterPtr) -> mi.UInt32:
        """The table row of each lane's emitter: its registry id."""
        return dr.reinterpret_array(mi.UInt32, emitter)

    def lookup(self, emitter: mi.EmitterPtr, active: mi.Bool):
        """Returns (kind, inv_area, cone_pdf, pick_pmf) of each lane's emitter."""
        idx = self._index(emitter)
        active = active & (emitter != None)  # noqa: E711 (Dr.Jit pointer comparison)
        return (dr.gather(mi.UInt32, self.kind, idx, active),
                dr.gather(mi.Float, self.inv_area, idx, active),
                dr.gather(mi.Float, self.cone_pdf, idx, active),
                dr.gather(mi.Float, self.pick_pmf, idx, active))

    def emission_pdf_w(self, emitter: mi.EmitterPtr, it_on_light: mi.Interaction3f,
                       d_out: mi.Vector3f, cos_light: mi.Float, active: mi.Bool,
                       light_point=None) -> mi.Float:
        """Density of emitting direction ``d_out`` (world, leaving the light) from the light point,
        position times direction density, pick probability included.

        ``it_on_light`` is only used by environment maps (the direction density of their warp);
        ``cos_light`` is the cosine at an area light's surface; ``light_point`` (anything with
        ``p``, ``n``, ``uv`` of the point on an area light) is needed where the scene has a
        textured area light (``has_textured``).
        """
        kind, inv_area, cone_pdf, pick = self.lookup(emitter, active)
        if self.has_textured:
            if light_point is None:
                raise ValueError("emission_pdf_w: a textured area light needs the light point")
            idx = self._index(emitter)
            textured = active & (kind == AREA) & (
                dr.gather(mi.UInt32, self.textured, idx, active & (kind == AREA)) != 0)
            inv_area = dr.select(textured, self._textured_area_pdf(emitter, light_point, textured),
                                 inv_area)
        pdf = dr.select(kind == AREA, inv_area * dr.abs(cos_light) * dr.inv_pi, 0.0)
        pdf = dr.select(kind == POINT, 1.0 / (4.0 * dr.pi), pdf)
        pdf = dr.select(kind == SPOT, cone_pdf, pdf)
        pdf = dr.select(kind == DIRECTIONAL, inv_area, pdf)
        pdf = dr.select(kind == DIRECTIONAL_AREA, inv_area, pdf)  # the point; a delta direction
        if self.projectors:
            pdf = dr.select(kind == PROJECTOR,
                            self._projector_pdf(emitter, d_out, inv_area, active & (kind == PROJECTOR)),
                            pdf)
        if self.environment is not None:
            pdf = dr.select(kind == ENVIRONMENT,
                            inv_area * self.env_direction_pdf(it_on_light, -d_out, active), pdf)
        return pick * pdf

    @staticmethod
    def _textured_area_pdf(emitter: mi.EmitterPtr, point, active: mi.Bool) -> mi.Float:
        """Area density with which a textured area light samples ``point`` (by its texture).
        Mitsuba 3.9 does not implement an area light's ``pdf_position``; its ``pdf_direction``
        for textured radiance is that area density times ``dist^2 / |cos|``, so it is asked
        from a receiver one unit along the light's normal (distance 1, cosine 1)."""
        n = dr.width(point.p)
        it = dr.zeros(mi.Interaction3f, n)
        it.p = point.p + point.n
        ds = dr.zeros(mi.DirectionSample3f, n)
        ds.p, ds.n, ds.uv = mi.Point3f(point.p), mi.Normal3f(point.n), mi.Point2f(point.uv)
        ds.d, ds.dist, ds.emitter = -mi.Vector3f(point.n), 1.0, emitter
        return emitter.pdf_direction(it, ds, active)

    def env_direction_pdf(self, it: mi.Interaction3f, d_to_light: mi.Vector3f,
                          active: mi.Bool) -> mi.Float:
        """Solid-angle density of the environment's direction warp (pick excluded)."""
        ds = dr.zeros(mi.DirectionSample3f, dr.width(d_to_light))
        ds.d = d_to_light
        ds.dist = dr.inf
        ds.emitter = mi.EmitterPtr(self.environment)
        return self.environment.pdf_direction(it, ds, active)

    def direct_pdf(self, scene: mi.Scene, ref: mi.Interaction3f, ds: mi.DirectionSample3f,
                   active: mi.Bool) -> mi.Float:
        """Next-event density of the light point of ``ds`` seen from ``ref`` (pick included):
        solid angle for area and environment lights; the pick probability alone for delta lights,
        whose position (or direction) is not sampled [ALGORITHM.md 2, SmallVCM ``directPdfW``];
        0 for a directional area light, which NEE cannot sample."""
        kind, inv_area, _, pick = self.lookup(ds.emitter, active)
        sampled = _kind_in(kind, AREA, ENVIRONMENT)  # (NEE samples the point or direction)
        nee = scene.pdf_emitter_direction(ref, ds, active & sampled)
        if self.has_sphere:
            idx = self._index(ds.emitter)
            radius = dr.gather(mi.Float, self.sphere_radius, idx, active & (kind == AREA))
            sphere = active & (radius > 0)
            nee = dr.select(sphere, pick * self._sphere_pdf(ref, ds, idx, radius, inv_area, sphere),
                            nee)
        return dr.select(sampled, nee,
                         dr.select(kind == DIRECTIONAL_AREA, 0.0, pick))

    def _sphere_pdf(self, ref: mi.Interaction3f, ds: mi.DirectionSample3f, idx: mi.UInt32,
                    radius: mi.Float, inv_area: mi.Float, active: mi.Bool) -> mi.Float:
        """Solid-angle density with which Mitsuba's sphere light samples ``ds`` from ``ref``,
        pick excluded. Its ``pdf_direction`` tells inside from outside by another test than its
        ``sample_direction`` (``r / |c - p| < 1 - 2^-24``), so that for points on the sphere
        (an emitting sphere that also receives) the two disagree on about 17% of the pairs
        (measured), which biased the MIS sums by +0.25%; here the sampler's own test decides."""
        center = dr.gather(mi.Point3f, self.sphere_center, idx, active)
        outside2 = dr.gather(mi.Float, self.sphere_outside2, idx, active)
        dc2 = dr.squared_norm(center - ref.p)
        sin2_max = dr.square(radius * dr.rsqrt(dc2))
        cone = dr.inv_two_pi / (1.0 - dr.safe_sqrt(1.0 - sin2_max))
        area = inv_area * dr.square(ds.dist) / dr.abs(dr.dot(ds.d, ds.n))
        pdf = dr.select(dc2 > outside2, cone, area)
        # The area light emits on the side its normal faces only (Mitsuba's pdf_direction).
        return dr.select(active & (dr.dot(ds.d, ds.n) < 0), pdf, 0.0)

    def is_delta(self, emitter: mi.EmitterPtr, active: mi.Bool) -> mi.Bool:
        kind = self.lookup(emitter, active)[0]
        return _kind_in(kind, POINT, SPOT, PROJECTOR, DIRECTIONAL, DIRECTIONAL_AREA)

    def has_surface_point(self, emitter: mi.EmitterPtr, active: mi.Bool) -> mi.Bool:
        """Lights whose rays start at a point of a shape, drawn by ``sample_position``."""
        kind = self.lookup(emitter, active)[0]
        return _kind_in(kind, AREA, DIRECTIONAL_AREA)

    def is_finite(self, emitter: mi.EmitterPtr, active: mi.Bool) -> mi.Bool:
        kind = self.lookup(emitter, active)[0]
        return _kind_in(kind, AREA, POINT, SPOT, PROJECTOR, DIRECTIONAL_AREA)


#: Emitters whose ``to_world`` Mitsuba 3.9 renders consistently only as a pose: class name ->
#: (plugin name, whether a uniform scale is fine, the fix to name). Scaled otherwise, its path
#: and ptracer disagree (the sampled directions keep the scale's length; 32x32 mean of a lit
#: floor, path / ptracer): a directional light at scale 2 0.30 / 0.04 against 0.15 / 0.15
#: unscaled, an envmap's path 0.98 against 1.87 unscaled, a spot light scaled 3x along one axis
#: across its beam 0.094 / 0.043 against 0.049 / 0.049, a projector at scale 2: path 2x ptracer.
_POSE_ONLY = {
    "SpotLight": ("spot", True, "use a rotation and translation (a uniform scale is fine; "
                                "widen the beam with 'cutoff_angle')"),
    "Projector": ("projector", False, "remove the scale (set the image with 'fov')"),
    "DirectionalEmitter": ("directional", False,
                           "use a rotation only (or the 'direction' parameter)"),
    "EnvironmentMapEmitter": ("envmap", False,
                              "use a rotation only (scale the radiance with 'scale')"),
    "SunskyEmitter": ("sunsky", False, "use a rotation only"),
}


def _check_pose(emitter: mi.Emitter, plugin: str, uniform_scale_ok: bool, fix: str) -> None:
    """Raises ``UnsupportedEmitterError`` where ``emitter``'s ``to_world`` is not a rotation
    (and translation), times a uniform scale where ``uniform_scale_ok``."""
    if "to_world" not in mi.traverse(emitter).keys():  # (constant: no pose)
        return
    m = _to_world(emitter)
    axes = [m[4 * c:4 * c + 3] for c in range(3)]
    lengths = [math.sqrt(sum(x * x for x in a)) for a in axes]
    unit = lengths[0] if uniform_scale_ok else 1.0
    tol = 1e-3  # (a rotation written with three decimals, 0.707, is off by 2e-4)
    scaled = unit <= 0 or max(abs(n / unit - 1.0) for n in lengths) > tol
    sheared = not scaled and max(abs(sum(a * b for a, b in zip(axes[i], axes[j])))
                                 for i, j in ((0, 1), (0, 2), (1, 2))) > tol * unit ** 2
    if scaled or sheared:
        what = ("scales its axes (lengths " + ", ".join(f"{n:.4g}" for n in lengths) + ")"
                if scaled else "shears its axes")
        raise UnsupportedEmitterError(
            f"a '{plugin}' light whose to_world {what} is not supported: "
            f"Mitsuba's own path and ptracer render it differently; {fix} (Mitsuba's "
            "'rotate' does not normalize its axis: give it a unit axis)")


def _kind_in(kind: mi.UInt32, *kinds: int) -> mi.Bool:
    """Whether each lane's emitter kind is one of ``kinds``."""
    result = kind == kinds[0]
    for k in kinds[1:]:
        result |= kind == k
    return result


def _to_world(obj) -> list:
    """The 16 entries of ``obj``'s ``to_world`` matrix, column-major, as Python floats."""
    m = dr.ravel(mi.traverse(obj)["to_world"].matrix)
    return [float(m[k]) for k in range(16)]


def _texture(emitter: mi.Emitter, name: str) -> mi.Texture:
    """The texture ``name`` of ``emitter`` (Mitsuba exposes it only as the owner of its
    parameters, ``<name>.data``, ``<name>.value``, ...)."""
    params = mi.traverse(emitter)
    key = next(k for k in params.keys() if k.startswith(name + "."))
    return params.properties[key][2]


def light_point_interaction(ray: mi.Ray3f, emitter_is_infinite: mi.Bool) -> mi.Interaction3f:
    """An interaction at a light subpath's start, for density queries at the light."""
    it = dr.zeros(mi.Interaction3f, dr.width(ray.o))
    it.p = ray.o
    it.time = ray.time
    it.wavelengths = ray.wavelengths
    it.t = dr.select(emitter_is_infinite, dr.inf, 0.0)
    return it
