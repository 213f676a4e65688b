"""Benchmark of the Dr.Jit light-vertex BVH build and the culling traversal [ALGORITHM.md 8].

Scene: cache vertices uniformly on three planes of the unit box (floor, back wall, left wall), eye
vertices on the right wall (x = 1, GGX alpha 0.01 by default) seen from a camera in front of the
box. A global ``c`` is calibrated so that each eye vertex has about ``--target`` expected
candidates whatever the cache size (``c`` scales as 1 / n), so the cost should grow like
``log n`` plus the candidates.

Each phase is separated by ``dr.eval`` + ``dr.sync_thread``; the first call of a phase includes
tracing and kernel compilation (or a kernel-cache load), the steady time is the best of the
repeats. Prints a markdown table.

    python3 benchmarks/bench_culling.py --sizes 1e5 1e6 1e7 --eyes 65536
"""
from __future__ import annotations

import argparse

import drjit as dr
import mitsuba as mi

from _timing import timed  # benchmarks/ is on sys.path when a script runs


def make_cache(n: int, seed: int = 0):
    """n points uniformly on the floor, back and left walls of the unit box."""
    rng = dr.rng(seed)
    a, b, u = (rng.random(mi.Float, n) for _ in range(3))
    plane = dr.minimum(mi.UInt32(u * 3.0), 2)
    x = dr.select(plane == 2, 0.0, a)
    y = dr.select(plane == 1, 1.0, dr.select(plane == 2, a, b))
    z = dr.select(plane == 0, 0.0, b)
    return mi.Point3f(x, y, z)


def make_eyes(m: int, alpha: float, seed: int = 1):
    from bsblc_mi.lobe import EyeLobe
    rng = dr.rng(seed)
    u0, u1 = rng.random(mi.Float, m), rng.random(mi.Float, m)
    z = mi.Point3f(1.0, 0.05 + 0.9 * u0, 0.05 + 0.9 * u1)
    n = mi.Vector3f(-1.0, 0.0, 0.0) + dr.zeros(mi.Vector3f, m)
    cam = mi.Point3f(0.5, -1.5, 0.6)
    wp = dr.normalize(cam - z)
    return EyeLobe.create(z, n, wp, dr.full(mi.Float, alpha, m))


def run(sizes, n_eye, alpha, target, leaf_size, repeats, emit_modes):
    from bsblc_mi import light_bvh as lb

    lobes = make_eyes(n_eye, alpha)
    dr.eval(lobes)
    # Calibrate c at the smallest size on a few eye vertices (candidates ~ linear in c).
    n0 = int(sizes[0])
    pos0 = make_cache(n0)
    c0 = dr.full(mi.Float, 1.0 / n0, n0)
    probe = dr.gather(type(lobes), lobes, dr.arange(mi.UInt32, min(n_eye, 1024)))
    cand = lb.find_candidates(lb.build_light_bvh(pos0, c0, leaf_size), probe, pos0, c0, seed=0)
    per_eye = max(dr.width(cand.eye) / dr.width(probe.psi), 1e-3)
    scale_c = target / per_eye  # c_i = scale_c / n

    rows = []
    for n in (int(s) for s in sizes):
        pos = make_cache(n)
        c = dr.full(mi.Float, scale_c / n, n)
        dr.eval(pos, c)
        t_b0, t_b, bvh = timed(lambda: lb.build_light_bvh(pos, c, leaf_size), repeats)
        for emit in emit_modes:
            slots = lb.slot_packets(bvh, pos, c)

            def traverse():
                if emit == "count":
                    stats, _ = lb._traverse(bvh, lobes, slots, 7, 0, True, "bound",
                                            lb._CountSink())
                    total = int(dr.sum(stats.candidates)[0])
                    sink = lb._BufferSink(total, leaf_size, dr.prefix_sum(stats.candidates))
                else:
                    sink = lb._BufferSink(16 * n_eye, leaf_size)
                stats, _ = lb._traverse(bvh, lobes, slots, 7, 0, True, "bound", sink)
                dr.eval(stats, sink.eye, sink.light, sink.xi, sink.counter)
                return stats, sink

            t_t0, t_t, (stats, sink) = timed(traverse, repeats)
            used = (int(sink.counter[0]) * leaf_size if emit == "inc"
                    else int(dr.sum(stats.candidates)[0]))
            t_s0, t_s, _ = timed(lambda: lb._sorted(*sink.compact(used), n_eye, n), repeats)
            rows.append(dict(
                n=n, emit=emit, depth=bvh.depth, build=t_b, build0=t_b0, trav=t_t, trav0=t_t0,
                sort=t_s, sort0=t_s0, rate=n_eye / t_t,
                nodes=dr.mean(mi.Float(stats.nodes))[0],
                verts=dr.mean(mi.Float(stats.vertices))[0],
                cand=dr.mean(mi.Float(stats.candidates))[0],
                iters=dr.mean(mi.Float(stats.iterations))[0]))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e5, 1e6, 1e7])
    ap.add_argument("--eyes", type=int, default=65536)
    ap.add_argument("--alpha", type=float, default=0.01)
    ap.add_argument("--target", type=float, default=10.0, help="candidates per eye vertex")
    ap.add_argument("--leaf-size", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--emit", nargs="+", default=["inc", "count"], choices=["inc", "count"])
    args = ap.parse_args()
    mi.set_variant(args.variant)
    rows = run(args.sizes, args.eyes, args.alpha, args.target, args.leaf_size, args.repeats,
               args.emit)
    print(f"variant {args.variant}, {args.eyes} eye vertices, alpha {args.alpha}, "
          f"leaf size {args.leaf_size}; times in ms, steady (first call)\n")
    print("| cache n | emit | depth | build | traversal | compact+sort | eye vertices/s | nodes/eye "
          "| vertices/eye | candidates/eye | iterations/eye |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['n']:.0e} | {r['emit']} | {r['depth']} | {1e3 * r['build']:.0f} "
              f"({1e3 * r['build0']:.0f}) | {1e3 * r['trav']:.0f} ({1e3 * r['trav0']:.0f}) | "
              f"{1e3 * r['sort']:.1f} ({1e3 * r['sort0']:.1f}) | {r['rate']:.3g} | "
              f"{r['nodes']:.1f} | {r['verts']:.1f} | {r['cand']:.2f} | {r['iters']:.1f} |")


if __name__ == "__main__":
    main()
