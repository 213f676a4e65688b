"""Light-vertex-cache bidirectional path tracing (LVC-BPT) for Mitsuba 3.

[Davidovic et al. 2014, "Progressive Light Transport Simulation on the GPU"; ALGORITHM.md 1, 2]

One pass, each stage one vectorized kernel:

1. light pass: ``N = round(width * height * light_paths)`` light subpaths; every vertex whose BSDF
   is not purely delta goes into the light vertex cache (vertex_cache.py) with its MIS sums (mis.py);
2. light tracing (``t = 1``): every cached vertex is connected to the camera and splatted into a
   separate image block;
3. eye pass: one eye subpath per pixel; at each non-delta vertex emitter hits (``s = 0``),
   next-event estimation (``s = 1``) and ``n_c`` connections to vertices drawn uniformly from the
   whole cache, ``E[n_c] = |C| / N`` by stochastic rounding, so the connection technique keeps the
   standard BPT weight (ALGORITHM.md 1). With a finite ``max_depth`` the draws are restricted to
   the cached vertices ``C_d`` whose path still fits the depth limit from eye depth ``d``, with
   ``E[n_c] = |C_d| / N``: the same estimator (every vertex of ``C_d`` is still connected
   ``1 / N`` times in expectation, the others contribute 0), without the connections that could
   only be discarded (``connectable_counts``).

``spp`` passes are rendered; the eye block averages them by its weights, the splat block is
divided by the number of passes. The light, light-tracing and eye kernels (``KERNELS``) take
every per-pass value as an explicit input so that they run under ``dr.freeze``: traced and
recorded once per scene, then replayed (``render``, ``_frozen_method``).

Every path of a pass shares one set of wavelengths (in spectral variants), so that eye and light
subpaths of different pixels can be connected; different passes draw different wavelengths.
"""
from __future__ import annotations

import contextlib
import gc
import math
import threading
import time as _time
import weakref

import drjit as dr
import mitsuba as mi
import numpy as np

from . import mis as _mis
from . import rng as _rng
from .bsdf_calls import eval_pdf_both_ways, sample_with_reverse_pdf, with_wi
from .emitters import AREA, EmitterTable, light_point_interaction
from .film_edges import eye_sample_region, splat_coverage
from .film_storage import combined_raw, store_raw
from .lobe import EyeLobe
from .rays import (camera_sees, emission_origin, near_clip_point, offset_floor,
                   past_hidden_emitters, scene_bounds, spawn_ray, spawn_ray_to)
from .search import group_starts
from .support import (check_scene, has_spectral_response, non_reciprocal_warnings,
                      sampler_warnings, vertex_layout)
from .thin_lens import kernel_camera
from .vertex_cache import (LightVertices, LightVerticesWithDerivatives, VertexCache,
                           bytes_per_vertex, round_down_coarse, round_up_coarse)

# Strategies with their own debug image (``strategy_images = true``), pbrt-style.
STRATEGIES = ("emitter_hit", "nee", "connection", "light_tracing")

# Longest max_depth of st_images (their pairs: max_depth (max_depth + 3) / 2 - 1 images).
_MAX_ST_DEPTH = 12


def st_pairs(max_depth: int) -> list:
    """The ``(s, t)`` pairs of light and eye subpath vertices that paths of 1 to
    ``max_depth`` segments (``s + t - 1``) have: ``t = 1`` light tracing (``s >= 2``, the cache
    holds no vertex on a light), ``t >= 2`` eye strategies."""
    return [(s, k + 1 - s) for k in range(1, max_depth + 1) for s in range(0, k + 1)
            if not (k + 1 - s == 1 and s < 2)]


def eye_st_slot(s, t):
    """Slot of an eye strategy ``(s, t)`` (``t >= 2``) in the eye kernel's per-pair sums:
    ``k (k - 1) / 2 + s`` for its path of ``k = s + t - 1`` segments."""
    k = s + t - 1
    return k * (k - 1) // 2 + s


# A light subpath stores at most this many vertices per path before the cache grows (the cache is
# re-traced with the measured size on overflow, so this only sets the first guess).
_CACHE_GUESS_PER_PATH = 4


def _read_int(props: mi.Properties, key: str, default: int, lo: int) -> int:
    value = props.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"lvc_bpt: parameter '{key}' must be an integer, got {value!r}")
    if value < lo and not (key == "max_depth" and value == -1):
        allowed = ">= 1 or -1 (unlimited)" if key == "max_depth" else f">= {lo}"
        raise ValueError(f"lvc_bpt: parameter '{key}' must be {allowed}, got {value}")
    return value


def _read_positive(props: mi.Properties, key: str, default):
    """A number > 0 (an integer stays an integer)."""
    value = props.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 \
            or not math.isfinite(value):
        raise ValueError(f"lvc_bpt: parameter '{key}' must be a number > 0, got {value!r}")
    return value


def geometric_ratio(si: mi.SurfaceInteraction3f, wo_world: mi.Vector3f) -> mi.Float:
    """``|n_g.wo| / |n_g.wi|`` of importance transport from ``si.wi`` toward ``wo_world``, 0 for
    light leaks: where ``wi`` or ``wo`` lies on different sides of the geometric and the (stored)
    shading surface."""
    wi_world = si.to_world(si.wi)
    wo_local = si.to_local(wo_world)
    ng_wi = dr.dot(si.n, wi_world)
    ng_wo = dr.dot(si.n, wo_world)
    consistent = (ng_wi * si.wi.z > 0) & (ng_wo * wo_local.z > 0)
    return dr.select(consistent & (ng_wi != 0), dr.abs(ng_wo / ng_wi), 0.0)


def adjoint_eval(bsdf: mi.BSDFPtr, si: mi.SurfaceInteraction3f, wo_local: mi.Vector3f,
                 wo_world: mi.Vector3f, active: mi.Bool, ctx_forward: mi.BSDFContext = None):
    """Importance transport's ``f cos`` at ``si`` from ``si.wi`` toward ``wo``, and the density of
    sampling ``si.wi`` from ``wo`` (the reverse density; MITSUBA_NOTES); with ``ctx_forward``
    also the density of sampling ``wo`` from ``si.wi`` in that context, from the same dispatch
    (bsdf_calls.py).

    The adjoint BSDF with shading normals [Veach 1997, 5.3]: ``f(wo -> wi) |n_s.wi| |n_g.wo| /
    |n_g.wi|``, i.e. the radiance-mode BSDF of the reversed pair (what an eye subpath sees, with
    its shading cosine) times ``geometric_ratio``. It needs no shading normal of its own, so it
    is exact also where Mitsuba perturbs the frame inside the BSDF (``bumpmap``, ``normalmap``):
    an importance-mode value corrected with ``si.sh_frame`` was +7% off on a bump-mapped box."""
    si_rev = with_wi(si, wo_local)
    radiance = mi.BSDFContext(mi.TransportMode.Radiance)
    if ctx_forward is None:
        value, *pdfs = bsdf.eval_pdf(radiance, si_rev, si.wi, active)
    else:
        value, *pdfs = eval_pdf_both_ways(bsdf, radiance, si_rev, si.wi, active,
                                          ctx_reverse=ctx_forward)
    return (value * geometric_ratio(si, wo_world), *pdfs)


def delta_adjoint_factor(si: mi.SurfaceInteraction3f, bs: mi.BSDFSample3f,
                         wo_world: mi.Vector3f) -> mi.Float:
    """The factor that turns a delta lobe's importance-mode sample weight into the adjoint's
    [Veach 1997, 5.3]: ``|n_s.wi| |n_g.wo| / (|n_s.wo| |n_g.wi|)`` with the lobe's own normal
    ``n_s``, which a bump or normal map perturbs. A mirror reflection or a pass-through
    (``eta = 1``) has ``|n_s.wi| = |n_s.wo|``; a refraction's normal is the generalized half
    vector ``wi + eta wo`` [Walter et al. 2007, eq. 16]."""
    refracted = mi.has_flag(bs.sampled_type, mi.BSDFFlags.DeltaTransmission) & (bs.eta != 1.0)
    h = si.wi + bs.eta * bs.wo
    cos_ratio = dr.select(refracted, dr.abs(dr.dot(h, si.wi)) / dr.abs(dr.dot(h, bs.wo)), 1.0)
    return dr.select(dr.isfinite(cos_ratio), cos_ratio, 0.0) * geometric_ratio(si, wo_world)


@contextlib.contextmanager
def in_lane_order(blocks: list, *inputs):
    """Puts into ``blocks`` inside the ``with`` block run on one thread of Dr.Jit's LLVM pool,
    so their atomic adds happen in lane order: adds of two threads into one pixel would make
    the image's last bits depend on thread scheduling (README, "Deterministic"). ``inputs`` are
    evaluated first, on all threads, the blocks at the end. No-op on the GPU, whose callers sort
    instead (``splat_in_order``)."""
    dr.eval(*inputs)
    if dr.backend_v(inputs[0]) != dr.JitBackend.LLVM:
        yield
        return
    # The thread count is the process's: renders on several Python threads take turns here,
    # or one could save another's count of 1 and restore it.
    with _ONE_THREAD:
        dr.sync_thread()
        threads = dr.thread_count()
        dr.set_thread_count(1)
        try:
            yield
            dr.eval(*[block.tensor() for block in blocks])
            dr.sync_thread()
        finally:
            dr.set_thread_count(threads)


_ONE_THREAD = threading.RLock()  # (re-entrant: in_lane_order may nest)


