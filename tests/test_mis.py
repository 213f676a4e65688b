"""Tests of bsblc_mi.mis and of the recursive MIS weights of lvc_bpt against a brute-force oracle
[ALGORITHM.md 9.4].

The oracle: random full paths x0 (camera) .. xk (on the area light) of a small diffuse scene are
built explicitly; for every technique (s light vertices, t = k + 1 - s eye vertices) its density
p_{s,t} is the pbrt-style product of area densities, from analytic formulas only (pinhole film
density 1 / (A cos^3), cosine lobes cos / pi, uniform area sampling of the light), with the light
tracing technique counted ``light_paths`` times. Its balance weight is n p_{s,t} / sum n p.

Under test: the recursive dVCM / dVC quantities of ALGORITHM.md 2 as lvc_bpt.py computes them,
with the same Mitsuba calls (sensor importance, bsdf.pdf and the reverse pdf, EmitterTable
densities, scene.pdf_emitter_direction) and mis.py's heuristic, conversion and weight. The
recursion lives inline in lvc_bpt.py's kernels, so ``RecursiveMIS`` below restates it line by
line; the connection weight is also taken from ``LVCBPTIntegrator.connect`` itself.
"""
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import bsblc_mi  # noqa: F401  (registers lvc_bpt)
from bsblc_mi import mis
from bsblc_mi.emitters import EmitterTable
from bsblc_mi.bsdf_calls import reverse_pdf
from bsblc_mi.vertex_cache import LightVertices

from _stats import diffuse_box

N_PATHS = 2048
LIGHT_HALF = 0.7       # half-size of the square light: large, so that emitter hits matter
RES = 16


# --- mis.py basics ------------------------------------------------------------------------------
def test_heuristic_values():
    x = mi.Float([0.0, 0.5, 2.0])
    assert np.allclose(mis.heuristic(x, "balance"), [0.0, 0.5, 2.0])
    assert np.allclose(mis.heuristic(x, "power"), [0.0, 0.25, 4.0])
    assert mis.heuristic(3.0, "power") == 9.0
    with pytest.raises(ValueError, match="mis"):
        mis.heuristic(x, "maximum")


def test_pdf_w_to_a_and_weight_from_sums():
    # 0.5 sr^-1 seen from 2 units away at 60 degrees: 0.5 cos(60) / 4.
    assert np.allclose(mis.pdf_w_to_a(mi.Float(0.5), mi.Float(4.0), mi.Float(-0.5)), 0.0625)
    assert np.allclose(mis.weight_from_sums(mi.Float(1.0), mi.Float(2.0)), 0.25)
    assert np.allclose(mis.weight_from_sums(mi.Float(1.0), mi.Float(2.0), mi.Float(1.0)), 0.2)


# --- random full paths --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene():
    return mi.load_dict(diffuse_box(res=RES, spp=1, light_size=LIGHT_HALF))


