"""A thin-lens camera whose state frozen kernels can see.

Mitsuba 3.9's ``thinlens`` sensor keeps a JIT variable that it does not expose to Dr.Jit's
traversal, so ``dr.freeze`` cannot record a kernel that samples it ("created before recording
was started") and both integrators traced their kernels every pass with such a camera (a
128x128 cornell_box pass: 43 against 29 ms). ``ThinLens`` is the same camera model rebuilt
from the sensor's public parameters, every one of them an array the recording takes as an
input: the kernels call its ``sample_ray`` and ``sample_direction`` in place of the sensor's.
``tests/test_thin_lens.py`` checks both against the sensor's own: the rays bit for bit, the
camera connections to float32 rounding, but for one deliberate difference (points nearer than
the near clip plane, see ``sample_direction``).

The model (Pharr, Jakob and Humphreys, PBRT 3rd ed., 6.2.3; Mitsuba's ``thinlens``): a ray
leaves a point of the aperture disk of radius ``R`` toward the point of the plane in focus
(at ``focus_distance`` along the axis) that the pinhole camera would map to the image sample.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi


def kernel_camera(sensor: mi.Sensor):
    """What the kernels sample the camera through: ``ThinLens(sensor)`` for a thin lens, else
    the sensor itself (a perspective camera, which Dr.Jit records as it is)."""
    return ThinLens(sensor) if sensor.class_name() == "ThinLensCamera" else sensor


class ThinLens:
    """``sensor``'s thin lens, for the kernels (``sample_ray``, ``sample_direction``,
    ``world_transform``, ``near_clip``); its wavelengths are the sensor's own."""

    DRJIT_STRUCT = {"sensor": mi.Sensor, "to_world": mi.Matrix4f, "to_local": mi.Matrix4f,
                    "camera_to_sample": mi.Matrix4f, "sample_to_camera": mi.Matrix4f,
                    "radius": mi.Float, "focus": mi.Float, "near": mi.Float, "far": mi.Float,
                    "inv_image_area": mi.Float, "crop_size": mi.Vector2f}

    def __init__(self, sensor: mi.Sensor = None):
        if sensor is None:  # (Dr.Jit builds empty instances when it traverses the struct)
            return
        self.sensor = sensor
        to_world = sensor.world_transform()
        self.to_world = mi.Matrix4f(to_world.matrix)
        self.to_local = mi.Matrix4f(to_world.inverse().matrix)
        camera_to_sample = sensor.projection_transform()  # crop window in [0, 1]^2
        self.camera_to_sample = mi.Matrix4f(camera_to_sample.matrix)
        self.sample_to_camera = mi.Matrix4f(camera_to_sample.inverse().matrix)
        self.radius = mi.Float(mi.traverse(sensor)["aperture_radius"])
        self.focus = mi.Float(sensor.focus_distance())
        self.near = mi.Float(sensor.near_clip())
        self.far = mi.Float(sensor.far_clip())
        # The crop window's image rectangle on the camera's plane z = 1.
        lo, hi = (camera_to_sample.inverse() @ mi.Point3f(x, x, 0.0) for x in (0.0, 1.0))
        self.inv_image_area = dr.rcp(dr.abs((hi.x / hi.z - lo.x / lo.z)
                                            * (hi.y / hi.z - lo.y / lo.z)))
        self.crop_size = mi.Vector2f(sensor.film().crop_size())
        for name in self.DRJIT_STRUCT:
            if name != "sensor":
                dr.make_opaque(getattr(self, name))

    def world_transform(self) -> mi.AffineTransform4f:
        return mi.AffineTransform4f(self.to_world)

    def near_clip(self) -> mi.Float:
        return self.near

    def _lens_point(self, sample: mi.Point2f) -> mi.Point3f:
        disk = mi.warp.square_to_uniform_disk_concentric(sample) * self.radius
        return mi.Point3f(disk.x, disk.y, 0.0)

    def sample_ray(self, time, wavelength_sample, position_sample: mi.Point2f,
                   aperture_sample: mi.Point2f, active=True):
        """A camera ray through the crop-window position ``position_sample`` (in [0, 1]^2)
        from the lens point ``aperture_sample``, starting at the near clip plane (as the
        sensor's). Returns (ray, wavelength weight)."""
        wavelengths, weight = self.sensor.sample_wavelengths(
            dr.zeros(mi.SurfaceInteraction3f), wavelength_sample, active)
        near_p = mi.Point3f(mi.ProjectiveTransform4f(self.sample_to_camera) @ mi.Point3f(
            position_sample.x, position_sample.y, 0.0))
        lens = self._lens_point(aperture_sample)
        focus_p = near_p * (self.focus / near_p.z)
        d = mi.Vector3f(dr.normalize(focus_p - lens))
        to_world = mi.AffineTransform4f(self.to_world)
        inv_z = dr.rcp(d.z)
        near_t, far_t = self.near * inv_z, self.far * inv_z
        ray = mi.Ray3f()
        ray.d = to_world @ d
        ray.o = to_world @ lens + ray.d * near_t
        ray.maxt = far_t - near_t
        ray.time = time
        ray.wavelengths = wavelengths
        return ray, weight

    def sample_direction(self, it: mi.Interaction3f, aperture_sample: mi.Point2f, active=True):
        """The camera connection of the point ``it`` through the lens point ``aperture_sample``:
        a direction sample toward the lens (``pdf``: of that lens point per solid angle at
        ``it``; ``uv``: the image position in crop-window pixels) and the importance it carries,
        ``1 / (A cos^3 theta dist^2)`` for the image area ``A`` at unit distance."""
        local = mi.Point3f(mi.AffineTransform4f(self.to_local) @ it.p)
        lens = self._lens_point(aperture_sample)
        d = local - lens
        dist = dr.norm(d)
        d = d / dist
        cos_theta = d.z
        focus_p = lens + d * (self.focus / cos_theta)
        screen = mi.ProjectiveTransform4f(self.camera_to_sample) @ focus_p
        uv = mi.Point2f(screen.x, screen.y)
        # Between the clip planes only: the camera rays span them, and so does the perspective
        # camera's sample_direction. (Mitsuba's thin lens has no such test: light tracing
        # splatted points nearer than its near clip, which no camera ray can see.)
        valid = (mi.Bool(active) & (cos_theta > 0) & dr.all((uv >= 0) & (uv <= 1))
                 & (local.z >= self.near) & (local.z <= self.far))
        to_world = mi.AffineTransform4f(self.to_world)
        ds = dr.zeros(mi.DirectionSample3f, dr.width(it.p))
        ds.p = to_world @ lens
        ds.n = to_world @ mi.Vector3f(0, 0, 1)
        ds.d = (ds.p - it.p) / dist
        ds.dist = dist
        ds.time = it.time
        ds.uv = uv * self.crop_size
        ds.pdf = dr.select(valid, dr.square(dist) / (cos_theta * dr.pi * dr.square(self.radius)),
                           0.0)
        importance = self.inv_image_area / (cos_theta * dr.square(cos_theta) * dr.square(dist))
        return ds, mi.Spectrum(dr.select(valid, importance, 0.0))