def one_sample_per_pixel_in_order(blocks: list, *inputs):
    """``in_lane_order`` for puts of one sample per pixel, where the blocks' filter adds a
    sample into several pixels (any but a box), and nothing to do for a box filter."""
    rfilter = blocks[0].rfilter()  # None: Mitsuba's own short cut for a box
    if rfilter is None or rfilter.class_name() == "BoxFilter":
        return contextlib.nullcontext()
    return in_lane_order(blocks, *inputs)


@dr.syntax
def sum_per_group(value, group: mi.UInt32, n_groups: int):
    """Sums of the values of each group, added in their order, for values sorted by ``group``
    (``0 <= group < n_groups``); returns (sums, counts). A fixed order keeps images bit-identical
    for a seed where atomic adds of many lanes into one pixel would depend on thread scheduling.
    """
    dr.eval(value)
    starts = group_starts(group, n_groups)
    g = dr.arange(mi.UInt32, n_groups)
    k, end = dr.gather(mi.UInt32, starts, g), dr.gather(mi.UInt32, starts, g + 1)
    count = end - k
    total = dr.zeros(type(value), n_groups)
    while dr.hint(k < end, label="sum per group"):
        total += dr.gather(type(value), value, k, k < end)
        k += 1
    return total, count


def position_in_pixel(pixel: mi.Vector2i, u: mi.Point2f) -> mi.Point2f:
    """The film position ``pixel + u`` of a pixel sample, ``u`` in [0, 1)^2, kept inside the
    pixel: in float32 ``pixel + u`` rounds up to ``pixel + 1`` where ``u`` is within half an ulp of
    1 (u > 1 - 2e-6 at x = 60), and a box filter then puts the sample into the next pixel, which
    gets two samples in one pass, added by two atomics in either order: same-seed images
    differed in the last bit (measured, about one render in three at 64x64)."""
    lower = mi.Vector2f(pixel)
    upper = lower + 1.0
    # The largest float below pixel + 1: one less in the bit pattern where it is positive, one
    # more where negative (a sample border starts left of the image), -0's neighbour at 0.
    bits = dr.reinterpret_array(mi.Vector2u, upper)
    below = dr.select(upper > 0, bits - 1, dr.select(upper == 0, mi.Vector2u(0x80000001), bits + 1))
    last = dr.reinterpret_array(mi.Vector2f, below)
    return mi.Point2f(dr.minimum(lower + u, last))


def _stale_splats(args, result) -> bool:
    """Whether ``camera_splats`` returned arrays of another width than its ``lanes``."""
    lanes, (uv, value, active) = args[4], result
    return {dr.width(c) for x in (uv, value) for c in x} | {dr.width(active)} != {dr.width(lanes)}


def _stale_eye_samples(args, result) -> bool:
    """Whether ``eye_subpaths`` returned samples for another number of pixels than its view's."""
    view, L_hit = args[5], result[3]
    return dr.width(L_hit) != view[0] * view[1]


#: The kernels that run under ``dr.freeze`` (``LVCBPTIntegrator.render``), each with the test
#: of a replay whose outputs came back at a stale width (``_frozen_method``) where it has one.
KERNELS = {"light_subpaths": None, "camera_splats": _stale_splats,
           "eye_subpaths": _stale_eye_samples}


def _frozen_method(owner, name: str, stale=None):
    """``owner.<name>`` under ``dr.freeze``, with ``owner._kernel_state`` as its state; traced
    every call instead where Dr.Jit cannot record it or where ``stale(args, result)`` finds a
    replay's outputs at a width its inputs do not give (Dr.Jit keeps an output it folded into a
    constant at its recording's width: single-technique renders failed in their third pass),
    which gives the same images.

    The frozen function holds ``owner`` weakly: through a bound method it would hold it in a
    reference cycle, alive with its recordings until a garbage collection (and with them the
    objects Dr.Jit registers, which slowed other renderers' calls down in the benchmark).
    Python's cyclic garbage collector is paused during a call: collecting an unrelated object
    (an old scene) while Dr.Jit records can free memory through a host callback, which a
    recording cannot hold (Dr.Jit 1.5 aborts the process)."""
    ref = weakref.ref(owner)

    def kernel(*args):
        return getattr(ref(), name)(*args)

    frozen = dr.freeze(kernel, state_fn=lambda *args: ref()._kernel_state(*args))

    def traced_from_now(args, why: str):
        call.traced = True
        mi.Log(mi.LogLevel.Warn, f"{ref().name}: {why} the '{name}' kernel of this scene; it "
               "is traced every pass instead (same images, slower passes)")
        return kernel(*args)

    def call(*args):
        if call.traced:
            return kernel(*args)
        enabled = gc.isenabled()
        gc.disable()
        try:
            result = frozen(*args)
        except RuntimeError as error:
            # Dr.Jit 1.5 cannot record some scenes (a textured area light: "virtual function
            # call involving variable ... no such object instance was found").
            chain, cause = [], error
            while cause is not None:
                chain.append(str(cause))
                cause = cause.__cause__
            if not any("recording a frozen function" in message for message in chain):
                raise
            return traced_from_now(args, "Dr.Jit could not record")
        finally:
            if enabled:
                gc.enable()
        if stale is not None and stale(args, result):
            return traced_from_now(args, "a replay returned outputs of a stale width from")
        return result
    call.frozen = frozen  # n_recordings etc.
    call.traced = False
    return call


#: Lanes whose cache connections read consecutive vertices (``cache_pick``): a CPU packet.
PICK_RUN_BITS = 4
PICK_RUN = 1 << PICK_RUN_BITS


def splat_launch_width(size: int) -> int:
    """Lanes of the light-tracing kernel for a cache of ``size`` vertices: the size rounded up
    as the cache's order is (``round_up_coarse``), so that its inputs' widths, which Dr.Jit's
    recordings depend on, change only between coarse classes."""
    return round_up_coarse(size)


class EyePassInputs:
    """The values of a pass that the eye kernel reads, as JIT arrays (a Dr.Jit PyTree), so that
    its frozen form (``dr.freeze``) takes them as inputs: a Python number would be part of the
    recording's key and record it again every pass."""

    DRJIT_STRUCT = {"seed": mi.UInt32, "wav_sample": mi.Float, "connectable": mi.UInt32,
                    "mean_connections": mi.Float, "light_per_eye": mi.Float}

    def __init__(self, seed=None, wav_sample=None, connectable=None, mean_connections=None,
                 light_per_eye=None):
        """``connectable[i]``: cached vertices whose light subpath has at most ``i + 1`` segments
        (of ``LVCBPTIntegrator.connectable_counts``); ``mean_connections[i]``: the same over the
        number of light subpaths, ``E[n_c]``."""
        self.seed, self.wav_sample, self.connectable = seed, wav_sample, connectable
        self.mean_connections, self.light_per_eye = mean_connections, light_per_eye