class Paths:
    """``n`` random full paths of ``k`` segments: eye-side interactions ``si[1..k-1]`` (``wi``
    toward the camera side), the camera position ``p0`` and the light sample ``ds`` of ``xk``;
    ``valid`` marks the lanes where every vertex carries light (numpy bool)."""

    def __init__(self, scene: mi.Scene, k: int, seed: int):
        sensor = scene.sensors()[0]
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(seed, N_PATHS)
        ctx = mi.BSDFContext()
        ray, _ = sensor.sample_ray(0.0, 0.5, sampler.next_2d(), sampler.next_2d())
        self.p0 = mi.Point3f(sensor.world_transform().translation())
        self.si = [None]
        valid = mi.Bool(True)
        for _ in range(1, k):
            si = scene.ray_intersect(ray)
            valid &= si.is_valid() & (si.emitter(scene) == None) & (si.wi.z > 0)  # noqa: E711
            self.si.append(si)
            bs, _ = si.bsdf().sample(ctx, si, sampler.next_1d(), sampler.next_2d(), valid)
            ray = si.spawn_ray(si.to_world(bs.wo))
        # Directions from positions: a spawned ray starts a little off its vertex, which turns
        # the traced wi by ~offset / distance (1 % on 1 cm edges in corners), and the densities
        # of the oracle are functions of the positions.
        camera = self.p0
        for i in range(1, k):
            self.si[i] = RecursiveMIS.facing(self.si[i], camera if i == 1 else self.si[i - 1].p)
        last = self.si[-1]
        self.ds, weight = scene.sample_emitter_direction(last, sampler.next_2d(), True, valid)
        f = last.bsdf().eval(ctx, last, last.to_local(self.ds.d), valid)
        valid &= (self.ds.pdf > 0) & dr.all(weight > 0) & dr.all(f > 0)
        self.k = k
        self.valid = np.asarray(valid, dtype=bool)
        assert self.valid.sum() > N_PATHS // 8, "too few valid paths for the oracle"

    def points(self):
        """Numpy positions x0..xk and normals (x0: None)."""
        pts = [np.asarray(self.p0, dtype=np.float64).reshape(3, 1).repeat(N_PATHS, axis=1)]
        nrm = [None]
        for si in self.si[1:]:
            pts.append(np.asarray(si.p, dtype=np.float64))
            nrm.append(np.asarray(si.n, dtype=np.float64))
        pts.append(np.asarray(self.ds.p, dtype=np.float64))
        nrm.append(np.asarray(self.ds.n, dtype=np.float64))
        return pts, nrm


# --- the oracle -----------------------------------------------------------------------------
def camera_forward(sensor: mi.Sensor) -> np.ndarray:
    """The camera's viewing direction in world space, ``(3, 1)``."""
    return np.asarray(sensor.world_transform() @ mi.Vector3f(0, 0, 1),
                      dtype=np.float64).reshape(3, 1)


def oracle_weights(scene: mi.Scene, paths: Paths, light_paths: int, kind: str) -> np.ndarray:
    """Weights ``(k + 1, n)`` indexed by s, from analytic area densities (float64)."""
    k = paths.k
    x, n = paths.points()
    sensor = scene.sensors()[0]
    fov_x = float(dr.ravel(mi.traverse(sensor)["x_fov"])[0])
    tan_x = math.tan(math.radians(fov_x) / 2)
    w_px, h_px = sensor.film().size()
    film_area = 4 * tan_x * tan_x * h_px / w_px  # image plane at distance 1
    forward = camera_forward(sensor)

    def unit(a, b):
        d = b - a
        dist = np.linalg.norm(d, axis=0)
        return d / np.where(dist > 0, dist, 1.0), np.where(dist > 0, dist, 1.0)

    def cos(nv, u):
        return np.abs(np.sum(nv * u, axis=0))

    # eye-side area density of x_i (i >= 1) given x_{i-1}, x_{i-2}
    p_eye = [None] * (k + 1)
    u, d = unit(x[0], x[1])
    cos_theta = np.sum(forward * u, axis=0)
    p_eye[1] = 1.0 / (film_area * cos_theta ** 3) * cos(n[1], u) / d ** 2
    for i in range(2, k + 1):
        u, d = unit(x[i - 1], x[i])
        p_eye[i] = cos(n[i - 1], u) / math.pi * cos(n[i], u) / d ** 2
    # light-side area density of x_j given x_{j+1}, x_{j+2}
    light_area = (2 * LIGHT_HALF) ** 2
    p_light = [None] * (k + 1)
    p_light[k] = np.full(x[k].shape[1], 1.0 / light_area)  # emission position = NEE density
    for j in range(k - 1, 0, -1):
        u, d = unit(x[j + 1], x[j])
        p_light[j] = cos(n[j + 1], u) / math.pi * cos(n[j], u) / d ** 2
    p = []
    for s in range(0, k + 1):
        t = k + 1 - s
        dens = np.ones(x[0].shape[1])
        for i in range(1, t):
            dens = dens * p_eye[i]
        for j in range(k, k - s, -1):
            dens = dens * p_light[j]
        p.append(dens * (light_paths if t == 1 else 1.0))
    p = mis.heuristic(np.array(p), kind)
    with np.errstate(invalid="ignore", divide="ignore"):
        return p / p.sum(axis=0)


