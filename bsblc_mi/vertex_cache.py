"""The light vertex cache (LVC): every non-delta vertex of a pass's light subpaths.

A vertex is a record (``LightVertices``) that is enough to evaluate its BSDF again (position,
geometric normal, shading frame as normal + tangent, uv, local incident direction, shape and
primitive ids) plus its bidirectional state: throughput ``beta``, path length, the distance to the
previous vertex, and the MIS sums ``dVCM``, ``dVC`` (mis.py). Wavelengths are shared by every
path of a pass (see lvc_bpt.py), so they are not stored.

Size per vertex (32-bit words): p 3, n 3, shading normal 3, tangent 3, uv 2, wi 3, shape 1,
prim 1, path length 1, dVCM 1, dVC 1, previous distance 1, beta 3 (RGB) or 4 (spectral): 26 or 27
words, stored packed in 28 words = 112 bytes (``VertexCache``; ``bytes_per_vertex()``).

Scenes with bump or normal maps use the layout ``LightVerticesWithDerivatives``, which also
stores the uv derivatives ``dp_du``, ``dp_dv`` those BSDFs perturb the shading frame with: 32 or
33 words, 128 bytes (RGB) or 144 bytes (spectral). Other scenes do not pay for them.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

from .search import lower_bound


class LightVertices:
    """Structure of arrays of light vertices (a Dr.Jit PyTree)."""

    DRJIT_STRUCT = {
        "p": mi.Point3f,
        "n": mi.Normal3f,
        "sh_n": mi.Normal3f,
        "sh_s": mi.Vector3f,
        "uv": mi.Point2f,
        "wi": mi.Vector3f,
        "shape": mi.UInt32,
        "prim_index": mi.UInt32,
        "path_length": mi.UInt32,
        "dVCM": mi.Float,
        "dVC": mi.Float,
        "beta": mi.Spectrum,
        "prev_dist": mi.Float,
    }

    def __init__(self, **fields):
        for name in self.DRJIT_STRUCT:
            setattr(self, name, fields.pop(name, None))
        if fields:
            raise TypeError(f"{type(self).__name__}: unknown fields {sorted(fields)}")

    @classmethod
    def from_interaction(cls, si: mi.SurfaceInteraction3f, beta: mi.Spectrum,
                         path_length: mi.UInt32, dVCM: mi.Float, dVC: mi.Float,
                         prev_dist: mi.Float) -> "LightVertices":
        """``prev_dist`` is the distance to the previous subpath vertex (along ``si.wi``)."""
        v = cls(p=si.p, n=si.n, sh_n=si.sh_frame.n, sh_s=si.sh_frame.s, uv=si.uv, wi=si.wi,
                shape=dr.reinterpret_array(mi.UInt32, si.shape), prim_index=si.prim_index,
                path_length=path_length, dVCM=dVCM, dVC=dVC, beta=beta, prev_dist=prev_dist)
        v.store_derivatives(si)
        return v

    def store_derivatives(self, si: mi.SurfaceInteraction3f) -> None:
        """The uv derivatives of ``si`` where the layout has them (this one does not)."""

    def previous_vertex(self) -> mi.Point3f:
        """Position of the previous subpath vertex."""
        frame = mi.Frame3f(self.sh_s, dr.cross(self.sh_n, self.sh_s), self.sh_n)
        return self.p + frame.to_world(self.wi) * self.prev_dist

    def interaction(self, wavelengths: mi.Spectrum, time: mi.Float) -> mi.SurfaceInteraction3f:
        """Rebuilds a surface interaction on which ``si.bsdf()`` evaluates as at trace time."""
        si = dr.zeros(mi.SurfaceInteraction3f, dr.width(self.p))
        si.p = self.p
        si.n = self.n
        si.sh_frame = mi.Frame3f(self.sh_s, dr.cross(self.sh_n, self.sh_s), self.sh_n)
        si.uv = self.uv
        si.wi = self.wi
        si.shape = dr.reinterpret_array(mi.ShapePtr, self.shape)
        si.prim_index = self.prim_index
        si.t = 1.0  # any finite distance marks the record valid
        si.time = time
        si.wavelengths = wavelengths
        self.load_derivatives(si)
        return si

    def load_derivatives(self, si: mi.SurfaceInteraction3f) -> None:
        """Sets the uv derivatives of ``si`` where the layout has them (this one does not)."""


class LightVerticesWithDerivatives(LightVertices):
    """Light vertices that also keep the uv derivatives ``dp_du``, ``dp_dv``: Mitsuba's
    ``bumpmap`` builds its shading frame from both, ``normalmap`` its tangent from ``dp_du``,
    so their BSDFs evaluate at a cached vertex as at trace time only with them."""

    DRJIT_STRUCT = {**LightVertices.DRJIT_STRUCT, "dp_du": mi.Vector3f, "dp_dv": mi.Vector3f}

    def store_derivatives(self, si: mi.SurfaceInteraction3f) -> None:
        self.dp_du, self.dp_dv = si.dp_du, si.dp_dv

    def load_derivatives(self, si: mi.SurfaceInteraction3f) -> None:
        si.dp_du, si.dp_dv = self.dp_du, self.dp_dv


def _components(tp) -> int:
    """32-bit words of one field type of ``LightVertices`` (``Float`` 1, ``Point3f`` 3, ...)."""
    return 1 if dr.depth_v(tp) == 1 else dr.size_v(tp)


def _words(layout=LightVertices) -> int:
    """Words of one packed vertex of ``layout``: the fields, padded to whole 4-word packets."""
    n = sum(_components(tp) for tp in layout.DRJIT_STRUCT.values())
    return -(-n // 4) * 4


def pack(v: LightVertices) -> list:
    """The vertices' fields as ``mi.Vector4f`` packets (integer fields bit-cast, zero padding)."""
    words = []
    for name, tp in type(v).DRJIT_STRUCT.items():
        value = tp(getattr(v, name))
        for c in ([value] if dr.depth_v(tp) == 1 else [value[i] for i in range(dr.size_v(tp))]):
            words.append(dr.reinterpret_array(mi.Float, c) if dr.is_integral_v(c) else c)
    words += [mi.Float(0.0)] * (_words(type(v)) - len(words))
    return [mi.Vector4f(*words[i:i + 4]) for i in range(0, len(words), 4)]


