"""Cost of one ``lvc_bpt`` pass against Mitsuba's ``path`` at the same spp, and the cache size.

For every example scene (at ``--res``) each method first renders one warm-up pass, timed apart
(Python tracing + kernel compilation or kernel-cache load + one pass), then ``--passes`` timed
passes of 1 spp, the methods **interleaved** pass by pass (lvc_bpt, path, lvc_bpt, path, ...)
so that a change of machine load hits both alike. Each pass is ``mi.render(...)`` followed by
``dr.eval`` + ``dr.sync_thread``, so its time is the whole pass: Python tracing of the kernels
(they are not frozen) plus their execution. With Dr.Jit's kernel history on, the execution time
of the launched kernels is summed apart, so ``trace+launch`` = wall - kernel time. By default the
script re-runs itself with an empty Dr.Jit kernel cache (a temporary ``HOME``) so that the warm-up
shows a cold compile; ``--warm-cache`` keeps ``~/.drjit``. ``--stage-passes`` more lvc_bpt passes
are split per stage (light subpaths, light tracing, eye subpaths, develop), and passes are timed
without the connections' shadow rays (kernel time with and without them).

Reported per scene: median ms per pass (and the spread), the ratio lvc_bpt / path (the issue's
target: at most 2.5), light + eye paths per second, cache vertices per pass, the cache's bytes per
vertex (``last_stats['bytes_per_cached_vertex']``, target at most 128) and the bytes allocated per
stored vertex (the cache is sized from a guess of vertices per light path).

``--big`` adds the 10-million-vertex check: two passes of ``--big-scene`` with ``--big-res`` and
``--big-light-paths`` (default point_light, 1024 x 1024 x 2 light paths: ~5 stored vertices per
light path, so the cache holds more than 1e7 vertices), run in a **child process** so that its peak RSS (``resource.getrusage``)
is its own; reported: cache vertices, time of the first and of a second pass, peak RSS, and the
cache's share of it.

    python3 benchmarks/bench_lvc_pass.py                       # 4 scenes, 128x128, 10 passes
    python3 benchmarks/bench_lvc_pass.py --scenes glossy_caustic --passes 4 --res 64
    python3 benchmarks/bench_lvc_pass.py --only-big            # only the 10 M vertex check

Each scene is measured in a child process of its own: in one process, a scene's timings
depended on the scenes measured before it. The machine may be shared: only the ratios measured
in one run, interleaved, are meaningful.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from typing import Dict, List, Optional

import drjit as dr
import mitsuba as mi

HERE = os.path.dirname(os.path.abspath(__file__))
SCENES_DIR = os.path.join(HERE, "..", "examples", "scenes")
_COLD_ENV = "BSBLC_BENCH_COLD_CACHE"
SCENES = ("glossy_caustic", "glass_ggx", "cornell_box", "point_light")


def _kernel_ms() -> float:
    """Execution time (ms) of the kernels launched since the last call (and clears the history)."""
    return float(sum(k.get("execution_time", 0.0) for k in dr.kernel_history()))


# Samples per mi.render call (--spp); a "pass" is one of them: times are divided by it.
SPP = 1


def timed_pass(scene: mi.Scene, integrator: mi.Integrator, seed: int) -> Dict[str, float]:
    """One render of ``SPP`` samples per pixel: wall and kernel seconds per sample (pass), and
    the integrator's stats."""
    dr.sync_thread()
    _kernel_ms()
    t0 = time.perf_counter()
    image = mi.render(scene, integrator=integrator, spp=SPP, seed=seed)
    dr.eval(image)
    dr.sync_thread()
    wall = time.perf_counter() - t0
    return {"wall_s": wall / SPP, "kernel_s": _kernel_ms() * 1e-3 / SPP,
            "stats": dict(getattr(integrator, "last_stats", {}) or {})}


STAGES = ("trace_light_paths", "connect_to_camera", "trace_eye_paths", "develop_blocks")