# --- the recursion as lvc_bpt.py computes it -------------------------------------------------
class RecursiveMIS:
    """dVCM / dVC of ALGORITHM.md 2, restated from lvc_bpt.py's kernels (eye pass, light pass,
    light tracing) for explicitly given paths, with the same Mitsuba calls."""

    def __init__(self, scene: mi.Scene, light_paths: int, kind: str):
        self.scene, self.light_paths, self.kind = scene, light_paths, kind
        self.sensor = scene.sensors()[0]
        self.table = EmitterTable(scene)
        self.ctx = mi.BSDFContext(mi.TransportMode.Radiance)
        self.ctx_light = mi.BSDFContext(mi.TransportMode.Importance)

    def h(self, x):
        return mis.heuristic(x, self.kind)

    @staticmethod
    def facing(si: mi.SurfaceInteraction3f, toward: mi.Point3f) -> mi.SurfaceInteraction3f:
        """A copy of ``si`` whose ``wi`` points to ``toward``."""
        out = mi.SurfaceInteraction3f(si)
        out.wi = si.to_local(dr.normalize(toward - si.p))
        return out

    def camera_pdf_a(self, si: mi.SurfaceInteraction3f) -> mi.Float:
        _, importance = self.sensor.sample_direction(si, mi.Point2f(0.5))
        to_cam = dr.normalize(mi.Point3f(self.sensor.world_transform().translation()) - si.p)
        return importance[0] * dr.abs(dr.dot(si.n, to_cam))

    def scatter(self, ctx, si, next_p, dVCM, dVC):
        """The update after sampling the direction from ``si`` (its ``wi``) toward ``next_p``."""
        wo_world = dr.normalize(next_p - si.p)
        wo = si.to_local(wo_world)
        bsdf = si.bsdf()
        pdf_fwd = bsdf.pdf(ctx, si, wo)
        pdf_rev = reverse_pdf(bsdf, ctx, si, wo, True)
        cos_out = dr.abs(dr.dot(si.n, wo_world))
        dVC = self.h(cos_out / pdf_fwd) * (dVC * self.h(pdf_rev) + dVCM)
        dVCM = self.h(dr.rcp(pdf_fwd))
        return dVCM, dVC

    def eye_states(self, paths: Paths):
        """(dVCM, dVC) at each eye vertex x1..x_{k-1}, after its hit update (index = vertex)."""
        states = [None]
        si1 = paths.si[1]
        dVCM = self.h(self.light_paths / self.camera_pdf_a(si1))
        dVC = mi.Float(0.0)
        states.append((dVCM, dVC))
        for i in range(2, paths.k):
            prev, si = paths.si[i - 1], paths.si[i]
            dVCM, dVC = self.scatter(self.ctx, prev, si.p, dVCM, dVC)
            dist2 = dr.squared_norm(si.p - prev.p)
            cos_hit = dr.abs(dr.dot(si.n, dr.normalize(si.p - prev.p)))
            dVCM = dVCM * self.h(dist2) / self.h(cos_hit)
            dVC = dVC / self.h(cos_hit)
            states.append((dVCM, dVC))
        return states

    def emission_pdf_w(self, ds: mi.DirectionSample3f, d_out: mi.Vector3f) -> mi.Float:
        cos_light = dr.abs(dr.dot(ds.n, d_out))
        it = dr.zeros(mi.Interaction3f, dr.width(ds.p))
        it.p = ds.p
        return self.table.emission_pdf_w(ds.emitter, it, d_out, cos_light, True)

    def light_states(self, paths: Paths):
        """(dVCM, dVC) at each light vertex x_{k-1}..x1 (index = vertex), with the interaction
        facing the light side, as the light pass stores them."""
        k, ds = paths.k, paths.ds
        states = {}
        y = self.facing(paths.si[k - 1], ds.p)
        d_out = dr.normalize(y.p - ds.p)
        cos_light = dr.abs(dr.dot(ds.n, d_out))
        emission = self.emission_pdf_w(ds, d_out)
        dVC = self.h(cos_light / emission)
        # first hit: NEE density of y0 seen from y1, converted to area
        ds_y0 = dr.zeros(mi.DirectionSample3f, dr.width(ds.p))
        dist2 = dr.squared_norm(y.p - ds.p)
        ds_y0.p, ds_y0.n, ds_y0.d, ds_y0.dist = ds.p, ds.n, -d_out, dr.sqrt(dist2)
        ds_y0.emitter, ds_y0.delta = ds.emitter, False
        direct_pdf = self.table.direct_pdf(self.scene, y, ds_y0, True)
        direct_pdf_a = direct_pdf * cos_light / dist2
        cos_hit = dr.abs(dr.dot(y.n, d_out))
        dVCM = self.h(direct_pdf_a * dist2 / emission) / self.h(cos_hit)
        dVC = dVC / self.h(cos_hit)
        states[k - 1] = (y, dVCM, dVC)
        for j in range(k - 2, 0, -1):
            y_prev = y
            dVCM, dVC = self.scatter(self.ctx_light, y_prev, paths.si[j].p, dVCM, dVC)
            y = self.facing(paths.si[j], y_prev.p)
            dist2 = dr.squared_norm(y.p - y_prev.p)
            cos_hit = dr.abs(dr.dot(y.n, dr.normalize(y.p - y_prev.p)))
            dVCM = dVCM * self.h(dist2) / self.h(cos_hit)
            dVC = dVC / self.h(cos_hit)
            states[j] = (y, dVCM, dVC)
        return states

    # --- the technique weights (ALGORITHM.md 2 table, lvc_bpt.py's formulas) ----------------
    def weight_emitter_hit(self, paths: Paths, eye) -> mi.Float:
        """s = 0: the eye path x0..x_{k-1} continues to x_k and hits the light."""
        k, ds = paths.k, paths.ds
        z = paths.si[k - 1]
        dVCM, dVC = self.scatter(self.ctx, z, ds.p, *eye[k - 1])
        d = ds.p - z.p
        dist2 = dr.squared_norm(d)
        cos_hit = dr.abs(dr.dot(ds.n, dr.normalize(d)))
        dVCM = dVCM * self.h(dist2) / self.h(cos_hit)
        dVC = dVC / self.h(cos_hit)
        hit = dr.zeros(mi.DirectionSample3f, dr.width(ds.p))
        hit.p, hit.n, hit.d = ds.p, ds.n, dr.normalize(d)
        hit.dist, hit.emitter = dr.sqrt(dist2), ds.emitter
        direct_pdf = self.table.direct_pdf(self.scene, mi.Interaction3f(z), hit, True)
        direct_pdf = direct_pdf * cos_hit / dist2
        emission = self.emission_pdf_w(ds, -dr.normalize(d))
        w_camera = self.h(direct_pdf) * dVCM + self.h(emission) * dVC
        return mis.weight_from_sums(0.0, w_camera)

    def weight_nee(self, paths: Paths, eye) -> mi.Float:
        """s = 1: next-event estimation from x_{k-1}."""
        k, ds = paths.k, paths.ds
        z = paths.si[k - 1]
        dVCM, dVC = eye[k - 1]
        wo = z.to_local(ds.d)
        bsdf = z.bsdf()
        pdf_fwd = bsdf.pdf(self.ctx, z, wo)
        pdf_rev = reverse_pdf(bsdf, self.ctx, z, wo, True)
        cos_at_light = dr.abs(dr.dot(ds.n, ds.d))
        cos_to_light = dr.abs(dr.dot(z.n, ds.d))
        emission = self.emission_pdf_w(ds, -ds.d)
        w_light = self.h(pdf_fwd / ds.pdf)
        w_camera = (self.h(emission * cos_to_light / (ds.pdf * cos_at_light))
                    * (dVCM + dVC * self.h(pdf_rev)))
        return mis.weight_from_sums(w_light, w_camera)

    def connection_sums(self, z, dVCM_z, dVC_z, y, dVCM_y, dVC_y):
        """s >= 2, t >= 2: (w_light, w_camera) of the connection z - y."""
        d = y.p - z.p
        dist2 = dr.squared_norm(d)
        direction = dr.normalize(d)
        wo_z = z.to_local(direction)
        bsdf_z = z.bsdf()
        pdf_z_fwd = bsdf_z.pdf(self.ctx, z, wo_z)
        pdf_z_rev = reverse_pdf(bsdf_z, self.ctx, z, wo_z, True)
        wo_y = y.to_local(-direction)
        bsdf_y = y.bsdf()
        pdf_y_fwd = bsdf_y.pdf(self.ctx_light, y, wo_y)
        pdf_y_rev = reverse_pdf(bsdf_y, self.ctx_light, y, wo_y, True)
        cos_z, cos_y = dr.dot(z.n, direction), dr.dot(y.n, direction)
        w_light = (self.h(mis.pdf_w_to_a(pdf_z_fwd, dist2, cos_y))
                   * (dVCM_y + dVC_y * self.h(pdf_y_rev)))
        w_camera = (self.h(mis.pdf_w_to_a(pdf_y_fwd, dist2, cos_z))
                    * (dVCM_z + dVC_z * self.h(pdf_z_rev)))
        return w_light, w_camera

    def weight_light_tracing(self, light, paths: Paths = None) -> mi.Float:
        """t = 1: light vertex x1 connected to the camera."""
        y, dVCM, dVC = light[1]
        to_cam = dr.normalize(mi.Point3f(self.sensor.world_transform().translation()) - y.p)
        wo = y.to_local(to_cam)
        bsdf = y.bsdf()
        pdf_rev = reverse_pdf(bsdf, self.ctx_light, y, wo, True)
        dVCM = self.light_tracing_dVCM(y, bsdf, to_cam, wo, dVCM, paths)
        w_light = self.h(self.camera_pdf_a(y) / self.light_paths) * (dVCM + dVC * self.h(pdf_rev))
        return mis.weight_from_sums(w_light, 0.0)

    def light_tracing_dVCM(self, y, bsdf, to_cam, wo, dVCM, paths):
        """dVCM of x1 in the light-tracing weight: as stored (test_mis_bslc.py adds a patch)."""
        return dVCM

    def weights(self, paths: Paths) -> np.ndarray:
        """Weights ``(k + 1, n)`` indexed by s."""
        k = paths.k
        eye, light = self.eye_states(paths), self.light_states(paths)
        w = [self.weight_emitter_hit(paths, eye), self.weight_nee(paths, eye)]
        for s in range(2, k):
            t = k + 1 - s
            z = paths.si[t - 1]
            y, dVCM_y, dVC_y = light[t]
            w.append(mis.weight_from_sums(*self.connection_sums(z, *eye[t - 1], y, dVCM_y, dVC_y)))
        w.append(self.weight_light_tracing(light))
        return np.array([np.asarray(v, dtype=np.float64) for v in w])


