"""LVC-BPT with backward stochastic light culling at the first glossy eye vertex (``bslc_bpt``).

[Tokuyoshi & Harada 2018; ALGORITHM.md 3 to 7]

The eye pass of lvc_bpt.py records the eligible vertices (bslc.py); after it, this module runs the
roulette over the whole cache for each of them with the light-vertex BVH (light_bvh.py or the
native backend, native.py): the traversal yields the candidates ``xi < P_bound``, the exact
acceptance ``xi < P`` and the contribution follow in one Dr.Jit kernel, shared by both backends.
"""
from __future__ import annotations

import time as _time

import drjit as dr
import mitsuba as mi

from . import light_bvh as _bvh
from .bslc import LOBES, BSLCTechnique
from .lobe import EyeLobe
from .lvc_bpt import (STRATEGIES, LVCBPTIntegrator, one_sample_per_pixel_in_order,
                      sum_per_group)
from .rays import scene_bounds

BACKENDS = ("drjit", "native", "auto")

# The per-pass adaptation of c toward the target is limited to this factor per pass, so that one
# pass with few eligible vertices cannot swing it far.
_MAX_C_STEP = 8.0
# Pilot passes that set the automatic c (bslc_c = 0), with a seed of their own.
_PILOT_PASSES = 4
_PILOT_SEED = 0x70696C74


