"""The merged BSDF queries (bsdf_calls.py) give what the separate calls give, lane by lane, for
lanes holding different BSDFs (one dispatch calls each), null BSDFs and masked lanes."""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from bsblc_mi.bsdf_calls import eval_pdf_both_ways, reverse_pdf, sample_with_reverse_pdf

BSDFS = [
    {"type": "diffuse"},
    {"type": "roughdielectric", "alpha": 0.3},
    {"type": "dielectric", "int_ior": 1.5},
    {"type": "roughplastic", "alpha": 0.2},
    {"type": "principled", "roughness": 0.4, "metallic": 0.3, "spec_trans": 0.5},
    {"type": "twosided", "bsdf": {"type": "roughconductor", "alpha": 0.2}},
    {"type": "blendbsdf", "weight": 0.4, "bsdf_0": {"type": "conductor"},
     "bsdf_1": {"type": "roughdielectric", "alpha": 0.1}},
    {"type": "roughconductor", "alpha_u": 0.05, "alpha_v": 0.4},
]
N = 8192


@pytest.fixture(scope="module")
def lanes():
    """Interactions with random directions on both sides, a BSDF per lane drawn from BSDFS or
    null, and a mask; the instances last (a pointer array does not keep its objects alive)."""
    instances = [mi.load_dict(b) for b in BSDFS]
    rng = mi.PCG32(N, 11)

    def direction():
        return dr.normalize(mi.Vector3f(*[rng.next_float32() * 2 - 1 for _ in range(3)]))

    which = mi.UInt32(dr.minimum(rng.next_float32() * (len(instances) + 1), len(instances)))
    bsdf = dr.zeros(mi.BSDFPtr, N)
    for i, b in enumerate(instances):  # index len(instances): a null BSDF
        bsdf = dr.select(which == i, mi.BSDFPtr(b), bsdf)
    si = dr.zeros(mi.SurfaceInteraction3f, N)
    si.n = mi.Normal3f(dr.normalize(mi.Vector3f(0.1, 0, 1)))
    si.sh_frame = mi.Frame3f(dr.normalize(mi.Vector3f(0, 0.1, 1)))
    si.t = 1.0
    if mi.is_spectral:
        si.wavelengths = dr.full(mi.Spectrum, 550.0, N)
    si.wi = si.to_local(direction())
    wo = si.to_local(direction())
    active = rng.next_float32() < 0.9
    samples = rng.next_float32(), mi.Point2f(rng.next_float32(), rng.next_float32())
    return bsdf, si, wo, active, samples, np.asarray(which) == len(instances), instances


def close(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and np.allclose(a, b, rtol=1e-6, atol=1e-9, equal_nan=True)


@pytest.mark.parametrize("mode", ["Radiance", "Importance"])
def test_eval_pdf_both_ways_equals_the_separate_calls(lanes, mode):
    bsdf, si, wo, active, _, null, _ = lanes
    ctx = mi.BSDFContext(getattr(mi.TransportMode, mode))
    other = mi.BSDFContext(mi.TransportMode.Importance)
    for ctx_reverse in (None, other):
        value, pdf, pdf_reverse = eval_pdf_both_ways(bsdf, ctx, si, wo, active, ctx_reverse)
        value_1, pdf_1 = bsdf.eval_pdf(ctx, si, wo, active)
        pdf_reverse_1 = reverse_pdf(bsdf, ctx if ctx_reverse is None else ctx_reverse, si, wo,
                                    active)
        assert close(value, value_1) and close(pdf, pdf_1) and close(pdf_reverse, pdf_reverse_1)
        off = ~np.asarray(active) | null
        assert (np.asarray(pdf_reverse) > 0).sum() > N // 8  # (the test sees values)
        assert not np.asarray(pdf_reverse)[off].any() and not np.asarray(value)[..., off].any()


def test_sample_with_reverse_pdf_equals_the_separate_calls(lanes):
    bsdf, si, _, active, (sample1, sample2), null, _ = lanes
    ctx = mi.BSDFContext(mi.TransportMode.Importance)
    bs, weight, pdf_reverse = sample_with_reverse_pdf(bsdf, ctx, si, sample1, sample2, active)
    bs_1, weight_1 = bsdf.sample(ctx, si, sample1, sample2, active)
    for name in ("wo", "pdf", "eta", "sampled_type", "sampled_component"):
        assert close(getattr(bs, name), getattr(bs_1, name)), name
    assert close(weight, weight_1)
    assert close(pdf_reverse, reverse_pdf(bsdf, ctx, si, bs_1.wo, active))
    delta = np.asarray(mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)) & np.asarray(bs.pdf > 0)
    assert delta.any() and (np.asarray(pdf_reverse) > 0).sum() > N // 8