def _check(oracle: np.ndarray, recursive: np.ndarray, valid: np.ndarray):
    o, r = oracle[:, valid], recursive[:, valid]
    assert np.all(np.isfinite(r))
    np.testing.assert_allclose(r.sum(axis=0), 1.0, rtol=2e-3)
    # float32 Mitsuba densities vs float64 analytic ones
    np.testing.assert_allclose(r, o, rtol=5e-3, atol=1e-5)
    # not vacuous: every technique gets a non-negligible share on some paths
    assert np.all(o.max(axis=1) > 0.01)


@pytest.mark.parametrize("k", [2, 3])
@pytest.mark.parametrize("kind,light_paths", [("balance", 1), ("balance", 3), ("power", 1)])
def test_recursive_weights_match_oracle(scene, k, kind, light_paths):
    paths = Paths(scene, k, seed=11 + k)
    oracle = oracle_weights(scene, paths, light_paths, kind)
    recursive = RecursiveMIS(scene, light_paths, kind).weights(paths)
    _check(oracle, recursive, paths.valid)


def test_oracle_camera_density_matches_sensor(scene):
    """MITSUBA_NOTES: the sensor's importance times the cosine is the film's area density,
    the oracle's 1 / (A cos^3 theta) * cos / d^2."""
    paths = Paths(scene, 2, seed=3)
    x, n = paths.points()
    rec = np.asarray(RecursiveMIS(scene, 1, "balance").camera_pdf_a(paths.si[1]), dtype=np.float64)
    sensor = scene.sensors()[0]
    tan_x = math.tan(math.radians(float(dr.ravel(mi.traverse(sensor)["x_fov"])[0])) / 2)
    forward = camera_forward(sensor)
    d = x[1] - x[0]
    dist = np.linalg.norm(d, axis=0)
    u = d / dist
    expected = 1.0 / (4 * tan_x ** 2 * np.sum(forward * u, axis=0) ** 3) \
        * np.abs(np.sum(n[1] * u, axis=0)) / dist ** 2
    np.testing.assert_allclose(rec[paths.valid], expected[paths.valid], rtol=2e-3)


