"""MIS weights of LVC-BPT with the BSLC technique sum to one on random full paths
[ALGORITHM.md 9.4, 6].

The oracle: random full paths x0 (camera) .. xk (on the area light) of a box whose back wall is a
GGX ``roughconductor`` (the first eye vertex x1 is eligible when it lies there) and whose other
surfaces are diffuse. Every technique (s light vertices, t = k + 1 - s eye vertices) gets its
pbrt-style density, a product of area densities: the pinhole film density 1 / (A cos^3), BSDF
solid-angle densities from Mitsuba's ``bsdf.pdf`` (forward along the subpath that samples them),
cosine emission and uniform area sampling of the light, light tracing counted ``light_paths``
times. The BSLC technique for the split (x1 eye end, x2 light end), present when x1 is eligible
and x2 is a surface, has density ``N P(x1, x2) p_{k-1,2}`` [ALGORITHM.md 6]; its ``P`` is
``BSLCTechnique.prob`` (the definition of the technique, not the code under test). Weights are
``h(p_i) / sum_j h(p_j)``.

Under test: the recursion as lvc_bpt.py computes it (``RecursiveMIS`` of test_mis.py, which
restates the kernels' dVCM / dVC updates line by line) with the three patches of ALGORITHM.md 6
restated from lvc_bpt.py's kernels (Patch 1 in the eye loop, Patch 2 in ``connect``, Patch 3 in
``camera_splats``) and the BSLC weight ``h(N P) / (1 + w_light + w_camera + h(N P))``;
``LVCBPTIntegrator.connect`` itself is also checked for Patch 2 and the BSLC weight.
``test_dropping_a_patch_breaks_the_sum`` shows that each patch is needed (the check can fail).
"""
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import bsblc_mi  # noqa: F401  (registers lvc_bpt and bslc_bpt)
from bsblc_mi import mis
from bsblc_mi.bslc import BSLCTechnique
from bsblc_mi.vertex_cache import LightVertices

from _stats import diffuse_box
from test_mis import N_PATHS, Paths, RecursiveMIS, camera_forward

LIGHT_HALF = 0.7
RES = 16
N_LIGHT = RES * RES       # light subpaths per pass N of the technique
ALPHA_MAX = 0.5


def glossy_box(alpha: float) -> mi.Scene:
    """The diffuse box of _stats.py with a GGX mirror (Fresnel 1) as its back wall."""
    d = diffuse_box(res=RES, spp=1, light_size=LIGHT_HALF)
    d["back"]["bsdf"] = {"type": "roughconductor", "distribution": "ggx", "alpha": alpha}
    return mi.load_dict(d)


@pytest.fixture(scope="module")
def scenes():
    cache = {}

    def get(alpha: float) -> mi.Scene:
        if alpha not in cache:
            cache[alpha] = glossy_box(alpha)
        return cache[alpha]
    return get


def technique(scene: mi.Scene, alpha: float, lobe: str, kind: str) -> BSLCTechnique:
    # c: N P ~ 1 at the peak of the lobe 2 units away (Psi ~ 1 / (4 pi alpha^2),
    # ALGORITHM.md 3.4); make_paths calibrates it on the paths.
    c = 4 * math.pi * alpha ** 2 * 4.0 / N_LIGHT
    return BSLCTechnique(scene, ALPHA_MAX, lobe, c, N_LIGHT, lambda x: mis.heuristic(x, kind))


def facing(si, toward):
    return RecursiveMIS.facing(si, toward)


def vertex_si(paths: Paths, i: int, toward: mi.Point3f):
    """Interaction of eye-side vertex ``i`` (1..k-1) with ``wi`` toward ``toward``."""
    return facing(paths.si[i], toward)


def position(paths: Paths, i: int) -> mi.Point3f:
    if i == 0:
        return paths.p0
    return paths.ds.p if i == paths.k else paths.si[i].p


