"""The light vertex cache (vertex_cache.py): packed records, append order, overflow."""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from bsblc_mi.vertex_cache import (LightVertices, LightVerticesWithDerivatives, VertexCache,
                                   bytes_per_vertex, pack, unpack)

LAYOUTS = [LightVertices, LightVerticesWithDerivatives]


def random_vertices(n: int, rng: np.random.Generator, layout=LightVertices) -> LightVertices:
    """Vertices with random field values; integer fields include bit patterns that are NaNs as
    float32 (a float round trip that canonicalised NaNs would change them)."""
    def f():
        return mi.Float(rng.standard_normal(n).astype(np.float32))

    def u():
        bits = rng.integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32)
        bits[: n // 4] = 0x7F800001  # a signalling-NaN bit pattern
        return mi.UInt32(bits)

    def value(tp):
        if dr.is_integral_v(tp):
            return u()
        if tp is mi.Spectrum:
            return mi.Spectrum(f()) * mi.Spectrum(1.0)
        return f() if dr.depth_v(tp) == 1 else tp(*[f() for _ in range(dr.size_v(tp))])

    return layout(**{name: value(tp) for name, tp in layout.DRJIT_STRUCT.items()})


def fields(v: LightVertices) -> dict:
    """Every field as raw 32-bit words (numpy), for exact comparisons."""
    out = {}
    for name, tp in type(v).DRJIT_STRUCT.items():
        a = np.atleast_2d(np.asarray(getattr(v, name)))
        out[name] = a.view(np.uint32) if a.dtype == np.float32 else a.astype(np.uint32)
    return out


@pytest.mark.parametrize("layout", LAYOUTS)
def test_pack_unpack_round_trip_is_bit_exact(layout):
    v = random_vertices(1000, np.random.default_rng(1), layout)
    packets = pack(v)
    # 26 (RGB) or 27 words padded to 28; with derivatives 32 or 33, padded to 32 or 36
    expected = {LightVertices: 112, LightVerticesWithDerivatives: 144 if mi.is_spectral else 128}
    assert len(packets) * 16 == bytes_per_vertex(layout) == expected[layout]
    back, ref = fields(unpack(packets, layout)), fields(v)
    assert set(ref) == set(layout.DRJIT_STRUCT)
    for name in ref:
        assert np.array_equal(back[name], ref[name]), name


@pytest.mark.parametrize("layout", LAYOUTS)
def test_gather_in_a_symbolic_loop_reads_the_layout(layout):
    """A cache's vertices read inside a symbolic loop, where Dr.Jit rebuilds the PyTree from its
    type and fields: a layout kept as an instance attribute fell back to the default there and
    read every record with the wrong stride (garbage, and a crash in the renderer)."""
    cache = VertexCache(256, layout=layout)
    v = random_vertices(100, np.random.default_rng(6), layout)
    cache.append(v, dr.full(mi.Bool, True, 100), dr.arange(mi.UInt32, 100))
    assert cache.finish() == 100

    @dr.syntax
    def summed_x(vertices):
        lane = dr.arange(mi.UInt32, 1000)
        k, total = mi.UInt32(0), mi.Float(0.0)
        while k < lane % 5:
            total += vertices.gather((lane * 7 + k) % 100).p.x
            k += 1
        return total

    x = np.asarray(v.p.x, dtype=np.float64)
    expected = sum(x[(lane * 7 + k) % 100] for lane in range(1000) for k in range(lane % 5))
    assert float(dr.sum(summed_x(cache.vertices))[0]) == pytest.approx(expected, rel=1e-5)


def test_derivatives_are_stored_and_restored():
    """The derivatives layout keeps a surface interaction's dp_du and dp_dv (bump and normal
    maps read them); the default layout leaves them zero."""
    si = dr.zeros(mi.SurfaceInteraction3f, 3)
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    si.dp_du, si.dp_dv = mi.Vector3f(1, 2, 3), mi.Vector3f(-4, 5, 0.5)
    for layout, du in ((LightVerticesWithDerivatives, [1, 2, 3]), (LightVertices, [0, 0, 0])):
        v = layout.from_interaction(si, mi.Spectrum(1.0), mi.UInt32(1), mi.Float(0),
                                    mi.Float(0), mi.Float(1))
        back = v.interaction(si.wavelengths, mi.Float(0)).dp_du
        assert np.allclose(np.asarray(back)[:, 0], du)


def test_append_finish_gather_in_key_order():
    """Appends of several iterations (path lengths), in any slot order: after ``finish`` the
    i-th vertex is the i-th in key order, here (path length, light path) as the light pass
    uses, whatever the slots were; ``count_below`` gives the length of each key prefix."""
    rng = np.random.default_rng(2)
    n_paths, lengths = 300, 4
    cache = VertexCache(2048)
    expected = []
    for length in range(1, lengths + 1):
        v = random_vertices(n_paths, rng)
        v.path_length = dr.full(mi.UInt32, length, n_paths)
        keep = rng.random(n_paths) < 0.7  # some paths end early or store nothing
        lanes = dr.arange(mi.UInt32, n_paths)
        cache.append(v, mi.Bool(keep), (length - 1) * n_paths + lanes)
        for lane in np.flatnonzero(keep):
            expected.append((length, lane, float(np.asarray(v.p.x)[lane])))
    size = cache.finish()
    expected.sort()
    assert size == len(expected)
    got = cache.vertices.gather(dr.arange(mi.UInt32, size))
    assert np.array_equal(np.asarray(got.path_length), [e[0] for e in expected])
    assert np.array_equal(np.asarray(got.p.x), np.float32([e[2] for e in expected]))
    bounds = np.array([0, n_paths, 2 * n_paths + 7, 4 * n_paths, 2**32 - 1], dtype=np.uint32)
    keys = np.array([(e[0] - 1) * n_paths + e[1] for e in expected])
    counts = np.asarray(cache.count_below(mi.UInt32(bounds)))
    assert np.array_equal(counts, [(keys < b).sum() for b in bounds])


def test_64_bit_keys():
    """Keys past 2^32 (many light paths times many length classes) sort as 64-bit keys."""
    cache = VertexCache(64, key_type=mi.UInt64)
    v = random_vertices(40, np.random.default_rng(4))
    keys = np.random.default_rng(5).integers(0, 2**40, 40, dtype=np.uint64)
    cache.append(v, dr.full(mi.Bool, True, 40), mi.UInt64(keys))
    assert cache.finish() == 40
    got = cache.vertices.gather(dr.arange(mi.UInt32, 40))
    assert np.array_equal(np.asarray(got.p.x), np.asarray(v.p.x)[np.argsort(keys, kind="stable")])
    bound = np.uint64(np.sort(keys)[17])
    assert int(cache.count_below(mi.UInt64([bound]))[0]) == 17


def test_overflow_is_counted_not_written():
    cache = VertexCache(16)
    v = random_vertices(100, np.random.default_rng(3))
    cache.append(v, dr.full(mi.Bool, True, 100), dr.arange(mi.UInt32, 100))
    assert cache.finish() == 100  # > capacity: the caller traces again with a larger cache
    assert dr.width(cache.vertices.data) == 16 * bytes_per_vertex() // 4