def unpack(packets: list, layout=LightVertices) -> LightVertices:
    """Inverse of :func:`pack` for vertices of ``layout``."""
    words = [packet[i] for packet in packets for i in range(4)]
    fields, at = {}, 0
    for name, tp in layout.DRJIT_STRUCT.items():
        n = _components(tp)
        comps = words[at:at + n]
        if dr.is_integral_v(tp):
            comps = [dr.reinterpret_array(mi.UInt32, c) for c in comps]
        fields[name] = comps[0] if n == 1 else tp(*comps)
        at += n
    return layout(**fields)


def bytes_per_vertex(layout=LightVertices) -> int:
    """Bytes one cached vertex of ``layout`` takes in the current variant (the packed record)."""
    return 4 * _words(layout)


def round_up_coarse(n: int) -> int:
    """``n`` rounded up to 4 significant bits (at most 12.5% more): the cache capacity, the
    light-path count and the width of the cache's order are keys of the frozen kernels'
    recordings (Dr.Jit also records again where inputs of equal width change), and a value
    that changed every pass would record them again every pass."""
    shift = max(n.bit_length() - 4, 0)
    return -(-n >> shift) << shift


def round_down_coarse(n: int) -> int:
    """``n`` rounded down to 4 significant bits (see ``round_up_coarse``)."""
    shift = max(n.bit_length() - 4, 0)
    return n >> shift << shift


class PackedVertices:
    """The cache's vertices, packed (see ``VertexCache``), in key order (``VertexCache.finish``):
    a Dr.Jit PyTree, so that frozen kernels (``dr.freeze``) take it as an input.

    Args:
        data: the packed records, ``_words(layout) / 4`` 4-word packets per slot.
        order: the slot of the i-th vertex.
    """

    DRJIT_STRUCT = {"data": mi.Float, "order": mi.UInt32}
    #: The record type. A class attribute, one subclass per layout: Dr.Jit rebuilds a PyTree
    #: from its type and fields (in symbolic loops, frozen kernels), without other attributes.
    layout = LightVertices

    def __init__(self, data=None, order=None):
        self.data, self.order = data, order

    def gather(self, index: mi.UInt32, active=True) -> LightVertices:
        """The vertices ``index`` (packet gathers)."""
        packets = _words(self.layout) // 4
        slot = dr.gather(mi.UInt32, self.order, index, active)
        return unpack([dr.gather(mi.Vector4f, self.data, slot * packets + q, active)
                       for q in range(packets)], self.layout)

    def positions(self, size: int) -> mi.Point3f:
        """Positions of the first ``size`` vertices."""
        return self.gather(dr.arange(mi.UInt32, size)).p


class PackedVerticesWithDerivatives(PackedVertices):
    """``PackedVertices`` of ``LightVerticesWithDerivatives``."""

    layout = LightVerticesWithDerivatives


#: The packed type of each record layout.
PACKED = {LightVertices: PackedVertices,
          LightVerticesWithDerivatives: PackedVerticesWithDerivatives}