def stage_split(scene: mi.Scene, integrator: mi.Integrator, passes: int, seed: int
                ) -> Dict[str, float]:
    """Mean ms per pass of each stage of an lvc_bpt pass (and the rest), measured by wrapping the
    integrator's stage methods on this instance with ``dr.eval`` + ``dr.sync_thread`` around them
    (the integrator's code is unchanged; the syncs cost a little, so these passes are not the
    timed ones)."""
    spent = {k: 0.0 for k in STAGES}

    def wrap(key, fn):
        def timed(*a, **kw):
            dr.sync_thread()
            t0 = time.perf_counter()
            out = fn(*a, **kw)
            if key == "trace_light_paths":
                dr.eval(out.vertices, out.counter)  # the cache
            elif key == "connect_to_camera":
                dr.eval(a[-2].tensor())  # the splat block
            elif key == "trace_eye_paths":
                dr.eval(*[b.tensor() for b in a[-2].values()])
            else:
                dr.eval(out)
            dr.sync_thread()
            spent[key] += time.perf_counter() - t0
            return out
        return timed

    for key in STAGES:
        setattr(integrator, key, wrap(key, getattr(integrator, key)))
    wall = 0.0
    try:
        for i in range(passes):
            wall += timed_pass(scene, integrator, seed + i)["wall_s"]
        # Per pass: a render of SPP samples runs each stage SPP times (develop once).
        out = {k: 1e3 * v / (passes * SPP) for k, v in spent.items()}
        # The same eye pass without its cache connections (no cached vertex counts as
        # connectable; opaque, so that the frozen eye kernel replays): what a pass would cost
        # if connections were free.
        spent["trace_eye_paths"] = 0.0

        def no_connections(cache, n_light):
            counts = dr.zeros(mi.UInt32, integrator._length_classes)
            dr.make_opaque(counts)
            return counts
        integrator.connectable_counts = no_connections
        try:
            for i in range(passes):
                timed_pass(scene, integrator, seed + i)
        finally:
            del integrator.connectable_counts
        out["eye_no_connections"] = 1e3 * spent["trace_eye_paths"] / (passes * SPP)
        out["connection_rays"] = connection_ray_cost(scene, integrator, 2 * passes + 1, seed)
    finally:
        for key in STAGES:
            delattr(integrator, key)
    out["wall"] = 1e3 * wall / passes
    out["other"] = out["wall"] - sum(out[k] for k in STAGES)
    return out


def work_counts(scene: mi.Scene, integrator: mi.Integrator, seed: int) -> Dict[str, float]:
    """Work of one lvc_bpt pass, counted by wrapping the integrator's ``scatter`` and ``connect``
    on this instance with device-side counters (an untimed pass): eye and light subpath
    vertices that spawn a ray, and cache connections tested.

    From them, the rays of a pass: ``path`` traces per pixel one camera ray and, per eye vertex,
    one continuation and one shadow ray (NEE), like the eye subpaths here; lvc_bpt adds one ray
    per light subpath and light vertex, one shadow ray per cached vertex (light tracing) and
    one per connection. Their ratio is what the pass-time ratio tends to where rays dominate;
    most added rays are shadow rays, which cost less than closest-hit rays."""
    counts = {"eye": dr.zeros(mi.UInt32, 1), "light": dr.zeros(mi.UInt32, 1),
              "connections": dr.zeros(mi.UInt32, 1)}
    scatter, connect = integrator.scatter, integrator.connect

    def count(key, active):
        dr.scatter_reduce(dr.ReduceOp.Add, counts[key], mi.UInt32(1), mi.UInt32(0), active)

    def counted_scatter(*a, **kw):
        out = scatter(*a, **kw)
        count("light" if kw.get("adjoint") else "eye", out[-1])
        return out

    def counted_connect(*a, **kw):
        count("connections", a[11])  # connect(scene, z, bsdf, beta, dVCM, dVC, depth, y, ...)
        return connect(*a, **kw)

    integrator.scatter, integrator.connect = counted_scatter, counted_connect
    try:  # traced kernels: a frozen one would replay without calling the wrappers
        with dr.scoped_set_flag(dr.JitFlag.KernelFreezing, False):
            dr.eval(mi.render(scene, integrator=integrator, spp=1, seed=seed))
    finally:
        del integrator.scatter, integrator.connect
    stats = integrator.last_stats
    n_pixels = scene.sensors()[0].film().crop_size().x * scene.sensors()[0].film().crop_size().y
    out = {k: float(v[0]) for k, v in counts.items()}
    out["cache"] = float(stats["cache_vertices"])
    out["light_paths"] = float(stats["light_paths_per_pass"])
    out["eye_vertices"] = out["eye"] + n_pixels  # hits of camera rays and continuations
    path_rays = n_pixels + out["eye"] + out["eye_vertices"]  # camera, continuations, NEE
    lvc_rays = path_rays + out["light_paths"] + out["light"] + out["cache"] + out["connections"]
    out["connections_per_eye_vertex"] = out["connections"] / max(out["eye_vertices"], 1.0)
    out["ray_ratio"] = lvc_rays / path_rays
    return out


