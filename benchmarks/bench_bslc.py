"""Backward stochastic light culling: equal-time error, culling statistics, culling scaling.

Three parts (``--parts``):

``equal`` -- equal-time relMSE of ``path``, ``lvc_bpt`` and ``bslc_bpt`` on glossy_caustic.xml
    for each ``--alphas`` (GGX roughness of the metal wall) at ``--res``. The reference is a long
    progressive render (:func:`bsblc_mi.compare.render_reference`, two independent halves, its
    own relMSE estimated from them) with ``--reference-integrator`` for ``--reference-time``
    seconds; the runs are :func:`bsblc_mi.compare.compare` (compilation excluded, repeats
    interleaved over the methods, ``--time`` seconds per method and repeat). Reported: relMSE,
    trimmed relMSE, spp, the ratios bslc/lvc and bslc/path, the same ratios after subtracting the
    reference's estimated relMSE from each method (the measured relMSE of a method is its own plus
    the reference's), and each method's mean image value over the reference's (a bias check).
``stats`` -- the culling statistics: the ``last_stats`` that ``bslc_bpt`` accumulated over the
    reference's passes (when the reference is bslc_bpt) or over ``--stats-passes`` passes:
    eligible vertices, candidates and accepted connections per eligible vertex, the adapted ``c``,
    and the share of the render time spent in the culling pass (``culling_s / render_s``).
``scaling`` -- the culling pass against the cache size, with the real eye lobes of glossy_caustic
    (captured from a bslc_bpt pass at ``--scaling-res`` by wrapping ``find_candidates`` on the
    instance) and real cache vertices (lvc_bpt light subpaths traced in chunks into a
    :class:`bsblc_mi.vertex_cache.VertexCache`, then the first ``n`` of them for each
    ``--sizes``). ``c`` is scaled as ``c_pass * n_pass / n`` so that the expected number of
    candidates per eye vertex stays the same, and the cost should grow like ``log n`` plus the
    candidates. Build and traversal (``bsblc_mi.light_bvh.build_light_bvh`` / ``find_candidates``)
    are timed apart, first call (tracing + compilation) and best steady call.

    python3 benchmarks/bench_bslc.py --parts equal stats --alphas 0.01 --res 64 --time 20
    python3 benchmarks/bench_bslc.py --parts scaling --sizes 1e5 1e6 1e7
    python3 benchmarks/bench_bslc.py --quick                  # smoke test, seconds

Everything is written under ``--out`` (default ``benchmarks/out/bslc``): per alpha a directory
with the reference EXRs and compare's report.json / plots, ``bslc.json`` and ``bslc.md``. The
machine may be shared: only ratios measured in one run, interleaved, are meaningful.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
from typing import Dict, List, Optional

import numpy as np

import drjit as dr
import mitsuba as mi

from _timing import timed  # benchmarks/ is on sys.path when a script runs

HERE = os.path.dirname(os.path.abspath(__file__))
SCENE = os.path.join(HERE, "..", "examples", "scenes", "glossy_caustic.xml")
METHODS = ("path", "lvc_bpt", "bslc_bpt")


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# equal + stats
# ---------------------------------------------------------------------------------------------

def culling_stats(stats: Dict) -> Dict:
    """Per eligible vertex numbers from merged bslc_bpt ``last_stats``."""
    m = max(stats.get("eligible_vertices", 0), 1)
    passes = max(stats.get("passes", 1), 1)
    return {"passes": stats.get("passes"), "eligible_vertices": stats.get("eligible_vertices", 0),
            "eligible_per_pass": stats.get("eligible_vertices", 0) / passes,
            "candidates_per_eligible": stats.get("candidates", 0) / m,
            "accepted_per_eligible": stats.get("accepted", 0) / m,
            "acceptance": stats.get("accepted", 0) / max(stats.get("candidates", 0), 1),
            "cache_vertices_per_pass": stats.get("cache_vertices", 0) / passes,
            "bslc_c": stats.get("bslc_c"),
            "culling_s": stats.get("culling_s", 0.0), "render_s": stats.get("render_s", 0.0),
            "culling_share": stats.get("culling_s", 0.0) / max(stats.get("render_s", 0.0), 1e-12),
            "culling_us_per_eligible": 1e6 * stats.get("culling_s", 0.0) / m}


def run_alpha(alpha: float, args) -> Dict:
    from bsblc_mi.compare import (build_integrator, compare, load_reference, load_scene,
                                  render_reference)
    from bsblc_mi.render import render_progressive

    defines = {"alpha": alpha, "res": args.res}
    out_dir = os.path.join(args.out, f"alpha_{alpha:g}")
    os.makedirs(out_dir, exist_ok=True)
    ref_path = os.path.join(out_dir, "reference.exr")
    meta_path = os.path.join(out_dir, "reference.json")
    settings = {"defines": {k: str(v) for k, v in defines.items()},
                "integrator": args.reference_integrator, "time": args.reference_time,
                "seed": args.seed}
    result: Dict = {"alpha": alpha, "res": args.res, "reference": {}}
    ref_info = None
    if args.reuse_reference and os.path.isfile(meta_path) and os.path.isfile(ref_path):
        with open(meta_path) as f:
            ref_info = json.load(f)
        if ref_info.get("settings") != settings:
            ref_info = None
    if ref_info is None:
        _log(f"alpha {alpha:g}: reference {args.reference_integrator}, "
             f"{args.reference_time:g} s ...")
        ref = render_reference(SCENE, ref_path, integrator=args.reference_integrator,
                               time_budget=args.reference_time, spp_per_pass=16, seed=args.seed,
                               defines=defines,
                               progress=lambda t: _log(f"alpha {alpha:g}: reference {t}"))
        stats = {}
        if args.reference_integrator.split(":")[0] == "bslc_bpt":
            # Counts and seconds of both halves (render_progressive merged each half's passes).
            for key in set(ref.half_a.stats) | set(ref.half_b.stats):
                a, b = ref.half_a.stats.get(key), ref.half_b.stats.get(key)
                if isinstance(a, (int, float)) and isinstance(b, (int, float)) and \
                        not isinstance(a, bool):
                    avg = key == "bslc_c" or "_per_" in key
                    stats[key] = (a + b) / 2 if avg else a + b
        ref_info = {"settings": settings, "spp": ref.spp, "time_s": ref.time_s,
                    "relmse_estimate": ref.relmse_estimate, "integrator": ref.integrator,
                    "stats": stats}
        with open(meta_path, "w") as f:
            json.dump(ref_info, f, indent=1)
    result["reference"] = {k: ref_info[k] for k in ("spp", "time_s", "relmse_estimate",
                                                   "integrator")}
    result["reference"]["type"] = args.reference_integrator
    ref_image, ref_estimate, _ = load_reference(ref_path)

    if "stats" in args.parts:
        if ref_info.get("stats"):
            result["culling"] = culling_stats(ref_info["stats"])
            result["culling"]["source"] = "reference passes"
        else:
            scene = load_scene(SCENE, defines)
            integ, _ = build_integrator("bslc_bpt", scene)
            r = render_progressive(scene, integ, spp=args.stats_passes, spp_per_pass=1,
                                   seed=12345)
            result["culling"] = culling_stats(r.stats)
            result["culling"]["source"] = f"{args.stats_passes} separate passes"

    if "equal" in args.parts:
        cmp_dir = os.path.join(out_dir, "compare" + args.tag)
        comparison = compare(SCENE, ",".join(args.methods), args.time, ref_path,
                             repeats=args.repeats, seed=args.seed, out_dir=cmp_dir,
                             spp_per_pass=args.spp_per_pass,
                             defines=defines, with_flip=False,
                             progress=lambda t: _log(f"alpha {alpha:g}: {t}"))
        ref_mean = float(np.mean(ref_image[..., :3]))
        methods = {}
        for label, m in comparison.methods.items():
            methods[label] = {
                "spp": m.spp, "time_s": m.time_s, "compile_s": m.compile_s, "pass_s": m.pass_s,
                "relmse": m.relmse, "relmse_std": m.spread("relmse")["std"],
                "relmse_trimmed": m.relmse_trimmed,
                "relmse_trimmed_std": m.spread("relmse_trimmed")["std"],
                "relmse_runs": [r.relmse for r in m.runs],
                "relmse_minus_ref": m.relmse - (ref_estimate or 0.0),
                "mean_over_reference": float(np.mean(m.image[..., :3])) / ref_mean,
            }
        result["methods"] = methods
        result["compare_dir"] = cmp_dir
    return result


def _ratio(a: Optional[float], b: Optional[float]) -> float:
    return a / b if a is not None and b not in (None, 0) and b > 0 else float("nan")


def equal_markdown(results: List[Dict], args) -> str:
    lines = [f"glossy_caustic.xml, {args.res}x{args.res}, {args.time:g} s per method and repeat, "
             f"{args.spp_per_pass} spp per mi.render call, "
             f"{args.repeats} repeats interleaved over the methods (mean ± std), compilation "
             "excluded; relMSE with epsilon 0.01, trimmed = worst 0.1 % of pixels dropped; "
             "`-ref` = minus the reference's own estimated relMSE; mean/ref = mean pixel value "
             "of the first repeat over the reference's.", ""]
    lines[0] += (" `warm-up ms` = the second warm-up pass (compiled; its pass seeds may have "
                 "compiled kernels on disk already), `run ms` = run time / passes in the timed "
                 "runs.")
    lines += ["| alpha | reference | method | spp | warm-up ms / pass | run ms / pass | relMSE | "
              "relMSE trimmed | relMSE-ref | mean/ref |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        if "methods" not in r:
            continue
        ref = r["reference"]
        ref_text = (f"{ref['type']} {ref['spp']} spp, {ref['time_s']:.0f} s, "
                    f"relMSE≈{ref['relmse_estimate']:.2g}")
        for label, m in r["methods"].items():
            run_ms = 1e3 * m["time_s"] * args.spp_per_pass / max(m["spp"], 1)
            lines.append(f"| {r['alpha']:g} | {ref_text} | `{label}` | {m['spp']:.0f} | "
                         f"{1e3 * m['pass_s']:.1f} | {run_ms:.1f} | {m['relmse']:.4g} ± {m['relmse_std']:.2g} | "
                         f"{m['relmse_trimmed']:.4g} ± {m['relmse_trimmed_std']:.2g} | "
                         f"{m['relmse_minus_ref']:.4g} | {m['mean_over_reference']:.3f} |")
            ref_text = ""
    lines += ["", "Ratios at equal time (target: bslc/lvc <= 0.25 and bslc/path <= 0.1 on alpha "
              "0.001-0.01):", "",
              "| alpha | bslc/lvc relMSE | bslc/path relMSE | bslc/lvc trimmed | "
              "bslc/path trimmed | bslc/lvc (-ref) | bslc/path (-ref) | targets met |",
              "|---|---|---|---|---|---|---|---|"]
    for r in results:
        ms = r.get("methods", {})
        b, l, p = (ms.get(k) for k in ("bslc_bpt", "lvc_bpt", "path"))
        if not (b and l and p):
            continue
        q = [_ratio(b[k], x[k]) for k in ("relmse", "relmse_trimmed", "relmse_minus_ref")
             for x in (l, p)]
        met = ("yes" if q[0] <= 0.25 and q[1] <= 0.1 else "no") if r["alpha"] <= 0.01 else "(n/a)"
        lines.append(f"| {r['alpha']:g} | {q[0]:.3f} | {q[1]:.3f} | {q[2]:.3f} | {q[3]:.3f} | "
                     f"{q[4]:.3f} | {q[5]:.3f} | {met} |")
    return "\n".join(lines) + "\n"


def stats_markdown(results: List[Dict]) -> str:
    rows = [r for r in results if "culling" in r]
    if not rows:
        return ""
    lines = ["| alpha | source | passes | eligible / pass | cache vertices / pass | candidates / "
             "eligible | accepted / eligible | accepted / candidate | c | culling µs / eligible "
             "| culling_s / render_s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        c = r["culling"]
        lines.append(f"| {r['alpha']:g} | {c['source']} | {c['passes']} | "
                     f"{c['eligible_per_pass']:.0f} | {c['cache_vertices_per_pass']:.0f} | "
                     f"{c['candidates_per_eligible']:.2f} | {c['accepted_per_eligible']:.2f} | "
                     f"{c['acceptance']:.3f} | {c['bslc_c']:.3g} | "
                     f"{c['culling_us_per_eligible']:.1f} | {100 * c['culling_share']:.1f} % |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# scaling
# ---------------------------------------------------------------------------------------------

def capture_lobes(args):
    """Eye lobes, ``c`` and cache size of one bslc_bpt pass (after adaptation passes)."""
    from bsblc_mi.compare import build_integrator, load_scene

    scene = load_scene(SCENE, {"alpha": args.scaling_alpha, "res": args.scaling_res})
    integ, _ = build_integrator("bslc_bpt:culling_backend=drjit", scene)
    captured = {}
    original = integ.find_candidates

    def spy(positions, c, lobes, pass_seed):
        dr.eval(lobes)
        captured.update(lobes=lobes, c=float(c[0]), n=dr.width(positions), seed=pass_seed)
        return original(positions, c, lobes, pass_seed)

    integ.find_candidates = spy
    try:
        for i in range(args.scaling_adapt_passes):  # c adapts from pass to pass
            mi.render(scene, integrator=integ, spp=1, seed=i)
        stats = dict(integ.last_stats)
    finally:
        del integ.find_candidates
    return scene, integ, captured, stats


def cache_positions(scene, integ, total: int, chunk: int, seed: int) -> mi.Point3f:
    """At least ``total`` cache vertex positions of real light subpaths, traced in chunks."""
    from bsblc_mi.emitters import EmitterTable

    sensor = scene.sensors()[0]
    table = EmitterTable(scene)
    wavelengths, _ = integ.pass_wavelengths(sensor, 0.5)
    t = sensor.shutter_open() + 0.5 * sensor.shutter_open_time()
    parts, have, k = [], 0, 0
    while have < total:
        cache = integ.trace_light_paths(scene, table, int(chunk * 1.5) + 1024, chunk, seed + k,
                                        wavelengths, t)
        size = min(cache.finish(), cache.capacity)
        p = cache.vertices.positions(size)
        parts.append(np.stack([p.x.numpy(), p.y.numpy(), p.z.numpy()], axis=1))
        have += size
        k += 1
        del cache
        _log(f"scaling: {have} cache vertices from {k * chunk} light paths")
    allp = np.concatenate(parts)[:total]
    return allp


def run_scaling(args) -> Dict:
    from bsblc_mi import light_bvh as lb

    scene, integ, cap, stats = capture_lobes(args)
    lobes, c_pass, n_pass, seed = cap["lobes"], cap["c"], cap["n"], cap["seed"]
    n_eye = dr.width(lobes.psi)
    _log(f"scaling: {n_eye} eye lobes, c = {c_pass:.4g} at a pass cache of {n_pass}")
    sizes = sorted(int(s) for s in args.sizes)
    allp = cache_positions(scene, integ, sizes[-1], args.scaling_chunk, 777)
    rows = []
    for n in sizes:
        pos = mi.Point3f(*(mi.Float(allp[:n, i].copy()) for i in range(3)))
        c = dr.full(mi.Float, c_pass * n_pass / n, n)
        dr.eval(pos, c)
        tb0, tb, bvh = timed(lambda: lb.build_light_bvh(pos, c, leaf_size=4),
                              args.scaling_repeats)
        tt0, tt, cand = timed(lambda: lb.find_candidates(bvh, lobes, pos, c, seed),
                              args.scaling_repeats)
        st = cand.stats
        row = {"n": n, "depth": bvh.depth, "c": c_pass * n_pass / n, "build_s": tb,
               "build_first_s": tb0, "find_s": tt, "find_first_s": tt0,
               "candidates_per_eye": dr.width(cand.eye) / n_eye,
               "nodes_per_eye": float(dr.mean(mi.Float(st.nodes))[0]),
               "vertices_per_eye": float(dr.mean(mi.Float(st.vertices))[0]),
               "iterations_per_eye": float(dr.mean(mi.Float(st.iterations))[0]),
               "find_us_per_eye": 1e6 * tt / n_eye,
               "total_us_per_eye": 1e6 * (tt + tb) / n_eye}
        rows.append(row)
        _log(f"scaling: n={n}: build {tb * 1e3:.0f} ms, find {tt * 1e3:.0f} ms, "
             f"{row['nodes_per_eye']:.1f} nodes/eye")
        del bvh, cand, pos, c
    return {"eye_vertices": n_eye, "c_pass": c_pass, "n_pass": n_pass,
            "alpha": args.scaling_alpha, "res": args.scaling_res,
            "pass_stats": {k: stats.get(k) for k in ("eligible_vertices", "candidates",
                                                     "accepted", "culling_s", "render_s")},
            "rows": rows}


def scaling_markdown(s: Dict, args) -> str:
    lines = [f"Real eye lobes: {s['eye_vertices']} eligible eye vertices of one bslc_bpt pass "
             f"(glossy_caustic, alpha {s['alpha']:g}, {s['res']}x{s['res']}, after "
             f"{args.scaling_adapt_passes} passes of c adaptation; c = {s['c_pass']:.3g} at the "
             f"pass's {s['n_pass']} cache vertices); real cache vertices from lvc_bpt light "
             f"subpaths; c(n) = c * {s['n_pass']} / n (constant expected candidates); Dr.Jit "
             f"backend, leaf size 4; times: best of {args.scaling_repeats} steady calls (first call in "
             "parentheses).", "",
             "| cache n | BVH depth | build ms | find_candidates ms | µs / eye vertex (find) | "
             "nodes / eye | vertices / eye | iterations / eye | candidates / eye |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in s["rows"]:
        lines.append(f"| {r['n']:.0e} | {r['depth']} | {1e3 * r['build_s']:.0f} "
                     f"({1e3 * r['build_first_s']:.0f}) | {1e3 * r['find_s']:.0f} "
                     f"({1e3 * r['find_first_s']:.0f}) | {r['find_us_per_eye']:.2f} | "
                     f"{r['nodes_per_eye']:.1f} | {r['vertices_per_eye']:.1f} | "
                     f"{r['iterations_per_eye']:.1f} | {r['candidates_per_eye']:.2f} |")
    rows = s["rows"]
    if len(rows) >= 2:
        a, b = rows[0], rows[-1]
        lines += ["", f"From n = {a['n']:.0e} to {b['n']:.0e} (x{b['n'] / a['n']:.0f}, "
                  f"log2 n {math.log2(a['n']):.1f} -> {math.log2(b['n']):.1f}, x"
                  f"{math.log2(b['n']) / math.log2(a['n']):.2f}): nodes per eye vertex x"
                  f"{b['nodes_per_eye'] / max(a['nodes_per_eye'], 1e-9):.2f}, traversal time x"
                  f"{b['find_s'] / max(a['find_s'], 1e-12):.2f}, build time x"
                  f"{b['build_s'] / max(a['build_s'], 1e-12):.2f}."]
    return "\n".join(lines) + "\n"


def patch_opaque_seed() -> None:
    """What-if of the fix proposed for light_bvh._traverse: ``mi.UInt32(seed)`` of a Python int
    is a literal, compiled into the traversal kernels, so every new pass seed compiles them again
    (~300 ms per pass on 2 cores); an opaque seed lets one kernel serve every pass."""
    from bsblc_mi import light_bvh as lb
    original = lb._traverse

    def traverse(bvh, lobes, slots, seed, *rest):
        if isinstance(seed, int):
            seed = dr.opaque(mi.UInt32, seed)
        return original(bvh, lobes, slots, seed, *rest)

    lb._traverse = traverse


# ---------------------------------------------------------------------------------------------

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--parts", nargs="+", default=["equal", "stats", "scaling"],
                    choices=["equal", "stats", "scaling"])
    ap.add_argument("--alphas", nargs="+", type=float, default=[0.001, 0.01, 0.05])
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    ap.add_argument("--time", type=float, default=20.0, help="seconds per method and repeat")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--reference-integrator", default="bslc_bpt")
    ap.add_argument("--reference-time", type=float, default=240.0, help="seconds, both halves")
    ap.add_argument("--reuse-reference", action="store_true",
                    help="reuse OUT/alpha_*/reference.exr when its settings match")
    ap.add_argument("--stats-passes", type=int, default=16)
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e5, 1e6, 1e7])
    ap.add_argument("--scaling-alpha", type=float, default=0.01)
    ap.add_argument("--scaling-res", type=int, default=128)
    ap.add_argument("--scaling-adapt-passes", type=int, default=6)
    ap.add_argument("--scaling-chunk", type=int, default=1 << 22, help="light paths per chunk")
    ap.add_argument("--scaling-repeats", type=int, default=2, help="steady calls timed")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--spp-per-pass", type=int, default=1,
                    help="samples per pixel of each mi.render call of the timed runs")
    ap.add_argument("--patch-opaque-seed", action="store_true",
                    help="what-if, NOT the shipped code: pass the pass seed to the culling "
                         "traversal as an opaque value (in this process only), so that its "
                         "kernels are not recompiled for every pass seed")
    ap.add_argument("--tag", default="", help="suffix of the compare directory")
    ap.add_argument("--from-json", metavar="BSLC.json", nargs="+",
                    help="print the tables of earlier runs' bslc.json files (no rendering)")
    ap.add_argument("--quick", action="store_true", help="smoke test: tiny sizes and times")
    ap.add_argument("--out", default=os.path.join(HERE, "out", "bslc"))
    args = ap.parse_args(argv)
    if args.quick:
        args.res, args.time, args.repeats, args.reference_time = 16, 0.5, 1, 2.0
        args.alphas = args.alphas[:1]
        args.sizes, args.scaling_res, args.scaling_adapt_passes = [1e3, 1e4], 32, 2
        args.scaling_chunk, args.stats_passes = 1 << 15, 2

    if args.from_json:
        for path in args.from_json:
            with open(path) as f:
                raw = json.load(f)
            old = argparse.Namespace(**{**vars(args), **raw["args"]})
            parts = [equal_markdown(raw["alphas"], old) if "equal" in old.parts else "",
                     stats_markdown(raw.get("alphas", [])) if "stats" in old.parts else "",
                     scaling_markdown(raw["scaling"], old) if "scaling" in raw else ""]
            print("\n".join(p for p in parts if p))
        return 0

    mi.set_variant(args.variant)
    import bsblc_mi  # noqa: F401  (registers the integrators)

    if args.patch_opaque_seed:
        patch_opaque_seed()
    os.makedirs(args.out, exist_ok=True)
    head = (f"`benchmarks/bench_bslc.py` on {platform.machine()} ({os.cpu_count()} cores, "
            f"shared), variant `{mi.variant()}`, Mitsuba {mi.__version__}"
            f"{'; WHAT-IF: opaque culling seed patched in' if args.patch_opaque_seed else ''}"
            f"; {args.spp_per_pass} spp per mi.render call in the timed runs.\n")
    sections = [head]
    raw: Dict = {"args": vars(args)}
    md_path = os.path.join(args.out, "bslc.md")

    def flush():
        with open(md_path, "w") as f:
            f.write("\n".join(sections))
        with open(os.path.join(args.out, "bslc.json"), "w") as f:
            json.dump(raw, f, indent=1, default=str)

    if "equal" in args.parts or "stats" in args.parts:
        results = []
        for alpha in args.alphas:
            results.append(run_alpha(alpha, args))
            raw["alphas"] = results
            sections[1:] = []
            if "equal" in args.parts:
                sections.append(equal_markdown(results, args))
            if "stats" in args.parts:
                sections.append(stats_markdown(results))
            flush()
            print(sections[-1] if "stats" not in args.parts else "\n".join(sections[1:]),
                  flush=True)
    if "scaling" in args.parts:
        raw["scaling"] = run_scaling(args)
        sections.append(scaling_markdown(raw["scaling"], args))
        flush()
        print(sections[-1], flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