# --- the oracle -----------------------------------------------------------------------------
def bslc_at_x1(tech: BSLCTechnique, paths: Paths):
    """(eligible, P(x1, x2)) of the split (x1, x2), x1 facing the camera; P = 0 where x2 is the
    light (k = 2: emitter vertices are not cached, ALGORITHM.md 1)."""
    z = paths.si[1]
    bsdf = z.bsdf()
    ok, alpha = tech.eligible(z, bsdf, mi.Bool(paths.k >= 3))
    lobe = tech.make_lobe(z, z.to_world(z.wi), alpha)
    p = tech.prob_at(lobe, z, bsdf, position(paths, 2), ok) if paths.k >= 3 else mi.Float(0.0)
    return ok, dr.select(ok, p, 0.0)


def oracle_weights(scene: mi.Scene, paths: Paths, tech: BSLCTechnique, light_paths: int,
                   kind: str, use_bslc: bool = True):
    """Weights ``(k + 2, n)``: rows s = 0..k, then the BSLC technique (float64), and a mask of
    the lanes whose densities are all positive and finite."""
    k = paths.k
    sensor = scene.sensors()[0]
    ctx_e = mi.BSDFContext(mi.TransportMode.Radiance)
    ctx_l = mi.BSDFContext(mi.TransportMode.Importance)
    x = [np.asarray(position(paths, i), dtype=np.float64) for i in range(k + 1)]
    x[0] = x[0].reshape(3, -1).repeat(N_PATHS, axis=1) if x[0].shape[-1] != N_PATHS else x[0]
    nrm = [None] + [np.asarray(paths.si[i].n, dtype=np.float64) for i in range(1, k)] \
        + [np.asarray(paths.ds.n, dtype=np.float64)]

    def geo(a, b):
        """Unit direction a -> b, and |cos at b| / d^2 (the solid angle -> area factor)."""
        d = x[b] - x[a]
        dist = np.linalg.norm(d, axis=0)
        dist = np.where(dist > 0, dist, np.nan)  # invalid lanes, masked by ``ok``
        u = d / dist
        return u, np.abs(np.sum(nrm[b] * u, axis=0)) / dist ** 2

    def pdf(i, came_from, goes_to, ctx):
        """Mitsuba's solid-angle density of sampling x_goes_to at eye-side vertex x_i."""
        si = vertex_si(paths, i, position(paths, came_from))
        wo = si.to_local(dr.normalize(position(paths, goes_to) - si.p))
        return np.asarray(si.bsdf().pdf(ctx, si, wo), dtype=np.float64)

    # eye-side area density of x_i given x_{i-1}, x_{i-2}
    fov_x = float(dr.ravel(mi.traverse(sensor)["x_fov"])[0])
    tan_x = math.tan(math.radians(fov_x) / 2)
    w_px, h_px = sensor.film().size()
    film_area = 4 * tan_x * tan_x * h_px / w_px
    u, g = geo(0, 1)
    cos_theta = np.sum(camera_forward(sensor) * u, axis=0)
    p_eye = [None, g / (film_area * cos_theta ** 3)]
    for i in range(2, k + 1):
        p_eye.append(pdf(i - 1, i - 2, i, ctx_e) * geo(i - 1, i)[1])
    # light-side area density of x_j given x_{j+1}, x_{j+2}
    p_light = [None] * (k + 1)
    p_light[k] = np.full(N_PATHS, 1.0 / (2 * LIGHT_HALF) ** 2)
    u, g = geo(k, k - 1)
    p_light[k - 1] = np.abs(np.sum(nrm[k] * u, axis=0)) / math.pi * g
    for j in range(k - 2, 0, -1):
        p_light[j] = pdf(j + 1, j + 2, j, ctx_l) * geo(j + 1, j)[1]
    p = []
    for s in range(0, k + 1):
        t = k + 1 - s
        dens = np.ones(N_PATHS)
        for i in range(1, t):
            dens = dens * p_eye[i]
        for j in range(k, k - s, -1):
            dens = dens * p_light[j]
        p.append(dens * (light_paths if t == 1 else 1.0))
    # BSLC: N P times the density of the connection at the same split (s = k - 1, t = 2)
    # [ALGORITHM.md 6]
    _, prob = bslc_at_x1(tech, paths)
    p.append(tech.n_light * np.asarray(prob, dtype=np.float64) * p[k - 1] if use_bslc
             else np.zeros(N_PATHS))
    p = np.array(p)
    ok = np.all(np.isfinite(p[:k + 1]) & (p[:k + 1] > 0), axis=0)
    hp = mis.heuristic(p, kind)
    with np.errstate(invalid="ignore", divide="ignore"):
        return hp / hp.sum(axis=0), ok