class _Unoccluded:
    """Stands in for the scene in ``connect``, whose only use of it is the shadow ray: every
    connection counts as unoccluded (a wrong image, for timing only)."""

    @staticmethod
    def ray_test(ray, active=True):
        return mi.Bool(False)


def connection_ray_cost(scene: mi.Scene, integrator: mi.Integrator, passes: int, seed: int
                        ) -> float:
    """Ms per pass that the connections' shadow rays cost: the median kernel time of a pass
    with them minus that without them. Both runs are traced, not frozen (a frozen kernel would
    replay without calling the stand-in), which changes the Python time but not the kernels; a
    first pass of each compiles and is not counted."""
    connect = integrator.connect

    def kernel_ms() -> float:
        timed_pass(scene, integrator, seed)
        return 1e3 * statistics.median(timed_pass(scene, integrator, seed + i)["kernel_s"]
                                       for i in range(passes))

    with dr.scoped_set_flag(dr.JitFlag.KernelFreezing, False):
        with_rays = kernel_ms()
        integrator.connect = lambda _scene, *a, **kw: connect(_Unoccluded(), *a, **kw)
        try:
            without_rays = kernel_ms()
        finally:
            del integrator.connect
    return with_rays - without_rays


def bench_scene(name: str, res: int, passes: int, light_paths: int, seed: int,
                stage_passes: int = 3) -> Dict:
    from bsblc_mi.compare import build_integrator, load_scene, scene_max_depth

    scene = load_scene(os.path.join(SCENES_DIR, name + ".xml"), {"res": res})
    depth = scene_max_depth(scene)
    methods = {"lvc_bpt": build_integrator(f"lvc_bpt:light_paths={light_paths}", scene)[0],
               "path": build_integrator("path", scene)[0]}
    out: Dict = {"scene": name, "res": res, "max_depth": depth, "methods": {}}
    for label, integ in methods.items():
        warm = timed_pass(scene, integ, seed)
        out["methods"][label] = {"warmup_s": warm["wall_s"] * SPP,
                                 "warmup_kernel_s": warm["kernel_s"] * SPP,
                                 "passes": []}
    for i in range(passes):  # interleaved
        for label, integ in methods.items():
            out["methods"][label]["passes"].append(timed_pass(scene, integ, seed + 1 + i))
    if stage_passes:
        out["stages_ms"] = stage_split(scene, methods["lvc_bpt"], stage_passes, seed + 1000)
        out["work"] = work_counts(scene, methods["lvc_bpt"], seed + 2000)
    n_pixels = res * res
    for label, m in out["methods"].items():
        walls = [p["wall_s"] for p in m["passes"]]
        kern = [p["kernel_s"] for p in m["passes"]]
        m["pass_ms_median"] = 1e3 * statistics.median(walls)
        m["pass_ms_min"] = 1e3 * min(walls)
        m["pass_ms_max"] = 1e3 * max(walls)
        m["kernel_ms_median"] = 1e3 * statistics.median(kern)
        stats = m["passes"][-1]["stats"]
        n_light = stats.get("light_paths_per_pass", 0)
        m["light_paths_per_pass"] = n_light
        m["paths_per_s"] = (n_light + n_pixels) / statistics.median(walls)
        verts = [p["stats"].get("cache_vertices", 0) / max(p["stats"].get("passes", 1), 1)
                 for p in m["passes"]]
        m["cache_vertices_per_pass"] = statistics.mean(verts) if verts else 0
        m["bytes_per_cached_vertex"] = stats.get("bytes_per_cached_vertex")
        if label == "lvc_bpt" and m["cache_vertices_per_pass"]:
            # The cache is allocated as n_light * guess slots (lvc_bpt.render_pass).
            guess = getattr(methods[label], "_cache_guess", None)
            if guess:
                cap = max(n_light * guess, 1024)
                m["allocated_bytes_per_vertex"] = (cap * m["bytes_per_cached_vertex"]
                                                   / m["cache_vertices_per_pass"])
        for p in m["passes"]:
            p.pop("stats")
    lvc, path = out["methods"]["lvc_bpt"], out["methods"]["path"]
    out["ratio"] = lvc["pass_ms_median"] / path["pass_ms_median"]
    out["ratio_kernels"] = lvc["kernel_ms_median"] / max(path["kernel_ms_median"], 1e-9)
    # Per-pass ratio of the interleaved pairs: robust to slow drifts of the load.
    pairs = [a["wall_s"] / b["wall_s"] for a, b in zip(lvc["passes"], path["passes"])]
    out["ratio_pairs_median"] = statistics.median(pairs)
    return out