class VertexCache:
    """A fixed-capacity cache filled with ``dr.scatter_inc`` (compact slots, any order), read in
    the order of a per-vertex key (``finish``) so that it does not depend on thread scheduling.

    Each vertex is stored packed, its 26 (RGB) or 27 (spectral) words padded to 28 (32 or 36
    with derivatives), as seven (eight, nine) 4-word packets in one flat array (array of
    structures): a uniformly drawn vertex is then read by that many packet gathers from two (or
    three) cache lines, where a structure of arrays needs a cache miss per field. Drawing 400 k
    random vertices of an 80 k-vertex cache took 2.0 ms packed against 14.7 ms as a structure
    of arrays.

    Args:
        capacity: number of vertex slots.
        buffers: the arrays of ``buffers()`` (a cache filled by a frozen kernel, which
            allocates them itself: writing into input arrays would copy them on every call).
        key_type: type of the order keys (``mi.UInt32``, or ``mi.UInt64`` for keys past 2^32).
        layout: the record type of the vertices (``LightVertices`` or
            ``LightVerticesWithDerivatives``).
    """

    def __init__(self, capacity: int, buffers: tuple = None, key_type=None,
                 layout=LightVertices):
        self.capacity = int(capacity)
        self.layout = layout
        self._packets = _words(layout) // 4
        if buffers is None:
            # Uninitialised: only appended slots are read, so zeroing would be wasted.
            buffers = (dr.empty(mi.Float, self.capacity * _words(layout)),
                       dr.empty(key_type or mi.UInt32, self.capacity),  # order keys (append)
                       mi.UInt32(0))                                    # one-element atomic counter
            dr.make_opaque(*buffers)
        data, self.keys, self.counter = buffers
        # The order has one entry for an empty cache, whose reads are all masked.
        self.vertices = PACKED[layout](data, dr.zeros(mi.UInt32, 1))
        # Opaque: the capacity changes from pass to pass and must not recompile the light pass.
        self._capacity = dr.opaque(mi.UInt32, self.capacity)
        self._sorted_keys = None  # the keys in order (finish)
        self.size = 0  # vertices appended (finish)

    def buffers(self) -> tuple:
        """The arrays ``append`` writes: records, order keys, counter."""
        return self.vertices.data, self.keys, self.counter

    def append(self, v: LightVertices, active: mi.Bool, key) -> None:
        """Appends the active lanes' vertices; lanes past the capacity are counted, not written.

        ``key`` orders the vertices after ``finish``; vertices of equal keys stay in the order in
        which one lane appends them (the sort is stable)."""
        assert type(v) is self.layout, f"a {type(v).__name__} record in a {self.layout.__name__} cache"
        slot = dr.scatter_inc(self.counter, mi.UInt32(0), active)
        if not dr.flag(dr.JitFlag.SymbolicScope):
            # Outside a loop (the light kernel's), the scatters below may run as separate
            # kernels, and scatter_inc's result can be computed only once.
            dr.eval(slot)
        ok = active & (slot < self._capacity)
        for q, packet in enumerate(pack(v)):
            dr.scatter(self.vertices.data, packet, slot * self._packets + q, ok)
        dr.scatter(self.keys, key, slot, ok)

    def finish(self) -> int:
        """Evaluates the cache, puts it in key order, and returns the number of vertices that
        were appended (which may exceed the capacity: the caller then retraces with a larger
        cache).

        The order is a stable sort of the used slots by key, kept as an index: moving the
        records costs more than one more gather per read."""
        dr.eval(self.vertices.data, self.keys, self.counter)
        size = int(self.counter[0])
        if 0 < size <= self.capacity:
            keys = dr.gather(type(self.keys), self.keys, dr.arange(mi.UInt32, size))
            order = dr.argsort(keys)
            self._sorted_keys = dr.gather(type(keys), keys, order)
            # Padded to a coarse width (its tail repeats the last slot and is never read): the
            # frozen kernels take the order as an input, and Dr.Jit records them again whenever
            # its width equals that of another input (a mesh's buffers, say) and did not before.
            last = dr.opaque(mi.UInt32, size - 1)  # (a literal would compile every pass)
            padded = dr.minimum(dr.arange(mi.UInt32, round_up_coarse(size)), last)
            self.vertices.order = dr.gather(mi.UInt32, order, padded)
            dr.eval(self.vertices.order, self._sorted_keys)
        self.keys = None
        self.size = size
        return size

    def count_below(self, bounds) -> mi.UInt32:
        """For each bound (an array of the key type), the number of cached vertices whose key is
        smaller: the vertices ``[0, count)`` after ``finish`` (search.py)."""
        if self._sorted_keys is None or self.size > self.capacity:
            return dr.zeros(mi.UInt32, dr.width(bounds))
        return lower_bound(self._sorted_keys, self.size, bounds, max_size=self.capacity)