# --- the recursion with the BSLC patches, as lvc_bpt.py computes it -----------------------
class BSLCRecursiveMIS(RecursiveMIS):
    """test_mis.RecursiveMIS plus the patches of ALGORITHM.md 6 as lvc_bpt.py applies them;
    ``patches`` names the ones applied (to show each is needed)."""

    def __init__(self, scene, light_paths, kind, tech: BSLCTechnique, patches=(1, 2, 3)):
        super().__init__(scene, light_paths, kind)
        self.tech, self.patches = tech, tuple(patches)

    def eye_states(self, paths: Paths):
        states = super().eye_states(paths)
        if 1 in self.patches and paths.k >= 3:
            # Patch 1 (eye loop): the ray sampled at eligible x1 hits the surface x2; after the
            # hit update dVCM *= 1 + h(N P(x1, x2)); later states follow by the recursion.
            ok, p = bslc_at_x1(self.tech, paths)
            dVCM, dVC = states[2]
            states[2] = (dr.select(ok, dVCM * (1.0 + self.tech.split_count(p)), dVCM), dVC)
            for i in range(3, paths.k):
                prev, si = paths.si[i - 1], paths.si[i]
                dVCM, dVC = self.scatter(self.ctx, prev, si.p, *states[i - 1])
                dist2 = dr.squared_norm(si.p - prev.p)
                cos_hit = dr.abs(dr.dot(si.n, dr.normalize(si.p - prev.p)))
                states[i] = (dVCM * self.h(dist2) / self.h(cos_hit), dVC / self.h(cos_hit))
        return states

    def light_tracing_dVCM(self, y, bsdf, to_cam, wo, dVCM, paths):
        if 3 not in self.patches or paths is None or paths.k < 3:
            return dVCM
        # Patch 3 (camera_splats): x1 eligible with w' toward the camera, its predecessor x2
        # a surface (path_length > 1).
        tech = self.tech
        si_eye = mi.SurfaceInteraction3f(y)
        si_eye.wi = wo
        at_z, alpha = tech.eligible(si_eye, bsdf, mi.Bool(True))
        lobe = tech.make_lobe(y, to_cam, alpha)
        p = tech.prob_at(lobe, si_eye, bsdf, position(paths, 2), at_z)
        return dr.select(at_z, dVCM * (1.0 + tech.split_count(p)), dVCM)

    def weights(self, paths: Paths) -> np.ndarray:
        """Weights ``(k + 2, n)``: s = 0..k, then the BSLC technique."""
        k = paths.k
        eye, light = self.eye_states(paths), self.light_states(paths)
        w = [self.weight_emitter_hit(paths, eye), self.weight_nee(paths, eye)]
        bslc = dr.zeros(mi.Float, N_PATHS)
        for s in range(2, k):
            t = k + 1 - s
            z = paths.si[t - 1]
            y, dVCM_y, dVC_y = light[t]
            sums = self.connection_sums(z, *eye[t - 1], y, dVCM_y, dVC_y)
            extra = mi.Float(0.0)
            if t == 2:
                # the split (x1, x2): the roulette's count h(N P) [ALGORITHM.md 6]
                ok, p = bslc_at_x1(self.tech, paths)
                extra = dr.select(ok, self.tech.split_count(p), 0.0)
                bslc = extra * mis.weight_from_sums(*sums, extra)
            w.append(mis.weight_from_sums(*sums, extra if 2 in self.patches else 0.0))
        w.append(self.weight_light_tracing(light, paths))
        w.append(bslc)
        return np.array([np.asarray(v, dtype=np.float64) for v in w])