def big_check(scene_name: str, res: int, light_paths: int, max_depth: Optional[int],
              seed: int) -> Dict:
    """The 10 M vertex check, in this process (called in a child by ``--big``)."""
    from bsblc_mi.compare import build_integrator, load_scene, scene_max_depth

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    t0 = time.perf_counter()
    defines = {"res": res, **({"max_depth": max_depth} if max_depth else {})}
    scene = load_scene(os.path.join(SCENES_DIR, scene_name + ".xml"), defines)
    max_depth = scene_max_depth(scene)
    integ = build_integrator(f"lvc_bpt:light_paths={light_paths}", scene)[0]
    load_s = time.perf_counter() - t0
    out: Dict = {"scene": scene_name, "res": res, "light_paths": light_paths, "max_depth": max_depth,
                 "rss_before_mib": rss0, "load_s": load_s, "passes": []}
    try:
        for i in range(2):
            p = timed_pass(scene, integ, seed + i)
            p["stats"].pop("render_s", None)
            p["rss_peak_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
            out["passes"].append(p)
        stats = out["passes"][-1]["stats"]
        out["cache_vertices"] = stats["cache_vertices"]
        out["bytes_per_cached_vertex"] = stats["bytes_per_cached_vertex"]
        out["cache_retraces_first_pass"] = out["passes"][0]["stats"].get("cache_retraces")
        n_light = stats["light_paths_per_pass"]
        cap = max(n_light * integ._cache_guess, 1024)
        out["cache_capacity"] = cap
        out["cache_allocated_mib"] = cap * stats["bytes_per_cached_vertex"] / 2**20
        out["ok"] = True
    except Exception as e:  # report why it failed, with what was reached
        out["ok"] = False
        out["error"] = f"{type(e).__name__}: {e}"
    out["rss_peak_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def run_scene_child(name: str, argv) -> Dict:
    """``bench_scene`` of one scene in a child process: in one process, each scene's timings
    depended on the scenes measured before it (``path`` on cornell_box: 7.9 ms a pass alone,
    9.4 to 12.8 ms after other scenes' renders)."""
    cmd = [sys.executable, os.path.abspath(__file__)] + list(
        sys.argv[1:] if argv is None else argv) + ["--scene-child", name]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    lines = [l for l in proc.stdout.splitlines() if l.startswith("SCENE_JSON ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"benchmark of {name} failed ({proc.returncode}): "
                           f"{proc.stderr.strip()[-800:]}")
    return json.loads(lines[-1][len("SCENE_JSON "):])


def run_big_child(args) -> Dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--variant", args.variant, "--big-child",
           "--big-scene", args.big_scene, "--big-res", str(args.big_res), "--big-light-paths", str(args.big_light_paths),
           "--big-max-depth", str(args.big_max_depth), "--seed", str(args.seed)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    # The child's peak RSS from the OS as well (covers a crash before it could report).
    child_rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    lines = [l for l in proc.stdout.splitlines() if l.startswith("BIG_JSON ")]
    if proc.returncode == 0 and lines:
        out = json.loads(lines[-1][len("BIG_JSON "):])
    else:
        out = {"ok": False, "scene": args.big_scene, "res": args.big_res, "light_paths": args.big_light_paths,
               "error": f"child exited with {proc.returncode}: {proc.stderr.strip()[-800:]}"}
    out["child_wall_s"] = wall
    out["child_rss_peak_mib_os"] = child_rss
    return out


def markdown(results: List[Dict], big: Optional[Dict], args) -> str:
    lines = [f"`benchmarks/bench_lvc_pass.py` on {platform.machine()} ({os.cpu_count()} cores, "
             f"shared), variant `{mi.variant()}`, Mitsuba {mi.__version__}; {args.res}x{args.res}, "
             f"{args.spp} spp per mi.render call (times per spp = per pass), lvc_bpt "
             f"light_paths={args.light_paths}, {args.passes} renders per "
             "method interleaved with the other method, median (min-max) wall ms per pass; "
             f"warm-up = first pass (tracing + {'compilation' if os.environ.get(_COLD_ENV) else 'compilation or kernel-cache load'} + render); "
             "kernels = summed Dr.Jit kernel execution time of a pass (median), the rest of a "
             "pass is Python tracing + launch overhead.", ""]
    if results:
        lines += ["| scene | max_depth | lvc_bpt ms/pass | path ms/pass | ratio (median of pairs) "
                  "| ratio of kernel times | lvc_bpt warm-up s | path warm-up s | lvc_bpt kernels ms "
                  "| path kernels ms | lvc_bpt paths/s (light+eye) | path paths/s | cache vertices "
                  "/ pass | bytes / cached vertex | allocated bytes / vertex |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in results:
            a, b = r["methods"]["lvc_bpt"], r["methods"]["path"]
            alloc = a.get("allocated_bytes_per_vertex")
            alloc_text = f"{alloc:.0f}" if alloc else "-"
            lines.append(
                f"| {r['scene']} | {r['max_depth']} | {a['pass_ms_median']:.1f} "
                f"({a['pass_ms_min']:.0f}-{a['pass_ms_max']:.0f}) | {b['pass_ms_median']:.1f} "
                f"({b['pass_ms_min']:.0f}-{b['pass_ms_max']:.0f}) | {r['ratio']:.2f} "
                f"({r['ratio_pairs_median']:.2f}) | {r['ratio_kernels']:.2f} | "
                f"{a['warmup_s']:.2f} | {b['warmup_s']:.2f} | {a['kernel_ms_median']:.1f} | "
                f"{b['kernel_ms_median']:.1f} | {a['paths_per_s']:.3g} | {b['paths_per_s']:.3g} | "
                f"{a['cache_vertices_per_pass']:.0f} | {a['bytes_per_cached_vertex']} | "
                f"{alloc_text} |")
        lines.append("")
        staged = [r for r in results if "stages_ms" in r]
        if staged:
            lines += [f"Where an lvc_bpt pass goes (ms per pass, mean of {args.stage_passes} "
                      "passes with a sync after each stage; `light` = light subpaths + cache "
                      "fill, `camera` = light tracing t=1, `eye` = eye subpaths with emitter "
                      "hits, NEE and cache connections, `eye w/o conn.` = the same eye pass "
                      "told no cached vertex can be connected, `develop` = the films; `path` = the median path "
                      "pass above; `floor` = (light + camera + eye w/o conn.) / path, the ratio "
                      "a pass would have if cache connections were free; `conn. / eye vertex` = "
                      "cache connections tested per eye subpath vertex, E[n_c] = |C| / N; `rays "
                      "lvc/path` = the rays an lvc_bpt pass traces over those of a path pass, "
                      "counted (work_counts; most added rays are shadow rays, cheaper than "
                      "closest-hit rays); `conn. rays` = what the connections' shadow rays "
                      "cost (median kernel time of a pass with and without them, connection_ray_cost), "
                      "`w/o conn. rays` = (total - conn. rays) / path, the ratio a pass would "
                      "have if those rays were free:", "",
                      "| scene | light | camera | eye | eye w/o conn. | develop | other | total "
                      "| path | floor | conn. / eye vertex | rays lvc/path | conn. rays "
                      "| w/o conn. rays |",
                      "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
            for r in staged:
                st = r["stages_ms"]
                path_ms = r['methods']['path']['pass_ms_median']
                floor = (st['trace_light_paths'] + st['connect_to_camera']
                         + st['eye_no_connections']) / path_ms
                lines.append(f"| {r['scene']} | {st['trace_light_paths']:.1f} | "
                             f"{st['connect_to_camera']:.1f} | {st['trace_eye_paths']:.1f} | "
                             f"{st['eye_no_connections']:.1f} | "
                             f"{st['develop_blocks']:.1f} | {st['other']:.1f} | {st['wall']:.1f} | "
                             f"{path_ms:.1f} | {floor:.2f} | "
                             f"{r['work']['connections_per_eye_vertex']:.2f} | "
                             f"{r['work']['ray_ratio']:.2f} | {st['connection_rays']:.1f} | "
                             f"{(st['wall'] - st['connection_rays']) / path_ms:.2f} |")
            lines.append("")
    if big is not None:
        if big.get("ok"):
            p0, p1 = big["passes"]
            lines += [
                f"10 M vertex check: {big['scene']}, {big['res']}x{big['res']}, light_paths="
                f"{big['light_paths']} ({big['res'] ** 2 * big['light_paths']:.3g} light paths), "
                f"max_depth {big['max_depth']}, one child process: "
                f"**{big['cache_vertices']:.4g} cache vertices** per pass, first pass "
                f"{p0['wall_s']:.1f} s (kernels {p0['kernel_s']:.1f} s, cache retraces "
                f"{big['cache_retraces_first_pass']}), second pass {p1['wall_s']:.1f} s (kernels "
                f"{p1['kernel_s']:.1f} s), **peak RSS {big['rss_peak_mib']:.0f} MiB** (after "
                f"import + scene load {big['rss_before_mib']:.0f} MiB); the cache allocation "
                f"({big['cache_capacity']:.3g} slots x {big['bytes_per_cached_vertex']} B) is "
                f"{big['cache_allocated_mib']:.0f} MiB.", ""]
        else:
            lines += [f"10 M vertex check FAILED ({big.get('scene')}, {big.get('res')}x{big.get('res')}, light_paths="
                      f"{big.get('light_paths')}): {big.get('error')}; child peak RSS "
                      f"{big.get('child_rss_peak_mib_os', float('nan')):.0f} MiB.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--scenes", nargs="*", default=list(SCENES))
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--passes", type=int, default=10)
    ap.add_argument("--spp", type=int, default=1,
                    help="samples per mi.render call; times are per sample (pass)")
    ap.add_argument("--light-paths", type=int, default=1)
    ap.add_argument("--stage-passes", type=int, default=3,
                    help="extra lvc_bpt passes with a per-stage split (0: none)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--big", action="store_true", help="add the 10 M cache vertex check")
    ap.add_argument("--only-big", action="store_true", help="only the 10 M cache vertex check")
    ap.add_argument("--big-res", type=int, default=1024)
    ap.add_argument("--big-light-paths", type=int, default=2)
    ap.add_argument("--big-max-depth", type=int, default=0, help="0: the scene's")
    ap.add_argument("--big-scene", default="point_light",
                    help="scene of the big check (point_light stores ~5 vertices per light path, "
                         "glossy_caustic ~0.35)")
    ap.add_argument("--big-child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--scene-child", help=argparse.SUPPRESS)
    ap.add_argument("--json", help="write the raw results here")
    ap.add_argument("--warm-cache", action="store_true",
                    help="use Dr.Jit's kernel cache in ~/.drjit (default: a fresh empty one, so "
                         "the warm-up pass shows a cold compile)")
    args = ap.parse_args(argv)

    if not args.warm_cache and not os.environ.get(_COLD_ENV) and not args.big_child:
        # Dr.Jit keeps its kernel cache in $HOME/.drjit: a child with an empty HOME compiles cold.
        import shutil
        import tempfile
        home = tempfile.mkdtemp(prefix="bench_lvc_pass_home_")
        try:
            env = {**os.environ, "HOME": home, _COLD_ENV: "1"}
            cmd = [sys.executable, os.path.abspath(__file__)] + list(
                sys.argv[1:] if argv is None else argv)
            return subprocess.run(cmd, env=env).returncode
        finally:
            shutil.rmtree(home, ignore_errors=True)

    mi.set_variant(args.variant)
    import bsblc_mi  # noqa: F401  (registers the integrators)

    dr.set_flag(dr.JitFlag.KernelHistory, True)
    global SPP
    SPP = max(args.spp, 1)
    if args.big_child:
        print("BIG_JSON " + json.dumps(big_check(args.big_scene, args.big_res, args.big_light_paths,
                                                 args.big_max_depth, args.seed)), flush=True)
        return 0
    if args.scene_child:
        print("SCENE_JSON " + json.dumps(bench_scene(args.scene_child, args.res, args.passes,
                                                     args.light_paths, args.seed,
                                                     args.stage_passes)), flush=True)
        return 0
    results = []
    if not args.only_big:
        for name in args.scenes:
            results.append(run_scene_child(name, argv))
            print(f"{name}: done", file=sys.stderr, flush=True)
    big = run_big_child(args) if (args.big or args.only_big) else None
    text = markdown(results, big, args)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"scenes": results, "big": big}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