@pytest.mark.parametrize("kind", ["balance", "power"])
def test_kernel_connection_weight(scene, kind):
    """``LVCBPTIntegrator.connect`` (the kernel's own code) gives the oracle's weight for the
    (s, t) = (2, 2) technique of length-3 paths: its weighted contribution divided by its
    unweighted one (``debug_technique = connection``)."""
    paths = Paths(scene, 3, seed=5)
    rec = RecursiveMIS(scene, 1, kind)
    eye, light = rec.eye_states(paths), rec.light_states(paths)
    z = paths.si[1]
    y_si, dVCM_y, dVC_y = light[2]
    y = dr.zeros(LightVertices, N_PATHS)
    y.p, y.n, y.uv, y.wi = y_si.p, y_si.n, y_si.uv, y_si.wi
    y.sh_n, y.sh_s = y_si.sh_frame.n, y_si.sh_frame.s
    y.shape = dr.reinterpret_array(mi.UInt32, y_si.shape)
    y.prim_index, y.path_length = y_si.prim_index, mi.UInt32(1)
    y.dVCM, y.dVC, y.beta = dVCM_y, dVC_y, mi.Spectrum(1.0)
    if hasattr(y, "prev_dist"):
        y.prev_dist = dr.norm(paths.ds.p - y_si.p)
    out = {}
    for name, params in (("weighted", {"mis": kind}),
                         ("unweighted", {"mis": kind, "debug_technique": "connection"})):
        integ = mi.load_dict({"type": "lvc_bpt", **params})
        out[name] = np.asarray(integ.connect(
            scene, z, z.bsdf(), mi.Spectrum(1.0), eye[1][0], eye[1][1], mi.UInt32(1), y,
            z.wavelengths, rec.ctx, rec.ctx_light, mi.Bool(True)), dtype=np.float64)[0]
    ok = paths.valid & (out["unweighted"] > 0)
    assert ok.sum() > N_PATHS // 8
    kernel_w = out["weighted"][ok] / out["unweighted"][ok]
    oracle = oracle_weights(scene, paths, 1, kind)[2][ok]
    np.testing.assert_allclose(kernel_w, oracle, rtol=5e-3, atol=1e-5)
