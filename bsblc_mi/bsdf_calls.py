"""The BSDF queries of a vertex, each set made as one dynamic dispatch.

A call through a ``BSDFPtr`` is a dynamic dispatch: every SIMD packet (LLVM) or warp (CUDA) calls
each distinct BSDF among its lanes, its arguments and results passed through memory. The
connections (BPT's most frequent event) need a BSDF's value and its density in both directions at
each end, and a subpath's scatter the sample and its reverse density; made separately, these are
four and two dispatches. ``drjit.dispatch`` runs a Python function once per distinct BSDF with
the concrete instance, so the queries of one vertex share one dispatch ("merge them into a single
and potentially significantly faster use of drjit.dispatch()", Dr.Jit's documentation of
``dispatch``). The values are the same as the separate calls' (the same instance methods).

Directions are local (the interaction's shading frame), as in Mitsuba's BSDF interface. The
density of the reverse direction, "sampling ``si.wi`` when arriving from ``wo``", is
``pdf`` with the pair swapped (MITSUBA_NOTES.md, reverse densities).
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi


def with_wi(si: mi.SurfaceInteraction3f, wi: mi.Vector3f) -> mi.SurfaceInteraction3f:
    """``si`` arriving from ``wi`` (local) instead: a copy, the caller's interaction is left
    alone."""
    si_rev = mi.SurfaceInteraction3f(si)
    si_rev.wi = wi
    return si_rev


def reverse_pdf(bsdf: mi.BSDFPtr, ctx: mi.BSDFContext, si: mi.SurfaceInteraction3f,
                wo: mi.Vector3f, active: mi.Bool) -> mi.Float:
    """The density of sampling ``si.wi`` when arriving from ``wo``, alone."""
    return bsdf.pdf(ctx, with_wi(si, wo), si.wi, active)


def eval_pdf_both_ways(bsdf: mi.BSDFPtr, ctx: mi.BSDFContext, si: mi.SurfaceInteraction3f,
                       wo: mi.Vector3f, active: mi.Bool, ctx_reverse: mi.BSDFContext = None):
    """``f(si.wi -> wo) cos``, the density of ``wo`` from ``si.wi`` and the density of ``si.wi``
    from ``wo`` (``ctx_reverse``, default ``ctx``), in one dispatch."""
    ctx_reverse = ctx if ctx_reverse is None else ctx_reverse

    def queries(b, si, wo, active):
        if b is None:  # lanes without a BSDF: zeros, as a method call through a null pointer
            return mi.Spectrum(0.0), mi.Float(0.0), mi.Float(0.0)
        value, pdf = b.eval_pdf(ctx, si, wo, active)
        return value, pdf, b.pdf(ctx_reverse, with_wi(si, wo), si.wi, active)

    return dr.dispatch(bsdf, queries, si, wo, active)


def sample_with_reverse_pdf(bsdf: mi.BSDFPtr, ctx: mi.BSDFContext, si: mi.SurfaceInteraction3f,
                            sample1: mi.Float, sample2: mi.Point2f, active: mi.Bool):
    """``bsdf.sample`` and the density of sampling ``si.wi`` from the sampled direction, in one
    dispatch. Returns (BSDFSample3f, weight, reverse density)."""

    def queries(b, si, sample1, sample2, active):
        if b is None:  # (as above)
            return dr.zeros(mi.BSDFSample3f), mi.Spectrum(0.0), mi.Float(0.0)
        bs, weight = b.sample(ctx, si, sample1, sample2, active)
        return bs, weight, b.pdf(ctx, with_wi(si, bs.wo), si.wi, active)

    return dr.dispatch(bsdf, queries, si, sample1, sample2, active)