class LVCBPTIntegrator(mi.SamplingIntegrator):
    r"""
    .. _integrator-lvc_bpt:

    Light-vertex-cache bidirectional path tracer (:monosp:`lvc_bpt`)
    -----------------------------------------------------------------

    .. pluginparameters::

     * - max_depth
       - |int|
       - Longest path, in segments, that is rendered (-1 = unlimited, then Russian roulette ends
         paths). 1 shows emitters only, 2 direct light, as in Mitsuba's ``path``. (Default: -1)
     * - rr_depth
       - |int|
       - Path length, in segments, from which Russian roulette is used on both subpaths (on the
         throughput; on light subpaths relative to the emitted power). (Default: 5)
     * - hide_emitters
       - |bool|
       - Hide directly visible emitters: camera rays pass through them and see what lies
         behind, as in Mitsuba's ``path`` and ``volpath``. (Default: false)
     * - light_paths
       - |float|
       - Light subpaths per pixel and pass, any number > 0: a pass traces
         ``round(width * height * light_paths)`` of them (at least one). Fewer than one per
         pixel makes a pass cheaper (the connections per eye vertex stay ``|C| / N``).
         (Default: 1)
     * - memory_budget_mb
       - |float|
       - Memory the light vertex cache may take; passes trace fewer light subpaths than
         ``light_paths`` per pixel where needed (the image stays unbiased). (Default: 4096)
     * - mis
       - |string|
       - ``balance`` or ``power`` heuristic. (Default: ``balance``)
     * - strategy_images
       - |bool|
       - Keep one image per strategy (``emitter_hit``, ``nee``, ``connection``,
         ``light_tracing``) of the last render in ``integrator.strategy_images``; they add up to
         the returned image. (Default: false)

     * - st_images
       - |bool|
       - Keep one image per pair ``(s, t)`` of light and eye subpath vertices (pbrt's strategy
         images: ``s = 0`` emitter hits, ``s = 1`` NEE, ``t = 1`` light tracing, the rest
         cache connections) of the last render in ``integrator.st_images``, keyed
         ``"s{s}_t{t}"``; they add up to the returned image (alpha is in ``s0_t2``). Needs
         ``max_depth`` from 1 to 12 (an image per pair: ``max_depth (max_depth + 3) / 2 - 1``
         of them). (Default: false)
     * - debug_technique
       - |string|
       - Validation aid: render with this one strategy alone, unweighted (MIS off). Each of
         ``emitter_hit`` (a path tracer without NEE), ``nee`` (plus directly visible emitters)
         and ``light_tracing`` is unbiased by itself for paths it can sample. (Default: empty)

    ``spp`` is the number of passes; each pass traces one eye subpath per pixel. After a render,
    ``integrator.last_stats`` holds counts and timings of it (cache size, bytes per cached
    vertex, light paths, passes, non-finite samples discarded).
    """

    name = "lvc_bpt"

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        from . import require_jit_variant
        require_jit_variant()
        self.max_depth = _read_int(props, "max_depth", -1, 1)
        self.rr_depth = _read_int(props, "rr_depth", 5, 1)
        self.light_paths = _read_positive(props, "light_paths", 1)
        self.memory_budget_mb = float(_read_positive(props, "memory_budget_mb", 4096.0))
        self.hide_emitters = bool(props.get("hide_emitters", False))
        self.mis_kind = str(props.get("mis", "balance"))
        if self.mis_kind not in _mis.HEURISTICS:
            raise ValueError(f"{self.name}: parameter 'mis' must be one of {_mis.HEURISTICS}, "
                             f"got {self.mis_kind!r}")
        self.keep_strategy_images = bool(props.get("strategy_images", False))
        self.strategy_images = {}
        self.keep_st_images = bool(props.get("st_images", False))
        if self.keep_st_images and not 1 <= self.max_depth <= _MAX_ST_DEPTH:
            raise ValueError(f"{self.name}: parameter 'st_images' needs a max_depth from 1 to "
                             f"{_MAX_ST_DEPTH} (one image per (s, t) pair), got {self.max_depth}")
        self.st_images = {}
        self.debug_technique = str(props.get("debug_technique", ""))
        if self.debug_technique not in ("",) + self.strategies():
            raise ValueError(f"{self.name}: parameter 'debug_technique' must be empty or one of "
                             f"{self.strategies()}, got {self.debug_technique!r}")
        self.last_stats = {}
        self._cache_guess = _CACHE_GUESS_PER_PATH
        self._budget_light_paths = None  # light paths of the last pass the budget limited
        self.technique = None  # the BSLC technique of the current render (bslc_bpt.py)
        self._ray_floor = 1.0  # ray offsets as Mitsuba's until a render sees its scene (rays.py)
        self._frozen = {}  # kernel name -> its dr.freeze form (render) ...
        self._frozen_for = None  # ... for this (scene id, sensor, emitter table)
        self._st_blocks = {}  # st_images: (s, t) -> its image block (render)
        self._layout = LightVertices  # the cache's record type for the scene (vertex_layout)

    # --- description -------------------------------------------------------------------------
    def params(self) -> dict:
        """Every parameter (``str(integrator)``, the EXR header's ``integrator_params``)."""
        return {"max_depth": self.max_depth, "rr_depth": self.rr_depth,
                "hide_emitters": self.hide_emitters, "light_paths": self.light_paths,
                "memory_budget_mb": self.memory_budget_mb,
                "mis": self.mis_kind, "strategy_images": self.keep_strategy_images,
                "st_images": self.keep_st_images, "debug_technique": self.debug_technique}

    def to_string(self) -> str:
        inner = ", ".join(f"{k}={v}" for k, v in self.params().items())
        return f"{type(self).__name__}[{inner}]"

    def __repr__(self) -> str:
        return self.to_string()

    def strategies(self) -> tuple:
        """Names of the strategies with their own debug image."""
        return STRATEGIES

    def h(self, x):
        """The heuristic (one place, mis.py)."""
        return _mis.heuristic(x, self.mis_kind)

    def weight(self, technique: str, w_light, w_camera, extra=0.0):
        """MIS weight of a technique; with ``debug_technique`` set, 1 for that technique alone
        and 0 for the others (unweighted single-technique estimates, for validation)."""
        if self.debug_technique:
            return 1.0 if technique == self.debug_technique else 0.0
        return _mis.weight_from_sums(w_light, w_camera, extra)

    @property
    def _depth_limit(self) -> int:
        # Segments; "unlimited" still needs a loop bound for the kernels' iteration hint.
        return self.max_depth if self.max_depth > 0 else 2**30

    @property
    def _length_classes(self) -> int:
        """Classes of cached vertices by light path length that the eye pass tells apart: one per
        length ``1 .. max_depth - 1`` (an eye vertex at depth ``d`` connects to lengths up to
        ``max_depth - 1 - d``), one for unlimited depth."""
        return max(self.max_depth - 1, 1) if self.max_depth > 0 else 1

    def _order_key_type(self, n_light: int):
        """Type of the cache's order keys ``class * n_light + path``: 32 bits where they fit."""
        return mi.UInt64 if self._length_classes * n_light >= 2**32 else mi.UInt32

    def sample(self, scene, sampler, ray, medium=None, active=True):
        """Not available: light subpaths and their cache are shared by all pixels of a pass, so
        this integrator renders whole images (``render``), not one ray at a time."""
        raise NotImplementedError(
            f"{self.name} renders whole images (its light vertex cache is shared by all "
            "pixels), so it cannot be nested in another integrator such as 'aov' or 'moment'; "
            "render it on its own (strategy_images=true keeps an image per strategy)")

    # --- render ------------------------------------------------------------------------------
    def render(self, scene: mi.Scene, sensor=0, seed: int = 0, spp: int = 0, develop: bool = True,
               evaluate: bool = True):
        if isinstance(sensor, int):
            sensor = scene.sensors()[sensor]
        film = sensor.film()
        if spp == 0:
            spp = sensor.sampler().sample_count()
        else:  # as Mitsuba's integrators: a later spp=0 render uses this count
            sensor.sampler().set_sample_count(spp)
        width, height = film.crop_size()
        n_pixels = width * height
        bounds = scene_bounds(scene)  # once per call: the ray offsets and the emitter table
        table = EmitterTable(scene, bounds)
        self._ray_floor = offset_floor(scene, bounds)
        if (self._frozen_for is None or self._frozen_for[0] != id(scene)
                or self._frozen_for[1] is not sensor):
            check_scene(scene, sensor, self.name)  # once per scene and sensor, as the recording
            self._layout = vertex_layout(scene)
            for message in (non_reciprocal_warnings(scene, self.name)
                            + sampler_warnings(sensor, self.name)):
                mi.Log(mi.LogLevel.Warn, message)
            # Frozen (dr.freeze): later passes replay the kernels' recorded launches instead of
            # tracing them again in Python. One pair of frozen functions per scene and sensor;
            # Dr.Jit records again where an input's layout or a Python value changes. The
            # emitter table is not a PyTree: its arrays are the kernels' state (_kernel_state),
            # and the table object stays the same (its identity is part of the key). The scene
            # is known by its id, not held: a scene holds its own integrator, and the cycle
            # through C++ would never be collected; the sensor, held, keeps a new scene at the
            # old one's address from matching.
            self._frozen = {name: _frozen_method(self, name, stale)
                            for name, stale in KERNELS.items()}
            if has_spectral_response(sensor):
                # Dr.Jit 1.5 replays such a sensor's kernels with a wrong input layout (and
                # corrupts it): trace them every pass (same images).
                for kernel in self._frozen.values():
                    kernel.traced = True
            self._frozen_for = (id(scene), sensor, table)
        else:
            vars(self._frozen_for[2]).update(vars(table))  # fresh values, same object
        if self._frozen_for is not None:
            table = self._frozen_for[2]
        # What the kernels sample the camera through (a thin lens rebuilt so that Dr.Jit can
        # record them, thin_lens.py), from the sensor's parameters at this call.
        self._camera = kernel_camera(sensor)
        film.prepare([])
        eye_strategies = [s for s in self.strategies() if s != "light_tracing"]
        eye_blocks = {k: film.create_block() for k in
                      (eye_strategies if self.keep_strategy_images else ("all",))}
        splat_block = film.create_block(normalize=True)
        # st_images: light tracing's (s, 1) blocks are splat blocks, the others eye blocks.
        self._st_blocks = {pair: film.create_block(normalize=pair[1] == 1)
                           for pair in (st_pairs(self.max_depth) if self.keep_st_images else ())}
        for b in list(eye_blocks.values()) + [splat_block] + list(self._st_blocks.values()):
            b.clear()
        stats = {"passes": spp, "light_paths_per_pass": self.wanted_light_paths(n_pixels),
                 "cache_vertices": 0, "bytes_per_cached_vertex": bytes_per_vertex(self._layout),
                 "nonfinite_samples": 0, "cache_retraces": 0}
        # Non-finite samples discarded, counted on the device (discard_nonfinite).
        self._nonfinite = dr.zeros(mi.UInt32, 1)
        dr.make_opaque(self._nonfinite)
        t0 = _time.perf_counter()
        # Wavelengths (spectral variants) are shared by a pass, stratified over the passes and
        # shifted by the seed, so that renders with different seeds also average over them.
        wav_shift = float(mi.sample_tea_float32(mi.UInt32(seed), mi.UInt32(0x5741564C))[0])
        for pass_index in range(spp):
            pass_seed = mi.sample_tea_32(mi.UInt32(seed), mi.UInt32(pass_index))[0]
            self.render_pass(scene, sensor, table, int(pass_seed[0]) if dr.width(pass_seed) else 0,
                             (pass_index + wav_shift) / spp, eye_blocks, splat_block, stats)
        stats["nonfinite_samples"] = int(self._nonfinite[0])
        stats["render_s"] = _time.perf_counter() - t0
        self.last_stats = stats
        image = self.develop_blocks(film, eye_blocks, splat_block, spp)
        # As Mitsuba's integrators: develop=False leaves the image in the film only.
        return image if develop else mi.TensorXf()

    def develop_blocks(self, film: mi.Film, eye_blocks: dict, splat_block: mi.ImageBlock,
                       passes: int) -> mi.TensorXf:
        """Puts the eye blocks and the splat block (over ``passes``, with the edge coverage of
        film_edges.py) into the film's storage (film_storage.py), as after a render by any
        Mitsuba integrator, and returns the film's developed image."""
        def raw(block):
            film.prepare([])
            film.put_block(block)
            return film.develop(raw=True)

        eye_raws = [raw(block) for block in eye_blocks.values()]
        splat_raw = raw(splat_block)
        coverage = splat_coverage(film)
        width, height = film.crop_size()
        splat_scale = dr.full(mi.Float, 1.0 / passes, width * height)
        if coverage is not None:  # edge pixels of a wide filter (film_edges.py)
            splat_scale = splat_scale / mi.Float(coverage.ravel())
        if self.keep_strategy_images:
            self.strategy_images = self.developed_strategies(
                film, eye_blocks, {"light_tracing": splat_block}, passes, coverage)
        if self.keep_st_images:
            images = self.developed_strategies(
                film, {p: b for p, b in self._st_blocks.items() if p[1] >= 2},
                {p: b for p, b in self._st_blocks.items() if p[1] == 1}, passes, coverage)
            self.st_images = {f"s{s}_t{t}": images[s, t] for s, t in self._st_blocks}
        store_raw(film, combined_raw(eye_raws, splat_raw, splat_scale), eye_raws[0].shape[2])
        return film.develop()

    @staticmethod
    def developed_strategies(film: mi.Film, eye_blocks: dict, splat_blocks: dict,
                             passes: int, coverage) -> dict:
        """Each block's image (``strategy_images``, ``st_images``), developed by the film on
        its own; light tracing's (``splat_blocks``) over the passes and the edge coverage."""
        images = {}
        for key, block in list(eye_blocks.items()) + list(splat_blocks.items()):
            film.prepare([])
            film.put_block(block)
            images[key] = film.develop()
        for key in splat_blocks:
            images[key] /= passes
            if coverage is not None:
                channels = images[key].shape[2]
                images[key] /= mi.TensorXf(np.repeat(coverage, channels, axis=2))
        return images

    def render_pass(self, scene, sensor, table, pass_seed, wav_sample, eye_blocks, splat_block,
                    stats) -> None:
        """One LVC-BPT pass: light subpaths, light tracing, eye subpaths."""
        film = sensor.film()
        width, height = film.crop_size()
        n_light = self.light_path_count(width * height)
        stats["light_paths_per_pass"] = n_light
        # Light subpaths per eye subpath: the light-tracing count of ALGORITHM.md 2 (opaque, so
        # a budget-limited count that changes from pass to pass does not recompile kernels).
        self._lp = dr.opaque(mi.Float, n_light / (width * height))
        if self.technique is not None:
            self.technique.set_n_light(n_light)
        # All paths of a pass share wavelengths (module note).
        # Opaque: a literal would recompile the kernels for every pass's wavelength sample.
        wav_sample = dr.opaque(mi.Float, wav_sample)
        wavelengths, wav_weight = self.pass_wavelengths(sensor, wav_sample)
        time = sensor.shutter_open() + 0.5 * sensor.shutter_open_time()

        while True:
            capacity = round_up_coarse(max(int(n_light * self._cache_guess) + 1, 1024))
            cache = self.trace_light_paths(scene, table, capacity, n_light, pass_seed,
                                           wavelengths, time)
            size = cache.finish()
            if size <= cache.capacity:
                break
            stats["cache_retraces"] += 1
            self._cache_guess = size / n_light * 1.25
        # Next pass: 25% above this pass's size, so the cache neither over-allocates nor retraces
        # often (it is re-traced, deterministically, when it overflows).
        self._cache_guess = max(size / n_light * 1.25, 1.0 / n_light)
        stats["cache_vertices"] += size
        self.connect_to_camera(scene, sensor, table, cache, size, pass_seed, wavelengths,
                               wav_weight, time, splat_block, stats)
        self.trace_eye_paths(scene, sensor, table, cache, size, n_light, pass_seed, wav_sample,
                             time, eye_blocks, stats)

    def wanted_light_paths(self, n_pixels: int) -> int:
        """``light_paths`` per pixel, rounded to a whole number of at least one."""
        return max(1, round(n_pixels * self.light_paths))

    def light_path_count(self, n_pixels: int) -> int:
        """Light subpaths of a pass: ``light_paths`` per pixel, fewer where the cache they are
        expected to fill (the last pass's vertices per path, with the sort's key and
        temporaries) would exceed ``memory_budget_mb``. Fewer light paths only change the
        techniques' counts, which the MIS weights and the light-tracing scale take into account."""
        wanted = self.wanted_light_paths(n_pixels)
        # The cache is allocated 25% above the guess; per slot its record, the order key (also
        # kept sorted) and the order, and the sort's temporaries (about 16 bytes).
        key_bytes = 8 if self._order_key_type(wanted) is mi.UInt64 else 4
        bytes_per_path = (1.25 * max(self._cache_guess, 1e-3)
                          * (bytes_per_vertex(self._layout) + 2 * key_bytes + 4 + 16))
        cap = int(self.memory_budget_mb * 2**20 / bytes_per_path)
        cap = round_down_coarse(cap)
        if cap >= wanted:
            self._budget_light_paths = None
            return wanted
        # The count is a key of the frozen light-subpath kernel's recordings: keep the last
        # pass's while it fits and uses at least 3/4 of the budget (following the cache size's
        # noise it recorded up to 11 times in 8 renders, with Dr.Jit's warnings).
        last = self._budget_light_paths
        if last is not None and cap * 3 // 4 <= last <= cap:
            cap = last
        else:
            mi.Log(mi.LogLevel.Info, f"{self.name}: {cap} light paths per pass instead of {wanted} "
                   f"to keep the cache within memory_budget_mb = {self.memory_budget_mb:g}")
        cap = max(cap, 1)
        self._budget_light_paths = cap
        return cap

    def pass_wavelengths(self, sensor: mi.Sensor, wav_sample: mi.Float):
        """The pass's wavelengths and their sensor weight, the same for every lane."""
        it = dr.zeros(mi.SurfaceInteraction3f, 1)
        return sensor.sample_wavelengths(it, mi.Float(wav_sample))

    def _kernel(self, name: str, table):
        """The kernel ``name`` (of ``KERNELS``): its frozen form where ``render`` made one for
        this emitter table (the scene's), else the traced method."""
        if self._frozen_for is not None and table is self._frozen_for[2]:
            return self._frozen[name]
        return getattr(self, name)

    def _recording_key(self) -> tuple:
        """The Python values the kernels read from ``self`` (ray offset floor, parameters,
        the BSLC technique's settings), passed to them so that a frozen kernel records again
        where one of them changes instead of replaying a stale recording."""
        tech = self.technique
        return (self._ray_floor, self._layout.__name__, self.max_depth, self.rr_depth,
                self.hide_emitters,
                self.mis_kind, self.debug_technique, self.keep_st_images,
                tech and (tech.lobe_kind, tech.alpha_max))

    def _kernel_state(self, *args, **kwargs) -> tuple:
        """The implicit inputs of the frozen kernels (``dr.freeze``'s ``state_fn``): the arrays
        of the emitter table (an argument) and of the BSLC technique (``self.technique``)."""
        table = next(a for a in args if isinstance(a, EmitterTable))
        state = table.arrays()
        if self.technique is not None:
            state += (self.technique.table, self.technique.c, self.technique.n_light)
        return state

    # --- 1. light subpaths ---------------------------------------------------------------
    def trace_light_paths(self, scene, table, capacity: int, n_light: int, pass_seed: int,
                          wavelengths, time) -> VertexCache:
        """Traces the light subpaths into a cache of ``capacity`` slots [ALGORITHM.md 1 step 1,
        2] (frozen where ``render`` made a frozen kernel for this scene's table, see there)."""
        buffers = self._kernel("light_subpaths", table)(
            scene, table, int(capacity), int(n_light),
            dr.opaque(mi.UInt32, pass_seed ^ 0x6C69676B),  # a stream apart from the eye pass
            wavelengths, float(time), self._recording_key())
        return VertexCache(capacity, buffers, layout=self._layout)

    @dr.syntax
    def light_subpaths(self, scene, table, capacity, n_light, seed, wavelengths, time, key):
        """The light subpath kernel: every input is an argument (``dr.freeze``; ``capacity``,
        ``n_light`` and ``key``, see ``_recording_key``, are keys of the recording). Returns the
        cache's ``buffers()``."""
        # Order keys (length class, light path): the cache is read in that order, so that the
        # vertices a depth limit allows are a prefix of it (connectable_counts).
        classes, key_type = self._length_classes, self._order_key_type(n_light)
        cache = VertexCache(capacity, key_type=key_type, layout=self._layout)
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(seed, n_light)
        ctx = mi.BSDFContext(mi.TransportMode.Importance)
        lane = dr.arange(mi.UInt32, n_light)

        # --- emission: Mitsuba samples the ray; emitters.py rebuilds its densities
        idx, _, _ = scene.sample_emitter(sampler.next_1d())
        emitter = dr.gather(mi.EmitterPtr, scene.emitters_dr(), idx)
        position_sample, direction_sample = sampler.next_2d(), sampler.next_2d()
        ray, ray_weight = emitter.sample_ray(time, 0.5, position_sample, direction_sample)
        # A spot light whose to_world scales gives a direction of that length (the weight is
        # the unscaled light's, as path and ptracer render it): +8% at scale 2 before this.
        ray.d = dr.normalize(ray.d)
        ray.wavelengths = wavelengths
        kind, _, _, pick = table.lookup(emitter, True)
        is_area = kind == AREA
        is_delta = table.is_delta(emitter, True)
        is_finite = table.is_finite(emitter, True)
        if dr.hint(table.has_infinite, mode="scalar"):
            # Infinite lights: from the disk of the scene's true bounding sphere, whose weight
            # is rebuilt below (emitters.py, scene_bounding_sphere).
            # A sample of its own: Mitsuba's constant light draws its direction from the
            # position sample as well (reusing it here biased the image by -9% in places).
            ray.o = dr.select(is_finite, ray.o,
                              table.infinite_ray_origin(ray.d, sampler.next_2d()))
        # The same position sample reproduces an area light's point, with its normal.
        on_shape = table.has_surface_point(emitter, True)
        ps_light, _ = emitter.sample_position(time, position_sample, on_shape)
        # sample_ray offsets an area light's origin by Mitsuba's absolute epsilon: start from
        # the sampled point with a small scene-relative offset instead (rays.py).
        light_p = dr.select(on_shape, ps_light.p, ray.o)
        ray.o = dr.select(on_shape, emission_origin(ps_light.p, ps_light.n, ray.d,
                                                    self._ray_floor), ray.o)
        it_light = light_point_interaction(ray, ~is_finite)
        it_light.p = light_p
        cos_light = dr.select(is_area, dr.abs(dr.dot(ps_light.n, ray.d)), 1.0)
        emission_pdf_w = table.emission_pdf_w(emitter, it_light, ray.d, cos_light, True, ps_light)
        beta = mi.Spectrum(ray_weight) / pick
        if dr.hint(mi.is_spectral or table.has_infinite, mode="scalar"):
            # sample_ray's weight belongs to the emitter's own wavelength sample (and holds its
            # 1 / pdf(lambda)); the pass shares the sensor's wavelengths: re-evaluate there.
            # An infinite light's weight holds the area of Mitsuba's disk, not of ours.
            emitted = table.emitted(emitter, ray, ps_light, wavelengths, time) \
                * cos_light / emission_pdf_w
            beta = emitted if mi.is_spectral else dr.select(is_finite, beta, emitted)
        dVC = dr.select(is_delta, 0.0,
                        self.h(dr.select(is_finite, cos_light, 1.0) / emission_pdf_w))
        dVCM = mi.Float(0.0)  # set at the first hit, where the NEE density of y0 is known
        active = (pick > 0) & (emission_pdf_w > 0) & dr.all(dr.isfinite(beta))
        # Roulette on the throughput relative to the emitted one: a light subpath's beta starts
        # at the emitted power (any scale), an eye subpath's near 1.
        rr_scale = dr.select(active & (dr.max(beta) > 0), dr.rcp(dr.max(beta)), 0.0)
        depth = mi.UInt32(0)  # segments traced so far
        prev_p = mi.Point3f(light_p)
        max_light_len = self._depth_limit - 1  # a stored vertex still needs the edge to the eye

        while dr.hint(active, label="lvc_bpt light subpaths"):
            si = scene.ray_intersect(ray, active)
            active &= si.is_valid()
            depth[active] += 1
            # --- MIS update at the hit [ALGORITHM.md 2]; at the first hit start from y0
            cos_hit = dr.abs(dr.dot(si.n, ray.d))
            dist2 = dr.squared_norm(si.p - prev_p)
            first = active & (depth == 1)
            ds = dr.zeros(mi.DirectionSample3f, dr.width(ray.o))
            ds.p, ds.n, ds.d, ds.dist = light_p, ps_light.n, -ray.d, dr.sqrt(dist2)
            ds.uv = ps_light.uv  # a textured light's NEE density depends on the point's uv
            ds.emitter, ds.delta = emitter, is_delta
            direct_pdf = table.direct_pdf(scene, si, ds, first)
            # area light: NEE solid angle -> area density of y0; delta lights: the pick pmf.
            direct_pdf_a = dr.select(is_area, direct_pdf * cos_light / dist2, direct_pdf)
            dVCM = dr.select(first,
                             dr.select(is_finite, self.h(direct_pdf_a * dist2 / emission_pdf_w),
                                       self.h(direct_pdf / emission_pdf_w)),
                             dVCM * self.h(dist2))
            dVCM /= self.h(cos_hit)
            dVC /= self.h(cos_hit)

            bsdf = si.bsdf(ray)
            flags = bsdf.flags()
            storable = active & mi.has_flag(flags, mi.BSDFFlags.Smooth) & (depth <= max_light_len)
            order_key = key_type(dr.minimum(depth, classes) - 1) * n_light + key_type(lane)
            cache.append(self._layout.from_interaction(si, beta, depth, dVCM, dVC, si.t),
                         storable, order_key)

            # --- continue: sample the BSDF in importance mode
            active &= depth < max_light_len
            bs, wo_world, is_delta_lobe, beta, dVCM, dVC, active = self.scatter(
                sampler, ctx, si, bsdf, beta, dVCM, dVC, depth, active, adjoint=True,
                rr_scale=rr_scale)
            prev_p = si.p
            ray = spawn_ray(si, wo_world, self._ray_floor)
        return cache.buffers()

    def scatter(self, sampler, ctx, si, bsdf, beta, dVCM, dVC, depth, active, adjoint: bool,
                rr_scale=1.0):
        """Samples the next direction of a subpath and updates its throughput, its MIS sums
        [ALGORITHM.md 2, after sampling] and Russian roulette [as in Mitsuba's path] on
        ``beta * rr_scale``. ``adjoint``: a light subpath (the adjoint BSDF of
        importance transport).

        Returns (bs, wo_world, is_delta_lobe, beta, dVCM, dVC, active)."""
        sample1, sample2 = sampler.next_1d(active), sampler.next_2d(active)
        with_derivatives = adjoint and self._layout is LightVerticesWithDerivatives
        if with_derivatives:
            bs, bsdf_weight = bsdf.sample(ctx, si, sample1, sample2, active)
        else:
            bs, bsdf_weight, pdf_rev = sample_with_reverse_pdf(bsdf, ctx, si, sample1, sample2,
                                                               active)
        wo_world = si.to_world(bs.wo)
        is_delta_lobe = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
        smooth = active & ~is_delta_lobe
        if with_derivatives:
            # Bump or normal maps: the adjoint's value (adjoint_eval) over the density.
            value, pdf_rev = adjoint_eval(bsdf, si, bs.wo, wo_world, smooth)
            smooth_weight = dr.select(bs.pdf > 0, value / bs.pdf, 0.0)
        else:
            # Where the BSDF's shading normal is si's, Veach's correction of the importance-mode
            # sample weight: the same value where Mitsuba's sample() agrees with eval() / pdf()
            # (tests: test_adjoint_is_the_importance_mode_value_...), without a second BSDF
            # call (0.3 to 0.5 ms of a 5.5 ms light kernel).
            smooth_weight = dr.select(bs.wo.z != 0, bsdf_weight * dr.abs(si.wi.z / bs.wo.z),
                                      0.0) * geometric_ratio(si, wo_world)
        if adjoint:
            bsdf_weight = dr.select(is_delta_lobe,
                                    bsdf_weight * delta_adjoint_factor(si, bs, wo_world),
                                    smooth_weight)
        pdf_rev = dr.select(is_delta_lobe, 0.0, pdf_rev)
        cos_out = dr.abs(dr.dot(si.n, wo_world))
        dVC = dr.select(is_delta_lobe, dVC * self.h(cos_out),
                        self.h(cos_out / bs.pdf) * (dVC * self.h(pdf_rev) + dVCM))
        dVCM = dr.select(is_delta_lobe, 0.0, self.h(dr.rcp(bs.pdf)))
        beta = beta * bsdf_weight
        active = active & (bs.pdf > 0) & dr.any(beta != 0)
        q = dr.minimum(dr.max(beta) * rr_scale * dr.square(bs.eta), 0.95)
        rr = active & (depth >= self.rr_depth)
        survive = sampler.next_1d(rr) < q
        beta = dr.select(rr, beta / q, beta)
        active &= ~rr | survive
        return bs, wo_world, is_delta_lobe, beta, dVCM, dVC, active

    # --- 2. light tracing (t = 1) ---------------------------------------------------------
    def connect_to_camera(self, scene, sensor, table, cache, size, pass_seed, wavelengths,
                          wav_weight, time, splat_block, stats) -> None:
        """Connects every cached vertex to the camera and splats it [ALGORITHM.md 1 step 2]."""
        if size == 0 or self.debug_technique not in ("", "light_tracing"):
            return  # (another technique alone: light tracing adds nothing)
        # The vertices' indices, an input: the frozen kernel runs at its width, past the size
        # masked.
        lanes = dr.arange(mi.UInt32, splat_launch_width(size))
        dr.make_opaque(lanes)
        uv, value, active = self._kernel("camera_splats", table)(
            scene, self._camera, table, cache.vertices, lanes, dr.opaque(mi.UInt32, size),
            dr.opaque(mi.UInt32, pass_seed ^ 0x63616D65), wavelengths, wav_weight, float(time),
            self._lp, self._recording_key())
        value = self.discard_nonfinite(value, active)
        film = sensor.film()
        pos = uv + mi.Vector2f(film.crop_offset())  # film coordinates
        if self.keep_st_images:  # (s, 1): s - 1 segments from the light to the vertex
            s = cache.vertices.gather(lanes, active).path_length + 1  # (no size literal)
            self.put_st_pairs(lambda s_pair, t_pair: t_pair == 1, value, s, 1, pos,
                              wavelengths, active)
        on_gpu = dr.backend_v(value) != dr.JitBackend.LLVM
        if on_gpu and film.rfilter().class_name() == "BoxFilter":
            self.splat_in_order(splat_block, film, uv, value, wavelengths, active)
        else:
            # On the CPU one thread adds the splats, in cache order, with any filter: 0.2 ms
            # for 48 k splats at 128x128 (5.8 ms for 765 k at 512x512) against 1.2 (18) ms for
            # the sort of splat_in_order. (A wider filter on the GPU: atomic adds, the same
            # image up to the order of float additions.)
            with in_lane_order([splat_block], pos, value, active):
                splat_block.put(pos=pos, wavelengths=wavelengths, value=value, weight=0.0,
                                alpha=0.0, active=active)

    def camera_splats(self, scene, sensor, table, vertices, lanes, size, seed, wavelengths,
                      wav_weight, time, light_per_eye, key):
        """The light-tracing kernel: the camera connection of the cached vertices ``lanes``
        below ``size`` (``vertices``, ``PackedVertices``). Every input is an argument
        (``dr.freeze``; ``key``, see ``_recording_key``, and ``time`` are keys of the
        recording); a recording serves every cache size of its width class, since the kernel's
        size is that of ``lanes`` and no Python value depends on it (the random numbers are
        hashes of the lane, not a sampler seeded for a size). The sort of ``splat_in_order``
        stays outside: Dr.Jit cannot record sizes that depend on the data. ``table``, the
        emitter table, brings the kernels' state (``_kernel_state``).

        Returns (film position in the crop window, the splat's value, active)."""
        in_cache = lanes < size
        v = vertices.gather(lanes, in_cache)
        aperture = mi.Point2f(_rng.uniform(seed, lanes, 0, 0), _rng.uniform(seed, lanes, 0, 1))
        si = v.interaction(wavelengths, time)
        ds, importance = sensor.sample_direction(si, aperture, in_cache)
        active = in_cache & (ds.pdf > 0) & (v.path_length + 1 <= self._depth_limit)
        wo = si.to_local(ds.d)
        bsdf = si.bsdf()
        f, pdf_rev = adjoint_eval(bsdf, si, wo, ds.d, active)
        # Film density of this direction per unit area at the light vertex: importance carries
        # 1 / dist^2, so (W dist^2) cos / dist^2 = W cos [MITSUBA_NOTES, camera densities].
        camera_pdf_a = importance[0] * dr.abs(dr.dot(si.n, ds.d))
        dVCM = v.dVCM
        if self.technique is not None:
            # Patch 3 [ALGORITHM.md 6]: a camera-visible eligible vertex and its predecessor
            # (a surface) form a split the roulette samples too.
            tech = self.technique
            si_eye = with_wi(si, wo)
            at_z, alpha = tech.eligible(si_eye, bsdf, active & (v.path_length > 1))
            lobe = tech.make_lobe(si, ds.d, alpha)
            p = tech.prob_at(lobe, si_eye, bsdf, v.previous_vertex(), at_z)
            dVCM = dr.select(at_z, dVCM * (1.0 + tech.split_count(p)), dVCM)
        # The technique's relative count is N / (eye paths per pass) = light_paths [ALGORITHM.md 2].
        w_light = self.h(camera_pdf_a / light_per_eye) * (dVCM + v.dVC * self.h(pdf_rev))
        value = v.beta * f * importance * wav_weight * self.weight("light_tracing", w_light, 0.0)
        value = value / light_per_eye
        active &= dr.any(value != 0)
        # Camera rays start at the near clip plane: what lies between it and the lens hides
        # nothing (light tracing was 38% dark behind such an occluder).
        camera_end = near_clip_point(sensor, ds.p, si.p)
        if self.hide_emitters:
            # The camera sees through emitters (rays.py), so neither their surfaces nor
            # anything they hide from it
            active &= si.emitter(scene) == None  # noqa: E711
            active &= camera_sees(scene, si, camera_end, self._ray_floor, active)
        else:
            active &= ~scene.ray_test(spawn_ray_to(si, camera_end, self._ray_floor), active)
        return ds.uv, dr.select(active, value, 0.0), active

    @staticmethod
    def splat_in_order(block: mi.ImageBlock, film: mi.Film, uv: mi.Point2f, value: mi.Spectrum,
                       wavelengths: mi.Spectrum, active: mi.Bool) -> None:
        """Light-tracing splats through a box filter on the GPU, summed per pixel in the order of
        the cache and added by one lane per pixel: atomic adds of many lanes into one pixel would
        make the image depend on thread scheduling (a pass's splats share its wavelengths, so
        their sum converts to colour as they would; the CPU adds them on one thread instead,
        ``in_lane_order``). ``uv``: positions in the crop window (as a sensor's
        ``sample_direction`` gives them), the block's in the film."""
        width, height = film.crop_size()
        offset = mi.Point2i(film.crop_offset())
        pix = mi.Point2i(dr.floor(uv))  # the box filter's one pixel
        active = active & (pix.x >= 0) & (pix.y >= 0) & (pix.x < width) & (pix.y < height)
        pixel = mi.UInt32(pix.y * width + pix.x)
        dr.eval(value, pixel, active)  # one light-tracing kernel for everything below
        lanes = dr.compress(active)
        if dr.width(lanes) == 0:
            return
        # A stable sort by pixel keeps each pixel's splats in lane (cache) order.
        order = dr.gather(mi.UInt32, lanes, dr.argsort(dr.gather(mi.UInt32, pixel, lanes)))
        total, count = sum_per_group(dr.gather(type(value), value, order),
                                     dr.gather(mi.UInt32, pixel, order), width * height)
        lane = dr.arange(mi.UInt32, width * height)
        center = mi.Point2f(mi.Point2i(lane % width, lane // width) + offset) + 0.5
        block.put(pos=center, wavelengths=wavelengths, value=total, weight=0.0, alpha=0.0,
                  active=count > 0)

    def discard_nonfinite(self, value: mi.Spectrum, active: mi.Bool) -> mi.Spectrum:
        """Zeroes the active lanes' non-finite samples and counts them (guard with accounting).

        The count is a device-side atomic add read once when the render ends: reading it per
        stage would evaluate the stage's kernel early and make the next kernel recompute it."""
        bad = active & ~dr.all(dr.isfinite(value))
        dr.scatter_reduce(dr.ReduceOp.Add, self._nonfinite, mi.UInt32(1), mi.UInt32(0), bad)
        return dr.select(bad, 0.0, value)

    # --- 3. eye subpaths ---------------------------------------------------------------------
    def trace_eye_paths(self, scene, sensor, table, cache, size, n_light, pass_seed, wav_sample,
                        time, eye_blocks, stats) -> None:
        """Eye subpaths with emitter hits, NEE and cache connections [ALGORITHM.md 1 step 3],
        put into the eye blocks (and the BSLC roulette of bslc_bpt)."""
        film = sensor.film()
        width, height = film.crop_size()
        connectable = self.connectable_counts(cache, n_light)
        dr.eval(connectable)
        inputs = EyePassInputs(
            seed=dr.opaque(mi.UInt32, pass_seed), wav_sample=wav_sample,
            connectable=connectable,
            mean_connections=mi.Float(mi.Float64(connectable) / n_light),  # E[n_c] = |C_d| / N
            light_per_eye=self._lp)
        view = (*map(int, eye_sample_region(film)), int(width), int(height),
                *map(int, film.crop_offset()))
        pos, wavelengths, alpha, L_hit, L_nee, L_conn, records, st_sums = self._kernel(
            "eye_subpaths", table)(scene, self._camera, table, cache.vertices, inputs, view,
                                   float(time), self._recording_key())
        contributions = {"emitter_hit": L_hit, "nee": L_nee, "connection": L_conn}
        if self.keep_st_images:  # (discarded as the sums below: the lane's whole strategy)
            bad = {k: ~dr.all(dr.isfinite(v)) for k, v in contributions.items()}
            self.put_eye_st_images(st_sums, pos, wavelengths, alpha, bad)
        for key, value in contributions.items():
            contributions[key] = self.discard_nonfinite(value, mi.Bool(True))
        if "bslc" in eye_blocks:
            # The roulette pass adds weight-0 values; its block needs the samples' weights too.
            contributions["bslc"] = mi.Spectrum(0.0)
        if "all" in eye_blocks:
            contributions = {"all": contributions["emitter_hit"] + contributions["nee"]
                             + contributions["connection"]}
        # Each pixel's one sample: wider filters than a box add neighbours into one pixel.
        with one_sample_per_pixel_in_order(list(eye_blocks.values()), pos, alpha,
                                           *contributions.values()):
            for i, (key, value) in enumerate(contributions.items()):
                # Alpha in one block only: the images are added (develop_blocks).
                eye_blocks[key].put(pos=pos, wavelengths=wavelengths, value=value, weight=1.0,
                                    alpha=alpha if i == 0 else 0.0)
        if self.technique is not None:
            self.roulette_connections(scene, cache, size, *records, pos, wavelengths, time,
                                      pass_seed, eye_blocks.get("bslc", eye_blocks.get("all")),
                                      stats)

    def put_eye_st_images(self, st_sums: mi.Float, pos: mi.Point2f, wavelengths,
                          alpha: mi.Float, bad: dict) -> None:
        """Puts the eye kernel's per-pair sums into the blocks of ``st_images``, without the
        lanes whose strategy sum the image discards (``bad``: non-finite, discard_nonfinite);
        the film's alpha goes into the ``(0, 2)`` image (the image's, in one block only)."""
        channels, n = dr.size_v(mi.Spectrum), dr.width(pos)
        lane = dr.arange(mi.UInt32, n)
        blocks = {pair: block for pair, block in self._st_blocks.items() if pair[1] >= 2}
        with one_sample_per_pixel_in_order(list(blocks.values()), pos, st_sums, alpha,
                                           *bad.values()):
            for (s, t), block in blocks.items():
                base = (eye_st_slot(s, t) * n + lane) * channels
                value = mi.Spectrum(*[dr.gather(mi.Float, st_sums, base + c)
                                      for c in range(channels)])
                discarded = bad["emitter_hit" if s == 0 else "nee" if s == 1 else "connection"]
                block.put(pos=pos, wavelengths=wavelengths, value=dr.select(discarded, 0.0, value),
                          weight=1.0, alpha=alpha if (s, t) == (0, 2) else 0.0)

    def put_st_pairs(self, among, value: mi.Spectrum, s, t, pos: mi.Point2f, wavelengths,
                     active=True) -> None:
        """Puts each lane's ``value`` into the ``st_images`` block of its pair ``(s, t)``, among
        the blocks whose pair satisfies ``among(s, t)``, with weight 0: light tracing's (the
        splats) and connections made outside the eye kernel (the BSLC roulette's, as into the
        main eye block)."""
        blocks = {pair: block for pair, block in self._st_blocks.items() if among(*pair)}
        with in_lane_order(list(blocks.values()), pos, value, s, t, active):
            for (s_pair, t_pair), block in blocks.items():
                block.put(pos=pos, wavelengths=wavelengths, value=value, weight=0.0, alpha=0.0,
                          active=active & (s == s_pair) & (t == t_pair))

    def connectable_counts(self, cache: VertexCache, n_light: int) -> mi.UInt32:
        """``counts[i]``: the cached vertices whose light subpath has at most ``i + 1`` segments
        (all of them for unlimited depth), the first ``counts[i]`` in the cache's order (its keys
        are (length class, light path)). An eye vertex at depth ``d`` draws its connections among
        the first ``counts[max_depth - 2 - d]``: the others would exceed ``max_depth``."""
        key_type = self._order_key_type(n_light)
        bounds = (dr.arange(key_type, self._length_classes) + 1) * n_light
        return cache.count_below(bounds)

    @dr.syntax
    def eye_subpaths(self, scene, sensor, table, vertices, inputs, view, time, key):
        """The eye subpath kernel: every input is an argument (``dr.freeze``), or an array of
        the BSLC technique (``_kernel_state``); ``view``, ``time`` and ``key`` (see
        ``_recording_key``) are keys of the recording.

        Args:
            vertices: the cache (``PackedVertices``).
            inputs: the pass's values (``EyePassInputs``).
            view: (width, height, first x, y of the pixels sampled (film_edges.py), crop
                width, height, crop offset x, y).

        Returns:
            (pixel positions, wavelengths, alpha (1 where the camera ray meets a surface or a
            visible environment, as in Mitsuba's path), emitter-hit, NEE and connection
            contributions, and the BSLC eye records (eye_records, eye_alpha, eye_ok) or
            ``()``), and the per-pair sums of ``st_images`` or ``()``)."""
        width, height, first_x, first_y, crop_w, crop_h, offset_x, offset_y = view
        n = width * height
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(inputs.seed, n)
        ctx = mi.BSDFContext(mi.TransportMode.Radiance)
        ctx_light = mi.BSDFContext(mi.TransportMode.Importance)
        idx = dr.arange(mi.UInt32, n)
        pixel = mi.Vector2i(mi.Vector2u(idx % width, idx // width)) + mi.Vector2i(first_x, first_y)
        pos = position_in_pixel(pixel, sampler.next_2d())
        aperture = sampler.next_2d()  # a thin lens's point, found again at the first hit
        # The sensor samples the crop window: positions relative to it (pos is in the film).
        crop_pos = (pos - mi.Vector2f(offset_x, offset_y)) / mi.Vector2f(crop_w, crop_h)
        ray, ray_weight = sensor.sample_ray(time, inputs.wav_sample, crop_pos, aperture)
        # A copy: the masked assignments of past_hidden_emitters update the ray's arrays in
        # place, and would widen these shared wavelengths to one per pixel (spectral bslc_bpt
        # with hide_emitters then failed in the roulette).
        wavelengths = type(ray.wavelengths)(ray.wavelengths)
        if dr.hint(self.hide_emitters, mode="scalar"):
            ray = past_hidden_emitters(scene, ray, self._ray_floor)  # as Mitsuba's path (rays.py)
        last_class = self._length_classes - 1
        pick_seed = inputs.seed ^ 0x70696B73  # cache picks (cache_pick)
        # Loop state
        # Alpha as in Mitsuba's path: 1 where the camera ray meets a surface, or everywhere when
        # a (not hidden) environment light lies behind.
        visible_sky = scene.environment() is not None and not self.hide_emitters
        film_alpha = dr.full(mi.Float, 1.0 if visible_sky else 0.0, n)
        beta = mi.Spectrum(ray_weight)           # eye subpath throughput
        L_hit = mi.Spectrum(0.0)                 # s = 0 contributions
        L_nee = mi.Spectrum(0.0)                 # s = 1 contributions
        L_conn = mi.Spectrum(0.0)                # s >= 2 cache connections
        # Per (s, t) pair (st_images, eye_st_slot): the connections' in a buffer of their own,
        # which their loop's side effects need (a buffer the outer loop has written before the
        # nested loop starts "remains dirty" for Dr.Jit).
        st_sums = st_conn = ()
        if dr.hint(self.keep_st_images, mode="scalar"):
            size = eye_st_slot(0, self._depth_limit + 2) * n * dr.size_v(mi.Spectrum)
            st_sums, st_conn = dr.zeros(mi.Float, size), dr.zeros(mi.Float, size)
            dr.make_opaque(st_sums, st_conn)
        dVCM = mi.Float(0.0)                     # MIS sums (mis.py), set at the first hit
        dVC = mi.Float(0.0)
        depth = mi.UInt32(0)                     # segments traced so far
        prev = dr.zeros(mi.Interaction3f, n)     # previous vertex, for the NEE density of hits
        active = mi.Bool(True)
        depth_limit = self._depth_limit
        technique = self.technique
        use_bslc = technique is not None
        if dr.hint(use_bslc, mode="scalar"):
            chain = mi.Bool(True)                # no non-delta vertex met yet
            from_eligible = mi.Bool(False)       # the ray left an eligible vertex
            z_lobe = dr.zeros(EyeLobe, n)        # ... whose lobe this is
            g_prev = mi.Spectrum(0.0)            # ... and its glossy f cos toward the ray
            eye_records = dr.zeros(self._layout, n)    # eligible vertices, one slot per lane
            eye_alpha = dr.zeros(mi.Float, n)
            eye_ok = dr.zeros(mi.Bool, n)
        else:
            chain = from_eligible = z_lobe = g_prev = None

        while dr.hint(active, label="lvc_bpt eye subpaths"):
            si = scene.ray_intersect(ray, mi.RayFlags.All, coherent=depth == 0, active=active)
            depth[active] += 1
            valid = active & si.is_valid()
            cos_hit = dr.abs(dr.dot(si.n, ray.d))
            # The camera ray starts at the near clip plane, so si.t is not the distance to the
            # pinhole: take the primary hit's area density from the sensor instead, importance
            # times the cosine [MITSUBA_NOTES, camera densities].
            first = valid & (depth == 1)
            film_alpha[first] = 1.0
            # The same aperture sample gives the camera ray's own lens point (a pinhole ignores
            # it; a thin lens's importance at the aperture centre was 0 for some first hits).
            # A symbolic if: later iterations, with no first hit left, skip it (1 to 1.5% of
            # the eye kernel, cornell_box).
            camera_pdf_a = mi.Float(0.0)
            if first:
                _, importance = sensor.sample_direction(si, aperture, first)
                camera_pdf_a = importance[0] * cos_hit
            dVCM = dr.select(first, dr.select(camera_pdf_a > 0,
                                              self.h(inputs.light_per_eye / camera_pdf_a), 0.0),
                             dr.select(valid, dVCM * self.h(dr.square(si.t)) / self.h(cos_hit),
                                       dVCM))
            dVC = dr.select(valid & ~first, dVC / self.h(cos_hit), dVC)

            # --- s = 0: the ray hits an emitter (or escapes to the environment)
            emitter = si.emitter(scene, active)
            hit_emitter = active & (emitter != None)  # noqa: E711
            Le = emitter.eval(si, hit_emitter)
            ds_hit = mi.DirectionSample3f(scene, si, prev)
            ds_hit.d = dr.select(valid, ds_hit.d, ray.d)
            ds_hit.emitter = emitter
            direct_pdf = table.direct_pdf(scene, prev, ds_hit, hit_emitter & (depth > 1))
            direct_pdf = dr.select(valid, direct_pdf * cos_hit / dr.square(si.t), direct_pdf)
            emission_pdf_w = table.emission_pdf_w(emitter, si, -ray.d, cos_hit, hit_emitter, si)
            w_camera = self.h(direct_pdf) * dVCM + self.h(emission_pdf_w) * dVC
            w_direct = 0.0 if self.hide_emitters else 1.0
            w_hit = dr.select(depth == 1, w_direct,
                              self.weight("emitter_hit", 0.0, w_camera))
            L_hit[hit_emitter] += beta * Le * w_hit
            self.add_st(st_sums, beta * Le * w_hit, 0, depth + 1, idx, n, hit_emitter)
            if dr.hint(use_bslc, mode="scalar"):
                # Patch 1 [ALGORITHM.md 6]: the split (z, this vertex) is also sampled by the
                # roulette (after the emitter-hit weight, whose dVCM term stands for NEE).
                p_hit = technique.prob(z_lobe, si.p, g_prev)
                dVCM = dr.select(valid & from_eligible,
                                 dVCM * (1.0 + technique.split_count(p_hit)), dVCM)

            active = valid & (depth < depth_limit)
            bsdf = si.bsdf(ray)
            non_delta = active & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
            at_z = mi.Bool(False)
            lobe_here = None
            if dr.hint(use_bslc, mode="scalar"):
                at_z, alpha = technique.eligible(si, bsdf, non_delta & chain)
                chain &= ~non_delta
                lobe_here = technique.make_lobe(si, si.to_world(si.wi), alpha)
                dr.scatter(eye_records,
                           self._layout.from_interaction(si, beta, depth, dVCM, dVC, 0.0), idx,
                           at_z)
                dr.scatter(eye_alpha, alpha, idx, at_z)
                dr.scatter(eye_ok, True, idx, at_z)

            # --- s = 1: next-event estimation
            nee = mi.Bool(non_delta)  # a copy: `&=` below is in place
            # Visibility is tested here, with the scene-relative ray offset (rays.py).
            ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(nee), False, nee)
            nee &= ds.pdf > 0
            if dr.hint(table.has_infinite, mode="scalar"):
                # Toward an infinite light along the direction, unbounded as in Mitsuba's path:
                # its ds.p lies at its own bounding sphere, which can be inside the scene
                # (merged shapes, emitters.scene_bounding_sphere; +14% in places).
                to_light = dr.select(table.is_finite(ds.emitter, nee),
                                     spawn_ray_to(si, ds.p, self._ray_floor),
                                     spawn_ray(si, ds.d, self._ray_floor))
            else:
                to_light = spawn_ray_to(si, ds.p, self._ray_floor)
            nee &= ~scene.ray_test(to_light, nee)
            wo = si.to_local(ds.d)
            f, pdf_fwd, pdf_rev = eval_pdf_both_ways(bsdf, ctx, si, wo, nee)
            light_is_area = table.lookup(ds.emitter, nee)[0] == AREA
            cos_at_light = dr.select(light_is_area, dr.abs(dr.dot(ds.n, ds.d)), 1.0)
            cos_to_light = dr.abs(dr.dot(si.n, ds.d))
            emission_pdf_w = table.emission_pdf_w(ds.emitter, si, -ds.d, cos_at_light, nee, ds)
            w_light = dr.select(ds.delta | table.is_delta(ds.emitter, nee), 0.0,
                                self.h(pdf_fwd / ds.pdf))
            # A delta-position light's NEE density is its pick pmf; in area terms relative to
            # emission it needs the d^2 a finite light's direct_pdf_a carries [SmallVCM].
            direct_pdf_w = dr.select(table.is_delta(ds.emitter, nee) & table.is_finite(ds.emitter, nee),
                                     ds.pdf * dr.square(ds.dist), ds.pdf)
            w_camera = (self.h(emission_pdf_w * cos_to_light / (direct_pdf_w * cos_at_light))
                        * (dVCM + dVC * self.h(pdf_rev)))
            nee_value = beta * f * em_weight * self.weight("nee", w_light, w_camera)
            L_nee[nee] += nee_value
            self.add_st(st_sums, nee_value, 1, depth + 1, idx, n, nee)

            # --- s >= 2: connections to n_c uniformly drawn cache vertices [ALGORITHM.md 1],
            # among those whose path fits the depth limit (module note, connectable_counts)
            fits = non_delta & (depth + 2 <= depth_limit)
            # (max: with max_depth 1 no vertex fits, and a negative int cannot become a UInt32)
            length_class = dr.minimum(dr.select(fits, max(depth_limit - 2, 0) - depth, 0),
                                      last_class)
            n_fit = dr.gather(mi.UInt32, inputs.connectable, length_class, fits)
            mean_connections = dr.gather(mi.Float, inputs.mean_connections, length_class, fits)
            n_c = mi.UInt32(dr.floor(mean_connections + sampler.next_1d(non_delta)))
            n_c = dr.select(fits & (n_fit > 0), n_c, 0)
            k = mi.UInt32(0)
            while dr.hint(k < n_c, label="lvc_bpt cache connections"):
                conn = k < n_c
                y = vertices.gather(self.cache_pick(pick_seed, idx, depth, k, n_fit), conn)
                conn_value = self.connect(scene, si, bsdf, beta, dVCM, dVC, depth, y,
                                          wavelengths, ctx, ctx_light, conn, lobe_here, at_z)
                L_conn[conn] += conn_value
                self.add_st(st_conn, conn_value, y.path_length + 1, depth + 1, idx, n, conn)
                k += 1

            # --- continue: sample the BSDF
            bs, wo_world, is_delta_lobe, beta, dVCM, dVC, active = self.scatter(
                sampler, ctx, si, bsdf, beta, dVCM, dVC, depth, active, adjoint=False)
            if dr.hint(use_bslc, mode="scalar"):
                from_eligible = at_z & active & ~is_delta_lobe
                z_lobe = lobe_here
                if dr.hint(technique.lobe_kind == "true", mode="scalar"):
                    g_prev = bsdf.eval(technique.ctx_glossy, si, bs.wo, from_eligible)
            prev = mi.Interaction3f(si)
            ray = spawn_ray(si, wo_world, self._ray_floor)

        records = (eye_records, eye_alpha, eye_ok) if use_bslc else ()
        if dr.hint(self.keep_st_images, mode="scalar"):
            st_sums = st_sums + st_conn
        return pos, wavelengths, film_alpha, L_hit, L_nee, L_conn, records, st_sums

    def add_st(self, st_sums, value: mi.Spectrum, s, t, lane: mi.UInt32, n: int,
               active: mi.Bool) -> None:
        """Adds an eye strategy's ``value`` to its ``(s, t)`` pair's sums (``st_images``;
        a lane's own pixel only, so the adds need no order)."""
        if not self.keep_st_images:
            return
        channels = dr.size_v(mi.Spectrum)
        base = (eye_st_slot(s, t) * n + lane) * channels
        for c in range(channels):
            dr.scatter_reduce(dr.ReduceOp.Add, st_sums, value[c], base + c, active)

    @staticmethod
    def cache_pick(seed: mi.UInt32, lane: mi.UInt32, depth: mi.UInt32, k: mi.UInt32,
                   count: mi.UInt32) -> mi.UInt32:
        """Cache vertex of connection ``k`` at eye depth ``depth`` of ``lane``, drawn uniformly
        among the first ``count`` [ALGORITHM.md 1].

        A run of ``PICK_RUN`` consecutive lanes (pixels) reads consecutive vertices from one
        uniform start ``floor(hash count / 2^32)`` (``mul_hi``: uniform to 2^-32 at any count,
        where a float32 ``u count`` would skip indices above 2^24): each lane's pick is still
        uniform and independent of everything else of its own path, so every pixel's estimate
        has the same distribution as with independent picks (and the image the same expected
        squared error), while a packet's record reads fall on a few cache lines instead of 16
        scattered ones (2 to 5% of a cornell_box pass at 256x256 and 512x512)."""
        base = dr.mul_hi(_rng.hash4(seed, lane >> PICK_RUN_BITS, depth, k), count)
        return (base + (lane & (PICK_RUN - 1))) % dr.maximum(count, 1)  # (count 0: no read)

    def roulette_connections(self, scene, cache, size, eye_records, eye_alpha, eye_ok, pos,
                             wavelengths, time, pass_seed, block, stats) -> None:
        """Hook for the BSLC pass (bslc_bpt.py); lvc_bpt has no technique."""

    def connect(self, scene, z, bsdf_z, beta_z, dVCM_z, dVC_z, depth_z, y: LightVertices,
                wavelengths, ctx, ctx_light, active, bslc_lobe=None, bslc_at_z=None,
                roulette_p=None):
        """One eye-light vertex connection with its MIS weight [ALGORITHM.md 2, connection row].

        With ``bslc_lobe`` (the eye lobe at ``z``, valid where ``bslc_at_z``) the BSLC roulette
        joins the split's count [ALGORITHM.md 6]; with ``roulette_p`` the connection is the
        roulette's accepted sample with probability ``P`` and is weighted as such.
        """
        active = active & (depth_z + 1 + y.path_length <= self._depth_limit)
        y_si = y.interaction(wavelengths, z.time)
        d = y_si.p - z.p
        dist2 = dr.squared_norm(d)
        dist = dr.sqrt(dist2)
        direction = d / dist
        active &= dist2 > 0
        wo_z = z.to_local(direction)
        f_z, pdf_z_fwd, pdf_z_rev = eval_pdf_both_ways(bsdf_z, ctx, z, wo_z, active)
        bsdf_y = y_si.bsdf()
        wo_y = y_si.to_local(-direction)
        f_y, pdf_y_rev, pdf_y_fwd = adjoint_eval(bsdf_y, y_si, wo_y, -direction, active,
                                                 ctx_forward=ctx_light)
        cos_z = dr.dot(z.n, direction)
        cos_y = dr.dot(y_si.n, direction)
        w_light = (self.h(_mis.pdf_w_to_a(pdf_z_fwd, dist2, cos_y))
                   * (y.dVCM + y.dVC * self.h(pdf_y_rev)))
        w_camera = (self.h(_mis.pdf_w_to_a(pdf_y_fwd, dist2, cos_z))
                    * (dVCM_z + dVC_z * self.h(pdf_z_rev)))
        contrib = beta_z * y.beta * f_z * f_y / dist2
        extra = mi.Float(0.0)
        technique = "connection"
        if bslc_lobe is not None:
            tech = self.technique
            p = tech.prob_at(bslc_lobe, z, bsdf_z, y_si.p, active & bslc_at_z)
            extra = dr.select(bslc_at_z, tech.split_count(p), 0.0)
            if roulette_p is not None:
                # contrib / (N P) * h(N P) / (...) [ALGORITHM.md 6]
                technique = "bslc"
                contrib *= dr.select(roulette_p > 0, 1.0 / (tech.n_light * roulette_p), 0.0)
                if not self.debug_technique:  # debug: the technique alone, unweighted
                    contrib *= tech.split_count(roulette_p)
        active &= dr.any(contrib != 0)
        shadow = spawn_ray_to(z, y_si.p, self._ray_floor)
        active &= ~scene.ray_test(shadow, active)
        return dr.select(active, contrib * self.weight(technique, w_light, w_camera, extra), 0.0)