def make_paths(scene, k: int, seed: int, tech: BSLCTechnique):
    """Random paths of ``k`` segments and where x1 is eligible; for ``k >= 3`` sets ``c`` so
    that the median ``N P(x1, x2)`` is 1 (P is linear in c below its clamp), giving the BSLC
    technique every share from ~0 to ~1."""
    paths = Paths(scene, k, seed)
    if k >= 3:
        tech.set_c(1e-9)
        ok, p = bslc_at_x1(tech, paths)
        p = np.asarray(p, dtype=np.float64)[np.asarray(ok, dtype=bool)]
        tech.set_c(1e-9 / (tech.n_light * np.median(p[p > 0])))
    eligible = np.asarray(bslc_at_x1(tech, paths)[0], dtype=bool) if k >= 3 else \
        np.asarray(tech.eligible(paths.si[1], paths.si[1].bsdf(), mi.Bool(True))[0], dtype=bool)
    return paths, eligible


CASES = [(k, alpha, lobe, kind) for k in (2, 3, 4) for alpha in (0.05, 0.3)
         for lobe, kind in (("bound", "balance"), ("true", "power"))] \
    + [(3, 0.05, "true", "balance"), (3, 0.3, "bound", "power")]


@pytest.mark.parametrize("k,alpha,lobe,kind", CASES)
def test_weights_with_bslc_sum_to_one(scenes, k, alpha, lobe, kind):
    scene = scenes(alpha)
    tech = technique(scene, alpha, lobe, kind)
    paths, eligible = make_paths(scene, k, 100 + k, tech)
    oracle, ok = oracle_weights(scene, paths, tech, 1, kind)
    rec = BSLCRecursiveMIS(scene, 1, kind, tech).weights(paths)
    lanes = paths.valid & ok
    assert (lanes & eligible).sum() >= 100, "too few paths through an eligible x1"
    r, o = rec[:, lanes], oracle[:, lanes]
    assert np.all(np.isfinite(r))
    # Both sides use the same float32 Mitsuba densities: they agree to ~3e-7 (measured).
    np.testing.assert_allclose(r.sum(axis=0), 1.0, rtol=1e-5)
    np.testing.assert_allclose(r, o, rtol=1e-4, atol=1e-5)
    if k >= 3:
        # not vacuous: the BSLC technique takes a real share on some paths, not all of it
        share = o[-1][eligible[lanes]]
        assert share.max() > 0.5 and share.min() < 0.05
    else:
        assert np.all(r[-1] == 0)


@pytest.mark.parametrize("patch", [1, 2, 3])
@pytest.mark.parametrize("k", [3, 4])
def test_dropping_a_patch_breaks_the_sum(scenes, patch, k):
    """Each patch of ALGORITHM.md 6 is needed: without it the weights of paths through an
    eligible x1 no longer sum to one (and agree with the oracle elsewhere)."""
    alpha, kind = 0.05, "balance"
    scene = scenes(alpha)
    tech = technique(scene, alpha, "bound", kind)
    paths, eligible = make_paths(scene, k, 200 + k, tech)
    _, ok = oracle_weights(scene, paths, tech, 1, kind)
    lanes = paths.valid & ok
    patches = tuple(q for q in (1, 2, 3) if q != patch)
    total = BSLCRecursiveMIS(scene, 1, kind, tech, patches).weights(paths).sum(axis=0)
    err = np.abs(total - 1.0)
    assert err[lanes & eligible].max() > 0.05
    np.testing.assert_allclose(total[lanes & ~eligible], 1.0, rtol=1e-5)


def _length3_split(scenes, alpha, lobe, kind):
    """Length-3 paths with their oracle weights, the recursion's states, and the split (x1, x2)
    as the kernel's connect() sees it: eye vertex z, cached light vertex y, P(z, y)."""
    scene = scenes(alpha)
    tech = technique(scene, alpha, lobe, kind)
    paths, eligible = make_paths(scene, 3, 7, tech)
    oracle, ok = oracle_weights(scene, paths, tech, 1, kind)
    rec = RecursiveMIS(scene, 1, kind)
    eye, light = rec.eye_states(paths), rec.light_states(paths)
    z = paths.si[1]
    y_si, dVCM_y, dVC_y = light[2]
    y = LightVertices.from_interaction(y_si, mi.Spectrum(1.0), mi.UInt32(1), dVCM_y, dVC_y,
                                       dr.norm(paths.ds.p - y_si.p))
    at_z, z_alpha = tech.eligible(z, z.bsdf(), mi.Bool(True))
    lobe_z = tech.make_lobe(z, z.to_world(z.wi), z_alpha)
    p = tech.prob_at(lobe_z, z, z.bsdf(), y_si.p, at_z)
    return scene, tech, paths, eligible, oracle, ok, rec, eye, z, y, y_si, at_z, lobe_z, p


