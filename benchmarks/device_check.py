"""The checks to run where a GPU is lent: one short script (a few minutes) for a CUDA variant.

Usage: ``python3 benchmarks/device_check.py [--variant cuda_ad_rgb] [--res 64]``. It exits 1 if
a check fails and prints one line per check. Run with ``--variant llvm_ad_rgb`` to try it on the
CPU. Checks, on the example scenes:

- the device's ``lvc_bpt`` and ``bslc_bpt`` agree with the same integrators on the CPU
  (``llvm_ad_rgb``, the variant the test suite validates): the whole-image mean and 4x4 block
  means, each within 5 standard errors of the difference, estimated from independent replicas,
  after clamping every pixel at 20x its median over the replicas of both (the same estimator
  has the same distribution on both backends, so the clamped means have the same expectation;
  unclamped, glossy_caustic's rare bright samples, up to 1000x a pixel's mean, decide);
- the device's ``lvc_bpt`` agrees with Mitsuba's ``path`` (``ptracer`` for point_light) on the
  device, unclamped (different estimators), where that reference is not too noisy (not on
  glossy_caustic, whose caustic ``path`` barely samples). These are checks that the device
  computes the same estimator, not proofs of unbiasedness: that is the test suite's job;
- the same seed gives the same image twice (a box filter; wider filters and ``st_images``'
  light-tracing images add by atomics on the GPU, in either order);
- frozen and traced kernels give the same image;
- no kernel is compiled again in a later pass (``dr.JitFlag.KernelHistory``);
- the pass cost against ``path`` (printed, not checked).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

import mitsuba as mi
import drjit as dr

SCENES = os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir, "examples",
                      "scenes")
#: (scene, Mitsuba reference integrator on the device or None, max_depth)
CASES = [("cornell_box", "path", 6), ("glass_ggx", "path", 6), ("point_light", "ptracer", 6),
         ("glossy_caustic", None, 8)]
REPLICAS, SPP = 8, 16
CPU_VARIANT = "llvm_ad_rgb"


def renders(scene, integrator: dict, spp: int, seeds) -> list:
    """Images of one integrator instance (its kernels recorded once) for each seed."""
    it = mi.load_dict(integrator)
    return [np.asarray(mi.render(scene, integrator=it, spp=spp, seed=seed),
                       dtype=np.float64)[..., :3] for seed in seeds]


def block_means(image: np.ndarray, blocks: int = 4) -> np.ndarray:
    h, w = image.shape[0] // blocks, image.shape[1] // blocks
    return image[:h * blocks, :w * blocks].reshape(blocks, h, blocks, w, 3).mean(axis=(1, 3, 4))


def agree(test: list, ref: list, clamp: bool) -> tuple:
    """(worst |z| over the whole image and its blocks, whole-image relative difference)."""
    test, ref = np.stack(test), np.stack(ref)
    if clamp:
        cap = 20.0 * np.median(np.concatenate([test, ref]), axis=0) + 1e-6
        test, ref = np.minimum(test, cap), np.minimum(ref, cap)
    a = np.stack([np.r_[im.mean(), block_means(im).ravel()] for im in test])
    b = np.stack([np.r_[im.mean(), block_means(im).ravel()] for im in ref])
    se = np.sqrt(a.var(0, ddof=1) / len(a) + b.var(0, ddof=1) / len(b))
    z = np.abs(a.mean(0) - b.mean(0)) / np.maximum(se, 1e-12)
    return float(z.max()), float(a[:, 0].mean() / b[:, 0].mean() - 1)


def pass_ms(scene, integrator: dict, passes: int = 10) -> float:
    it = mi.load_dict(integrator)
    mi.render(scene, integrator=it, spp=1, seed=0)
    times = []
    for i in range(passes):
        dr.sync_thread()
        t0 = time.perf_counter()
        mi.render(scene, integrator=it, spp=1, seed=1 + i)
        dr.sync_thread()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def kernels_compiled_later(scene, integrator: dict) -> int:
    """JIT kernels compiled in passes 4 to 6 (the flag is on from the first pass: Dr.Jit's flags
    are part of a frozen function's key; tests/test_kernel_reuse.py allows one, a new size
    class of the cache)."""
    it = mi.load_dict(integrator)
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        for seed in range(3):
            dr.eval(mi.render(scene, integrator=it, spp=1, seed=seed))
        dr.kernel_history()
        compiled = 0
        for seed in range(3, 6):
            dr.eval(mi.render(scene, integrator=it, spp=1, seed=seed))
            compiled += sum(1 for k in dr.kernel_history()
                            if k["type"] == dr.KernelType.JIT and not k.get("cache_hit", True))
    return compiled


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", default="cuda_ad_rgb")
    parser.add_argument("--res", type=int, default=64)
    args = parser.parse_args()
    mi.set_variant(args.variant)
    import bsblc_mi  # noqa: F401  (registers the integrators)

    failures = []

    def check(ok: bool, text: str) -> None:
        print(("ok   " if ok else "FAIL ") + text, flush=True)
        if not ok:
            failures.append(text)

    print(f"device check: {args.variant}, {args.res}x{args.res}, Mitsuba {mi.__version__}, "
          f"Dr.Jit {dr.__version__}", flush=True)
    for name, ref_name, depth in CASES:
        path = os.path.join(SCENES, name + ".xml")
        methods = {m: {"type": m, "max_depth": depth} for m in ("lvc_bpt", "bslc_bpt")}
        mi.set_variant(CPU_VARIANT)
        cpu_scene = mi.load_file(path, res=args.res)
        cpu = {m: renders(cpu_scene, d, SPP, range(3000, 3000 + REPLICAS))
               for m, d in methods.items()}
        mi.set_variant(args.variant)
        scene = mi.load_file(path, res=args.res)
        for m, d in methods.items():
            images = renders(scene, d, SPP, range(2000, 2000 + REPLICAS))
            z, rel = agree(images, cpu[m], clamp=True)
            check(z < 5.0, f"{name} {m} vs {m} on {CPU_VARIANT} (clamped): worst |z| {z:.2f} "
                  f"over the image and 16 blocks, whole-image difference {rel:+.2%}")
            if ref_name and m == "lvc_bpt":
                ref = {"type": ref_name, "max_depth": depth}
                refs = renders(scene, ref, 4 * SPP, range(1000, 1000 + REPLICAS))
                z, rel = agree(images, refs, clamp=False)
                check(z < 5.0, f"{name} {m} vs {ref_name}: worst |z| {z:.2f} over the image "
                      f"and 16 blocks, whole-image difference {rel:+.2%}")
        lvc = methods["lvc_bpt"]
        first, second = renders(scene, lvc, 2, [7, 7])
        check(np.array_equal(first, second), f"{name} lvc_bpt same seed, same image")
        with dr.scoped_set_flag(dr.JitFlag.KernelFreezing, False):
            traced, = renders(scene, lvc, 2, [7])
        check(np.array_equal(first, traced), f"{name} lvc_bpt frozen = traced")
        compiled = kernels_compiled_later(scene, lvc)
        check(compiled <= 1, f"{name} lvc_bpt kernels compiled in later passes: {compiled}")
        lvc_ms, path_ms = pass_ms(scene, lvc), pass_ms(scene, {"type": "path", "max_depth": depth})
        print(f"info {name}: lvc_bpt {lvc_ms:.2f} ms / pass, path {path_ms:.2f} ms, ratio "
              f"{lvc_ms / path_ms:.2f}", flush=True)
    print(f"{len(failures)} check(s) failed" if failures else "all checks passed", flush=True)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