class BSLCBPTIntegrator(LVCBPTIntegrator):
    r"""
    .. _integrator-bslc_bpt:

    LVC-BPT with backward stochastic light culling (:monosp:`bslc_bpt`)
    --------------------------------------------------------------------

    All parameters of ``lvc_bpt``, and:

    .. pluginparameters::

     * - alpha_max
       - |float|
       - Largest GGX roughness of an eligible first glossy eye vertex (roughconductor or
         roughplastic with isotropic GGX). (Default: 0.2)
     * - bslc_c
       - |float|
       - The global variance constant ``c`` of the roulette [talk Eq. 1], in scene units
         squared. 0 = set it from ``bslc_connections``. A fixed ``c`` whose candidates would not
         fit ``memory_budget_mb`` stops the render with an error. (Default: 0)
     * - bslc_connections
       - |float|
       - Target expected number of accepted roulette connections per eligible vertex; ``c`` is
         set by 4 pilot passes (own seed, once per scene and image size) and adapted from pass
         to pass within a render (each pass uses a ``c`` fixed before it starts, so every pass
         is unbiased). (Default: 8)
     * - lobe
       - |string|
       - Lobe of the roulette: ``bound`` (the GGX bound, no BSDF evaluation), ``true`` (the
         BSDF's glossy ``f cos``, clamped to the bound) or ``sel`` (the squared ellipsoidal
         lobe; Dr.Jit backend only). (Default: ``bound``)
     * - culling
       - |bool|
       - Cull BVH nodes; ``false`` visits every node with the same random numbers (tests).
         (Default: true)
     * - culling_backend
       - |string|
       - ``drjit``, ``native`` (C++ extension, LLVM variants only) or ``auto``. (Default: ``auto``)
     * - leaf_size
       - |int|
       - Light vertices per BVH leaf. (Default: 4)

    With no eligible BSDF in the scene no BVH is built and a pass costs what an ``lvc_bpt`` pass
    costs. ``last_stats`` adds ``eligible_vertices``, ``candidates``, ``accepted``,
    ``bslc_c`` and ``culling_s``.
    """

    name = "bslc_bpt"

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        self.alpha_max = float(props.get("alpha_max", 0.2))
        if not 0.0 < self.alpha_max <= 1.0:
            raise ValueError(f"bslc_bpt: parameter 'alpha_max' must be in (0, 1], got {self.alpha_max}")
        self.bslc_c = float(props.get("bslc_c", 0.0))
        if not (self.bslc_c >= 0.0 and dr.isfinite(self.bslc_c)):
            raise ValueError(f"bslc_bpt: parameter 'bslc_c' must be >= 0 (0 = automatic), got {self.bslc_c}")
        self.bslc_connections = float(props.get("bslc_connections", 8.0))
        if not (self.bslc_connections > 0.0 and dr.isfinite(self.bslc_connections)):
            raise ValueError("bslc_bpt: parameter 'bslc_connections' must be > 0, got "
                             f"{self.bslc_connections}")
        lobe_kind = props.get("lobe", "bound")
        # Typed parsers (CLI --param, compare's method specs) read the value "true" as a bool.
        self.lobe_kind = "true" if lobe_kind is True else str(lobe_kind)
        if self.lobe_kind not in LOBES:
            raise ValueError(f"bslc_bpt: parameter 'lobe' must be one of {LOBES}, got {self.lobe_kind!r}")
        self.culling = bool(props.get("culling", True))
        self.backend = str(props.get("culling_backend", "auto"))
        if self.backend not in BACKENDS:
            raise ValueError(f"bslc_bpt: parameter 'culling_backend' must be one of {BACKENDS}, "
                             f"got {self.backend!r}")
        if self.backend == "native" and self.lobe_kind == "sel":
            raise ValueError("bslc_bpt: lobe 'sel' runs on culling_backend 'drjit' (or 'auto') only")
        if self.backend == "native" and not mi.variant().startswith("llvm"):
            raise ValueError("bslc_bpt: culling_backend 'native' runs on the CPU (llvm_* variants); "
                             "use 'drjit' or 'auto' on CUDA")
        self.leaf_size = props.get("leaf_size", 4)
        if isinstance(self.leaf_size, bool) or not isinstance(self.leaf_size, int) or self.leaf_size < 1:
            raise ValueError(f"bslc_bpt: parameter 'leaf_size' must be an integer >= 1, got {self.leaf_size!r}")
        self._c_adapted = None
        self._c_key = None
        self._c_pilot = None

    def strategies(self) -> tuple:
        return STRATEGIES + ("bslc",)

    def params(self) -> dict:
        p = super().params()
        p.update(alpha_max=self.alpha_max, bslc_c=self.bslc_c,
                 bslc_connections=self.bslc_connections, lobe=self.lobe_kind,
                 culling=self.culling, culling_backend=self.backend, leaf_size=self.leaf_size)
        return p

    def resolved_backend(self) -> str:
        """``auto`` picks Dr.Jit: it was faster or equal in the native-backend benchmark
        (README, benchmarks/bench_native.py), and it is the only one on CUDA."""
        return "drjit" if self.backend == "auto" else self.backend

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        sensor_obj = scene.sensors()[sensor] if isinstance(sensor, int) else sensor
        width, height = sensor_obj.film().crop_size()
        n_light = self.wanted_light_paths(width * height)
        technique = BSLCTechnique(scene, self.alpha_max, self.lobe_kind, 1.0, n_light, self.h)
        # Skip what the scene does not need: without an eligible BSDF this is lvc_bpt.
        self.technique = technique if technique.any_eligible else None
        if self.technique is not None:
            self._c_adapted = self.bslc_c if self.bslc_c > 0 else self.pilot_c(scene, sensor, n_light)
            self.technique.set_c(self._c_adapted)
        try:
            return super().render(scene, sensor, seed, spp, develop, evaluate)
        finally:
            self.technique = None

    def pilot_c(self, scene: mi.Scene, sensor, n_light: int) -> float:
        """The automatic ``c`` a render starts from: adapted toward ``bslc_connections`` over
        a few pilot passes with a fixed seed of their own, once per scene and image size.

        The pilot's random numbers are independent of the render's, so the render stays
        unbiased; being a function of the scene and settings only, it also keeps renders with
        the same seed identical (progressive rendering calls ``render`` once per pass)."""
        key = (id(scene), n_light)
        if self._c_key != key:
            self._c_adapted = self.initial_c(scene, n_light)
            self.technique.set_c(self._c_adapted)
            sampler = (scene.sensors()[sensor] if isinstance(sensor, int) else sensor).sampler()
            count = sampler.sample_count()  # render(spp=...) sets it, as Mitsuba's integrators
            LVCBPTIntegrator.render(self, scene, sensor, seed=_PILOT_SEED, spp=_PILOT_PASSES)
            sampler.set_sample_count(count)
            self._c_key, self._c_pilot = key, self._c_adapted
        return self._c_pilot

    def initial_c(self, scene: mi.Scene, n_light: int) -> float:
        """A first ``c`` from the scene scale: with ``|C|`` vertices spread over an area ``A``, a
        lobe integrating to ~1 gathers about ``c |C| / A`` connections [ALGORITHM.md 5]; the
        cache size is guessed as 2 vertices per light path. Later passes adapt ``c``."""
        lo, hi = scene_bounds(scene)
        extent = hi - lo
        area = 2.0 * float(extent[0] * extent[1] + extent[1] * extent[2] + extent[0] * extent[2])
        return self.bslc_connections * max(area, 1e-30) / (2.0 * n_light)

    def roulette_connections(self, scene, cache, size, eye_records, eye_alpha, eye_ok, pos,
                             wavelengths, time, pass_seed, block, stats) -> None:
        """The BSLC pass: roulette over the cache for every recorded eligible vertex."""
        tech = self.technique
        for key in ("eligible_vertices", "candidates", "accepted"):
            stats.setdefault(key, 0)
        stats.setdefault("culling_s", 0.0)
        lanes = dr.compress(eye_ok)
        m = dr.width(lanes)
        stats["eligible_vertices"] += m
        stats["bslc_c"] = self._c_adapted
        if m == 0 or size == 0:
            return
        t0 = _time.perf_counter()
        z_rec = dr.gather(type(eye_records), eye_records, lanes)
        alpha = dr.gather(mi.Float, eye_alpha, lanes)
        z = z_rec.interaction(wavelengths, time)
        lobes = tech.make_lobe(z, z.to_world(z.wi), alpha)
        # Evaluated together: the traversal and the gathers by candidate below read them, and
        # a gather from an unevaluated array evaluates it alone (about 45 small kernels).
        dr.eval(z_rec, lobes)
        positions = cache.vertices.positions(size)
        c = dr.zeros(mi.Float, size) + tech.c  # opaque: a new c must not recompile
        cand = self.find_candidates(positions, c, lobes, pass_seed)
        dr.eval(cand.eye, cand.light, cand.xi)
        stats["culling_s"] += _time.perf_counter() - t0
        n_cand = dr.width(cand.eye)
        stats["candidates"] += n_cand
        if n_cand == 0:
            self.adapt_c(0, m)
            return
        # Exact acceptance and contribution, one kernel for both backends.
        zc = dr.gather(type(z_rec), z_rec, cand.eye)
        z_si = zc.interaction(wavelengths, time)
        lobe_c = dr.gather(EyeLobe, lobes, cand.eye)
        y = cache.vertices.gather(cand.light)
        bsdf_z = z_si.bsdf()
        p = tech.prob_at(lobe_c, z_si, bsdf_z, y.p, True)
        accept = cand.xi < p
        ctx = mi.BSDFContext(mi.TransportMode.Radiance)
        ctx_light = mi.BSDFContext(mi.TransportMode.Importance)
        value = self.connect(scene, z_si, bsdf_z, zc.beta, zc.dVCM, zc.dVC, zc.path_length, y,
                             wavelengths, ctx, ctx_light, accept, bslc_lobe=lobe_c,
                             bslc_at_z=mi.Bool(True), roulette_p=p)
        value = self.discard_nonfinite(value, accept)
        if self.keep_st_images:
            self.put_st_pairs(lambda s, t: s >= 2 and t >= 2, value, y.path_length + 1,
                              zc.path_length + 1,
                              dr.gather(mi.Point2f, pos, dr.gather(mi.UInt32, lanes, cand.eye)),
                              wavelengths)
        # Counted on the device, read after the value's kernel (which computes both) has run.
        accepted = dr.zeros(mi.UInt32, 1)
        dr.scatter_reduce(dr.ReduceOp.Add, accepted, mi.UInt32(1), mi.UInt32(0), accept)
        # Candidates are sorted by eye vertex: one fixed-order sum and one add per vertex.
        per_eye, _ = sum_per_group(value, cand.eye, m)
        pixel_pos = dr.gather(mi.Point2f, pos, lanes)
        with one_sample_per_pixel_in_order([block], pixel_pos, per_eye):
            block.put(pos=pixel_pos, wavelengths=wavelengths, value=per_eye, weight=0.0,
                      alpha=0.0)
        n_acc = int(accepted[0])
        stats["accepted"] += n_acc
        self.adapt_c(n_acc, m)

    def find_candidates(self, positions, c, lobes, pass_seed):
        """Candidates ``xi < P_bound`` (``true`` lobe: also inside the slab) from the backend."""
        kind = self.lobe_kind
        if self.resolved_backend() == "native":
            from . import native
            bvh = native.build_light_bvh(positions, c, leaf_size=self.leaf_size)
            cand = native.find_candidates(bvh, lobes, positions, c, pass_seed,
                                          culling=self.culling)
            if kind == "true":  # the native traversal tests the bound; apply the slab here
                from .lobe import candidate_mask
                keep = candidate_mask(dr.gather(EyeLobe, lobes, cand.eye),
                                      dr.gather(mi.Point3f, positions, cand.light),
                                      dr.gather(mi.Float, c, cand.light), cand.xi, "true")
                idx = dr.compress(keep)
                cand = _bvh.Candidates(dr.gather(mi.UInt32, cand.eye, idx),
                                       dr.gather(mi.UInt32, cand.light, idx),
                                       dr.gather(mi.Float, cand.xi, idx))
            return cand
        bvh = _bvh.build_light_bvh(positions, c, leaf_size=self.leaf_size)
        # Candidate buffers: 12 bytes per entry, within the memory budget.
        budget = min(int(self.memory_budget_mb * 2**20 / 12), 2**31)
        try:
            return _bvh.find_candidates(bvh, lobes, positions, c, pass_seed,
                                        culling=self.culling, kind=kind, max_candidates=budget)
        except _bvh.CandidateBudgetError as err:
            raise ValueError(
                f"{self.name}: with c = {self._c_adapted:g} the eye lobes gather more candidate "
                f"connections than memory_budget_mb = {self.memory_budget_mb:g} holds ({err}); "
                f"lower 'bslc_c' (or set it to 0, automatic) or raise 'memory_budget_mb'") from None

    def adapt_c(self, accepted: int, eligible: int) -> None:
        """Moves ``c`` toward ``bslc_connections`` accepted connections per eligible vertex for the
        next pass (only when ``bslc_c`` is automatic)."""
        if self.bslc_c > 0 or eligible == 0:
            return
        measured = accepted / eligible
        step = self.bslc_connections / measured if measured > 0 else _MAX_C_STEP
        step = min(max(step, 1.0 / _MAX_C_STEP), _MAX_C_STEP)
        self._c_adapted *= step
        self.technique.set_c(self._c_adapted)