def kernel_connections(scene, tech, kind, rec, eye, z, y, lobe_z, at_z, runs) -> dict:
    """``LVCBPTIntegrator.connect`` of the split (z, y) for each ``(name, debug_technique,
    roulette_p)`` of ``runs``: {name: per-lane value (float64, first channel)}."""
    out = {}
    for name, debug, roulette_p in runs:
        integ = mi.load_dict({"type": "bslc_bpt", "mis": kind, "debug_technique": debug})
        integ.technique = tech
        out[name] = np.asarray(integ.connect(
            scene, z, z.bsdf(), mi.Spectrum(1.0), eye[1][0], eye[1][1], mi.UInt32(1), y,
            z.wavelengths, rec.ctx, rec.ctx_light, mi.Bool(True), lobe_z, at_z, roulette_p),
            dtype=np.float64)[0]
    return out


@pytest.mark.parametrize("lobe,kind", [("bound", "balance"), ("true", "power")])
def test_kernel_connect_with_bslc(scenes, lobe, kind):
    """``LVCBPTIntegrator.connect`` (the kernel's own code) with ``bslc_lobe``: the uniform
    connection gets the oracle's (s, t) = (2, 2) weight (Patch 2), and with ``roulette_p = P``
    the accepted roulette sample gets ``contrib / (N P)`` times the oracle's BSLC weight, or
    ``contrib / (N P)`` alone with ``debug_technique = bslc`` (MIS off)."""
    alpha = 0.05
    scene, tech, paths, eligible, oracle, ok, rec, eye, z, y, y_si, at_z, lobe_z, p = \
        _length3_split(scenes, alpha, lobe, kind)
    out = kernel_connections(scene, tech, kind, rec, eye, z, y, lobe_z, at_z,
                             (("uniform", "", None), ("uniform_raw", "connection", None),
                              ("roulette", "", p), ("roulette_raw", "bslc", p)))
    lanes = paths.valid & ok & eligible & (out["uniform_raw"] > 0) & (out["roulette_raw"] > 0)
    assert lanes.sum() >= 100
    np.testing.assert_allclose(out["uniform"][lanes] / out["uniform_raw"][lanes],
                               oracle[2][lanes], rtol=5e-3, atol=1e-4)
    # the accepted roulette sample: contrib / (N P) times the BSLC weight [ALGORITHM.md 3.2, 6]
    # (contrib = the unweighted uniform connection)
    n_p = tech.n_light * np.asarray(p, dtype=np.float64)[lanes]
    contrib = out["uniform_raw"][lanes]
    np.testing.assert_allclose(out["roulette"][lanes], contrib / n_p * oracle[-1][lanes],
                               rtol=5e-3, atol=0)


@pytest.mark.parametrize("kind", ["balance", "power"])
def test_kernel_debug_bslc_is_unweighted(scenes, kind):
    """``debug_technique = bslc`` renders the roulette alone, unweighted (lvc_bpt docstring):
    an accepted sample is the single-technique estimate ``contrib / (N P)`` [ALGORITHM.md 3.2]."""
    alpha = 0.05
    scene, tech, paths, eligible, _, ok, rec, eye, z, y, y_si, at_z, lobe_z, p = \
        _length3_split(scenes, alpha, "bound", kind)
    out = kernel_connections(scene, tech, kind, rec, eye, z, y, lobe_z, at_z,
                             (("contrib", "connection", None), ("raw", "bslc", p)))
    lanes = paths.valid & ok & eligible & (out["contrib"] > 0)
    assert lanes.sum() >= 100
    n_p = tech.n_light * np.asarray(p, dtype=np.float64)[lanes]
    np.testing.assert_allclose(out["raw"][lanes], out["contrib"][lanes] / n_p, rtol=5e-3, atol=0)
