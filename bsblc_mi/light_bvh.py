"""Light-vertex BVH and the backward stochastic light culling traversal (pure Dr.Jit).

Build [CULLING_SPEC 2]: Morton order of the cache vertices (30-bit codes on a 1024^3 grid, ties
broken by the original index), leaves of ``leaf_size`` consecutive slots, a complete binary heap
over the leaves (``2^(D+1) - 1`` nodes, empty leaves on the right), exact AABBs, vertex counts and
the largest ``c_i`` per node, refitted bottom-up three levels per kernel.

Traversal [CULLING_SPEC 3, ALGORITHM.md 3.5 and 4]: one lane per eligible eye vertex runs a
depth-first symbolic loop over tree nodes, each with its semi-stratified ``(xi_min, b)`` [talk
Eqs. 3, 4]: the node to visit next in registers, deferred siblings on a per-lane stack in local
memory. Children are box-tested with :func:`bsblc_mi.lobe.node_may_contain` (nodes read as packed
records, :func:`pack_nodes`); a visited leaf runs the recursion over the virtual nodes of its slot
list in registers (unrolled at trace time), and each vertex (virtual node of size 1, random number
``xi_min``) becomes a candidate when ``xi < P`` (:func:`bsblc_mi.lobe.candidate_mask`).
All random numbers come from :func:`bsblc_mi.rng.uniform`, so ``culling=False`` (every node
visited) draws exactly the same numbers: it is the oracle of the culled traversal.

Candidates are emitted with one ``scatter_inc`` per leaf into a buffer of leaf-sized blocks of
estimated capacity (rerun once with the exact size on overflow; unused entries compacted away), or
with a counting pass, ``prefix_sum`` and a filling pass (``emit='count'``), then sorted by
``(eye, light)`` with one key (32 bits where it fits).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Union

import drjit as dr
import mitsuba as mi

from .lobe import EyeLobe, candidate_mask, node_may_contain, _check_kind
from .rng import uniform

#: Grid resolution per axis of the Morton codes (10 bits) [CULLING_SPEC 2.2].
_MORTON_RES = 1024
#: Floor of the per-axis extent, so that a flat or single-point cache quantises to 0.
_MIN_EXTENT = 1e-30
#: Tree levels the BVH refit folds per kernel (build_light_bvh).
_REFIT_LEVELS = 3
#: Random-number streams [CULLING_SPEC 3].
_STREAM_CHOICE, _STREAM_NEW_MIN, _STREAM_ROOT = 0, 1, 2


# ------------------------------------------------------------------------------------------------
# Build

@dataclass
class LightBVH:
    """Light-vertex BVH in heap layout [CULLING_SPEC 2] (a PyTree).

    Attributes:
        box_min, box_max: per-node AABB (``+inf``/``-inf`` for empty nodes).
        count: number of cache vertices below each node (0 for empty nodes).
        cmax: largest ``c_i`` below each node (0 for empty nodes).
        order: ``order[j]`` is the cache index of the vertex in slot ``j``.
        depth: ``D``, the heap depth (leaf ``j`` is node ``2^D - 1 + j``).
        leaf_size: slots per leaf.
        num_nodes: ``2^(D+1) - 1``.
        n: number of cache vertices.
        nodes: the nodes packed for the traversal (:func:`pack_nodes`; made there if None).
    """
    box_min: mi.Point3f
    box_max: mi.Point3f
    count: mi.UInt32
    cmax: mi.Float
    order: mi.UInt32
    depth: int = 0
    leaf_size: int = 4
    num_nodes: int = 1
    n: int = 0
    nodes: mi.Float = None

    @property
    def first_leaf(self) -> int:
        return (1 << self.depth) - 1


def _expand_bits(v: mi.UInt32) -> mi.UInt32:
    """Spread the low 10 bits of ``v`` to every third bit (bit i -> bit 3i)."""
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    v = (v | (v << 2)) & 0x09249249
    return v


def morton_codes(positions: mi.Point3f) -> mi.UInt32:
    """30-bit Morton codes of the positions on the 1024^3 grid of their bounds [CULLING_SPEC 2.1-2].

    Args:
        positions: the cache vertex positions.

    Returns:
        ``expand(q_x) << 2 | expand(q_y) << 1 | expand(q_z)``.
    """
    codes = mi.UInt32(0)
    for axis, shift in ((0, 2), (1, 1), (2, 0)):
        p = positions[axis]
        lo, hi = dr.min(p), dr.max(p)
        ext = dr.maximum(hi - lo, _MIN_EXTENT)
        # Exact division by an array (not a reciprocal), then an exact scaling by 1024.
        q = dr.minimum(mi.UInt32(((p - lo) / ext) * float(_MORTON_RES)), _MORTON_RES - 1)
        codes = codes | (_expand_bits(q) << shift)
    return codes


def _fold_levels(base: tuple, base_level: int, top: int, bottom: int) -> tuple:
    """(box_min, box_max, cmax, count) of the heap nodes on levels ``top .. bottom`` (heap
    indices ``2^top - 1`` to ``2^(bottom + 1) - 2``; ``bottom <= base_level``) folded from
    the evaluated node arrays ``base`` whose first ``2^base_level`` entries are the nodes of
    level ``base_level``, in one kernel: node ``k`` on
    level ``d`` covers the ``2^(base_level - d)`` base nodes from ``(k + 1 - 2^d) 2^(base_level
    - d)`` on (a symbolic loop; all lanes of one level take the same number of iterations)."""
    lo, hi, cm, cnt = base
    first = (1 << top) - 1
    n = (1 << (bottom + 1)) - 1 - first
    k = dr.arange(mi.UInt32, n) + first
    level = 31 - dr.lzcnt(k + 1)
    span_log = base_level - level
    i = (k + 1 - (mi.UInt32(1) << level)) << span_log
    end = i + (mi.UInt32(1) << span_log)

    def fold(i, box_min, box_max, cmax, count):
        return (i + 1, dr.minimum(box_min, dr.gather(mi.Point3f, lo, i)),
                dr.maximum(box_max, dr.gather(mi.Point3f, hi, i)),
                dr.maximum(cmax, dr.gather(mi.Float, cm, i)), count + dr.gather(mi.UInt32, cnt, i))

    state = (i, dr.full(mi.Point3f, dr.inf, n), dr.full(mi.Point3f, -dr.inf, n),
             dr.zeros(mi.Float, n), dr.zeros(mi.UInt32, n))
    _, box_min, box_max, cmax, count = dr.while_loop(
        state, lambda i, *_: i < end, fold,
        labels=("i", "box_min", "box_max", "cmax", "count"), label="bvh refit")
    out = (box_min, box_max, cmax, count)
    dr.eval(out)
    return out


def build_light_bvh(positions: mi.Point3f, c: mi.Float, leaf_size: int = 4) -> LightBVH:
    """Build the light-vertex BVH of CULLING_SPEC 2 with vectorized operations only.

    Args:
        positions: ``n >= 1`` cache vertex positions.
        c: per-vertex constants ``c_i > 0`` (width ``n``).
        leaf_size: slots per leaf (>= 1).

    Returns:
        The :class:`LightBVH`.

    Example:
        >>> bvh = build_light_bvh(mi.Point3f(xs, ys, zs), dr.full(mi.Float, 1.0, len(xs)))
    """
    n = dr.width(positions)
    if n < 1:
        raise ValueError("build_light_bvh: the light vertex cache is empty (n must be >= 1)")
    if dr.width(c) != n:
        raise ValueError(f"build_light_bvh: c has width {dr.width(c)}, positions {n}")
    if not isinstance(leaf_size, int) or leaf_size < 1:
        raise ValueError(f"build_light_bvh: leaf_size must be an int >= 1, got {leaf_size!r}")

    # Stable sort by Morton code == sort by (code, original index) [CULLING_SPEC 2.3]; dr.argsort
    # is documented and tested stable.
    order = dr.argsort(morton_codes(positions))
    ps = dr.gather(mi.Point3f, positions, order)
    cs = dr.gather(mi.Float, c, order)

    num_leaves = -(-n // leaf_size)
    depth = (num_leaves - 1).bit_length()
    width = 1 << depth
    num_nodes = 2 * width - 1

    # Leaf level: fold the leaf_size slots of each leaf with masked gathers (no atomics). The
    # size is opaque: a literal would compile new kernels for every cache size.
    n_op = dr.opaque(mi.UInt32, n)
    j = dr.arange(mi.UInt32, width)
    lo = dr.full(mi.Point3f, dr.inf, width)
    hi = dr.full(mi.Point3f, -dr.inf, width)
    cm = dr.zeros(mi.Float, width)
    for k in range(leaf_size):
        slot = j * leaf_size + k
        valid = slot < n_op
        p = dr.gather(mi.Point3f, ps, slot, valid)
        lo = dr.select(valid, dr.minimum(lo, p), lo)
        hi = dr.select(valid, dr.maximum(hi, p), hi)
        cm = dr.select(valid, dr.maximum(cm, dr.gather(mi.Float, cs, slot, valid)), cm)
    start = j * leaf_size
    cnt = mi.UInt32(dr.select(start < n_op, dr.minimum(n_op - dr.minimum(start, n_op), leaf_size),
                              0))

    # Refit bottom-up, _REFIT_LEVELS levels per kernel, each node folded from its range of
    # nodes on the level below the kernel's levels: a third of the kernels of one per level, for
    # at most 1.7 times the reads.
    heap = (dr.empty(mi.Point3f, num_nodes), dr.empty(mi.Point3f, num_nodes),
            dr.empty(mi.Float, num_nodes), dr.empty(mi.UInt32, num_nodes))
    base, base_level = (lo, hi, cm, cnt), depth
    dr.eval(base)
    for dst, value in zip(heap, base):  # the leaf level
        dr.scatter(dst, value, dr.arange(mi.UInt32, width) + (width - 1))
    while base_level > 0:
        top = max(base_level - _REFIT_LEVELS, 0)
        nodes = _fold_levels(base, base_level, top, base_level - 1)
        first = (1 << top) - 1
        for dst, value in zip(heap, nodes):
            dr.scatter(dst, value, dr.arange(mi.UInt32, dr.width(value)) + first)
        base, base_level = nodes, top  # level `top` is the first 2^top entries of `nodes`
    box_min, box_max, cmax, count = heap
    dr.eval(box_min, box_max, count, cmax, order)
    bvh = LightBVH(box_min=box_min, box_max=box_max, count=count, cmax=cmax, order=order,
                   depth=depth, leaf_size=leaf_size, num_nodes=num_nodes, n=n)
    bvh.nodes = pack_nodes(bvh)
    return bvh


def _packets(values: list, n: int, first: int = 0) -> mi.Float:
    """Flat array of ``first + n`` records of ``len(values) / 4`` 4-word packets, record
    ``first + i`` holding the ``i``-th entries of ``values`` (Float arrays of width ``n``)."""
    per = len(values) // 4
    out = dr.zeros(mi.Float, (first + n) * per * 4)
    i = dr.arange(mi.UInt32, n) + first
    for q in range(per):
        dr.scatter(out, mi.Vector4f(*values[4 * q:4 * q + 4]), i * per + q)
    dr.eval(out)
    return out


def slot_packets(bvh: LightBVH, positions: mi.Point3f, c: mi.Float) -> mi.Float:
    """The vertices in slot order as one packet ``(position, c_i)`` each (the traversal's
    ``slots``): a leaf reads its vertices with one packet gather each, in slot order."""
    ps = dr.gather(mi.Point3f, positions, bvh.order)
    return _packets([ps.x, ps.y, ps.z, dr.gather(mi.Float, c, bvh.order)], bvh.n)


def pack_nodes(bvh: LightBVH) -> mi.Float:
    """The nodes as two 4-word packets each, ``(box_min, cmax)`` and ``(box_max, count)`` (the
    count's bits), node ``k`` at packets ``2k + 2`` and ``2k + 3``: one record of padding puts
    the two children ``2k + 1``, ``2k + 2`` of a node in one 64-byte line. The traversal reads a
    node with two packet gathers where separate arrays need eight gathers."""
    return _packets([bvh.box_min.x, bvh.box_min.y, bvh.box_min.z, bvh.cmax,
                     bvh.box_max.x, bvh.box_max.y, bvh.box_max.z,
                     dr.reinterpret_array(mi.Float, bvh.count)], bvh.num_nodes, first=1)


# ------------------------------------------------------------------------------------------------
# Traversal

class _StackEntry:
    """A pending tree node ``k`` (already box-tested) with its semi-stratified ``(xi_min, b)``
    [ALGORITHM.md 4]."""
    DRJIT_STRUCT = {"k": mi.UInt32, "xi_min": mi.Float, "b": mi.Float}

    def __init__(self, k=None, xi_min=None, b=None) -> None:
        self.k = k if k is not None else mi.UInt32()
        self.xi_min = xi_min if xi_min is not None else mi.Float()
        self.b = b if b is not None else mi.Float()


@dataclass
class TraversalStats:
    """Per eye vertex cost counters [ALGORITHM.md 8].

    Attributes:
        nodes: tree nodes visited (box-tested).
        vertices: cache vertices reached (their ``P`` evaluated).
        candidates: candidates emitted.
        iterations: loop iterations (tree nodes visited).
    """
    nodes: mi.UInt32
    vertices: mi.UInt32
    candidates: mi.UInt32
    iterations: mi.UInt32


@dataclass
class Candidates:
    """Candidate pairs sorted by ``(eye, light)`` [CULLING_SPEC 4] (a PyTree).

    Attributes:
        eye: index into the lobes (lane of the eligible eye vertex, without ``eye_offset``).
        light: cache index of the light vertex.
        xi: the pair's random number (``xi < P_bound``).
        stats: per eye vertex :class:`TraversalStats`.
    """
    eye: mi.UInt32
    light: mi.UInt32
    xi: mi.Float
    stats: TraversalStats = field(default=None)


def stack_size(bvh: LightBVH) -> int:
    """Per-lane stack entries: ``depth + 1`` pending tree nodes (one sibling per level plus the
    first push), rounded up to a multiple of 8 so that caches of similar sizes share one kernel."""
    return 8 * (-(-(bvh.depth + 2) // 8))


def _split(seed, eye_id, key, n0, n1, xi_min, b, draw):
    """Semi-stratified numbers of the two children of a node [CULLING_SPEC 3, talk Eqs. 3, 4].

    Where ``draw`` (both children non-empty): child ``l`` (``l = 0`` with probability
    ``n0 / (n0 + n1)``) inherits ``(xi_min, b)``, the other one gets ``b + (1 - b) xi' / n_m`` and
    ``b + (1 - b) / n_m``. Elsewhere both inherit (only the non-empty one is used).

    Returns:
        ``((xi_left, b_left), (xi_right, b_right))``.
    """
    u = uniform(seed, eye_id, key, _STREAM_CHOICE)
    xi_new = uniform(seed, eye_id, key, _STREAM_NEW_MIN)
    keep_left = u * mi.Float(n0 + n1) < mi.Float(n0)
    n_other = mi.Float(dr.select(keep_left, n1, n0))
    one_m_b = 1.0 - b
    xi_other = b + (one_m_b * xi_new) / n_other
    b_other = b + one_m_b / n_other
    left_new, right_new = draw & ~keep_left, draw & keep_left
    return ((dr.select(left_new, xi_other, xi_min), dr.select(left_new, b_other, b)),
            (dr.select(right_new, xi_other, xi_min), dr.select(right_new, b_other, b)))


def _traverse(bvh: LightBVH, lobes: EyeLobe, slots: mi.Float, seed, eye_offset,
              culling: bool, kind: str, sink):
    """Run the traversal loop; ``sink.emit(lane, [(light, xi, accept)], state)`` stores the
    candidates of one leaf.

    One iteration visits a tree node that passed its box test. A leaf runs the whole virtual
    recursion over its (at most ``leaf_size``) slots in registers, unrolled at trace time over
    the static shape of a full leaf with dynamic sizes; an internal node computes its
    children's numbers and box-tests them. The next node to visit stays in registers: the left
    child where it passed, else the right one, else a node popped from the per-lane stack, which
    holds only the right children deferred when both passed (the order of the visits changes no
    result: every number is a function of its node's key). Node keys and numbers are those of
    CULLING_SPEC 3. Nodes are read from ``bvh.nodes`` (:func:`pack_nodes`), the vertices from
    ``slots``, one packet ``(position, c_i)`` per slot.

    Returns:
        The final :class:`TraversalStats` and the sink's state.
    """
    n_eye = dr.width(lobes.psi)
    lane = dr.arange(mi.UInt32, n_eye)
    eye_id = lane + mi.UInt32(eye_offset)
    # A runtime value, not a literal: the pass seed changes every pass and must not recompile.
    seed = dr.opaque(mi.UInt32, seed) if isinstance(seed, int) else mi.UInt32(seed)
    # Opaque so that one compiled kernel serves every cache of the same stack size.
    first_leaf = dr.opaque(mi.UInt32, bvh.first_leaf)
    key_base = dr.opaque(mi.UInt32, bvh.num_nodes)
    leaf_size = bvh.leaf_size  # static: the leaf recursion is unrolled for it
    nodes = bvh.nodes if bvh.nodes is not None else pack_nodes(bvh)

    def node(k, active):
        """Tree node ``k``: (box_min, box_max, cmax, count), two packet gathers."""
        a = dr.gather(mi.Vector4f, nodes, 2 * k + 2, active)
        b = dr.gather(mi.Vector4f, nodes, 2 * k + 3, active)
        return (mi.Point3f(a.x, a.y, a.z), mi.Point3f(b.x, b.y, b.z), a.w,
                dr.reinterpret_array(mi.UInt32, b.w))

    def may_contain(box, xi_min, active):
        """Box test of a tree node (always True without culling)."""
        if not culling:
            return active
        box_min, box_max, cmax, _ = box
        return active & node_may_contain(lobes, box_min, box_max, cmax, xi_min, kind)

    # Root [CULLING_SPEC 3]: xi_min = xi / |L|, b = 1 / |L| (count gathered: an exact division).
    zero = dr.zeros(mi.UInt32, n_eye)
    root = node(zero, True)
    n_root = mi.Float(root[3])
    xi_root = uniform(seed, eye_id, zero, _STREAM_ROOT)
    depth_cap = stack_size(bvh)
    stack = dr.alloc_local(_StackEntry, depth_cap)
    cur = _StackEntry(zero, xi_root / n_root, 1.0 / n_root)
    visiting = may_contain(root, xi_root / n_root, dr.full(mi.Bool, True, n_eye))
    # Full width: a width-1 local-memory index makes LLVM lanes share a slot (MITSUBA_NOTES).
    sp = dr.zeros(mi.UInt32, n_eye)
    one = dr.full(mi.UInt32, 1, n_eye)
    stats = TraversalStats(one, dr.zeros(mi.UInt32, n_eye), dr.zeros(mi.UInt32, n_eye),
                           dr.zeros(mi.UInt32, n_eye))
    extra = sink.init(n_eye)

    def test_vertex(slot, xi, active, stats, out):
        y = dr.gather(mi.Vector4f, slots, slot, active)  # (position, c_i)
        accept = active & candidate_mask(lobes, mi.Point3f(y.x, y.y, y.z), y.w, xi, kind)
        stats.vertices += dr.select(active, 1, 0)
        stats.candidates += dr.select(accept, 1, 0)
        out.append((dr.gather(mi.UInt32, bvh.order, slot, accept), xi, accept))

    def virtual(start, size, max_size, xi_min, b, active, stats, out):
        """Virtual node (start, size) with size <= max_size (static) [CULLING_SPEC 3]; appends
        (light, xi, accept) of its max_size slot positions to out."""
        if max_size == 1:
            return test_vertex(start, xi_min, active, stats, out)
        n0, n1 = (size + 1) >> 1, size >> 1
        # A size-1 node has n1 = 0: no draw, the vertex inherits (xi_min, b) unchanged.
        key = key_base + start * leaf_size + (size - 1)
        (xl, bl), (xr, br) = _split(seed, eye_id, key, n0, n1, xi_min, b, active & (n1 > 0))
        virtual(start, n0, (max_size + 1) // 2, xl, bl, active & (n0 > 0), stats, out)
        virtual(start + n0, n1, max_size // 2, xr, br, active & (n1 > 0), stats, out)

    def visit_leaf(k, xi_min, b, stats, extra):
        """Leaf ``k``: its candidates go to the sink (masked to the lanes at a leaf)."""
        cnt = dr.gather(mi.UInt32, bvh.count, k)
        out = []
        virtual((k - first_leaf) * leaf_size, cnt, leaf_size, xi_min, b, mi.Bool(True), stats,
                out)
        return stats, sink.emit(lane, out, extra)

    def cond(visiting, cur, sp, stack, stats, extra):
        return visiting

    def body(visiting, cur, sp, stack, stats, extra):
        k, xi_min, b = cur.k, cur.xi_min, cur.b
        stats.iterations += 1
        is_leaf = k >= first_leaf
        internal = ~is_leaf

        # Leaf: the virtual recursion over its slots, all in this iteration. A symbolic `if`:
        # a SIMD packet none of whose lanes is at a leaf skips it (the traversal kernel 3 to 4%
        # faster than computing it masked for every lane, glossy_caustic at 64x64 and 128x128;
        # 8 to 12% with a fixed c of 0.05; the same candidates).
        stats, extra = dr.if_stmt(
            (k, xi_min, b, stats, extra), is_leaf, visit_leaf,
            lambda k, xi_min, b, stats, extra: (stats, extra), mode="symbolic",
            arg_labels=("k", "xi_min", "b", "stats", "extra"), label="bslc_leaf")

        # Internal node: children's numbers and box tests.
        kl, kr = 2 * k + 1, 2 * k + 2
        left, right = node(kl, internal), node(kr, internal)
        n0, n1 = left[3], right[3]
        (xl, bl), (xr, br) = _split(seed, eye_id, k, n0, n1, xi_min, b,
                                    internal & (n0 > 0) & (n1 > 0))
        has_l, has_r = internal & (n0 > 0), internal & (n1 > 0)
        stats.nodes += dr.select(has_l, 1, 0) + dr.select(has_r, 1, 0)
        in_l, in_r = may_contain(left, xl, has_l), may_contain(right, xr, has_r)
        # The bound of stack_size() makes the `sp < depth_cap` guard a no-op; it is kept
        # because Dr.Jit 1.5 (LLVM) caches kernels regardless of their local-memory size:
        # without a literal that depends on the size, a kernel compiled for a smaller stack is
        # reused for a deeper tree and overflows (segfault).
        push = in_l & in_r & (sp < depth_cap)
        stack.write(_StackEntry(kr, xr, br), sp, push)
        sp = sp + dr.select(push, 1, 0)
        pop = ~in_l & ~in_r & (sp > 0)
        sp = sp - dr.select(pop, 1, 0)
        popped = stack.read(sp, pop)
        cur = _StackEntry(dr.select(in_l, kl, dr.select(in_r, kr, popped.k)),
                          dr.select(in_l, xl, dr.select(in_r, xr, popped.xi_min)),
                          dr.select(in_l, bl, dr.select(in_r, br, popped.b)))
        visiting = in_l | in_r | pop
        return visiting, cur, sp, stack, stats, extra

    visiting, cur, sp, stack, stats, extra = dr.while_loop(
        (visiting, cur, sp, stack, stats, extra), cond, body, mode="symbolic",
        labels=("visiting", "cur", "sp", "stack", "stats", "extra"), label="bslc_traversal")
    return stats, extra


#: Marks an unused entry of a reserved block (emit='inc').
_INVALID = 0xFFFFFFFF


class _CountSink:
    """Counts only (first pass of emit='count')."""

    def init(self, n_eye):
        return mi.UInt32(0)

    def emit(self, lane, out, extra):
        return extra


class _BufferSink:
    """Stores candidates in flat buffers.

    emit='inc' (``offsets is None``): a leaf with any candidate reserves one block of
    ``leaf_size`` entries with a single ``scatter_inc`` (Dr.Jit 1.5 refuses a second
    ``scatter_inc`` on the same counter within one loop iteration), unused entries keep
    ``eye = _INVALID`` and are compacted away afterwards. emit='count': every candidate goes to
    its lane's cursor, starting at the lane's exclusive prefix sum ``offsets``.
    """

    def __init__(self, capacity: int, block: int, offsets=None) -> None:
        self.block = block
        self.offsets = offsets
        self.blocks = max(int(capacity), 1) if offsets is None else 0
        size = self.blocks * block if offsets is None else max(int(capacity), 1)
        self.counter = dr.zeros(mi.UInt32, 1)
        self.eye = dr.full(mi.UInt32, _INVALID, size)
        self.light = dr.zeros(mi.UInt32, size)
        self.xi = dr.zeros(mi.Float, size)
        self.cap = dr.opaque(mi.UInt32, self.blocks)

    def init(self, n_eye):
        return mi.UInt32(self.offsets) if self.offsets is not None else dr.zeros(mi.UInt32, n_eye)

    def emit(self, lane, out, cursor):
        if self.offsets is None:
            any_acc = out[0][2]
            for _, _, acc in out[1:]:
                any_acc = any_acc | acc
            blk = dr.scatter_inc(self.counter, mi.UInt32(0), any_acc)
            ok = blk < self.cap
            for j, (light, xi, acc) in enumerate(out):
                idx = blk * self.block + j
                dr.scatter(self.eye, dr.select(acc, lane, _INVALID), idx, any_acc & ok)
                dr.scatter(self.light, light, idx, acc & ok)
                dr.scatter(self.xi, xi, idx, acc & ok)
            return cursor
        for light, xi, acc in out:
            dr.scatter(self.eye, lane, cursor, acc)
            dr.scatter(self.light, light, cursor, acc)
            dr.scatter(self.xi, xi, cursor, acc)
            cursor = cursor + dr.select(acc, 1, 0)
        return cursor

    def compact(self, used: int):
        """(eye, light, xi) of the valid entries among the first ``used`` ones."""
        idx = dr.arange(mi.UInt32, used)
        if self.offsets is None:
            idx = dr.compress(dr.gather(mi.UInt32, self.eye, idx) != _INVALID)
        return tuple(dr.gather(type(v), v, idx) for v in (self.eye, self.light, self.xi))


class CandidateBudgetError(ValueError):
    """The lobes' candidates would not fit the candidate buffers (too large a ``c``)."""


def _check_budget(count: int, max_candidates: int) -> None:
    if count > max_candidates:
        raise CandidateBudgetError(
            f"find_candidates: {count} candidates exceed the limit of {max_candidates}")


def _sorted(eye: mi.UInt32, light: mi.UInt32, xi: mi.Float, n_eye: int, n_light: int):
    """The candidates sorted by (eye, light) with one unique key ``eye * n_light + light``:
    32 bits where ``n_eye * n_light`` fits (half the radix passes of a 64-bit key), else 64."""
    if n_eye * n_light < 2**32:
        key = eye * dr.opaque(mi.UInt32, n_light) + light  # opaque: no kernel per cache size
    else:
        key = (mi.UInt64(eye) << 32) | mi.UInt64(light)
    perm = dr.argsort(key)
    return tuple(dr.gather(type(v), v, perm) for v in (eye, light, xi))


def find_candidates(bvh: LightBVH, lobes: EyeLobe, positions: mi.Point3f, c: mi.Float,
                    seed: Union[int, mi.UInt32], eye_offset: Union[int, mi.UInt32] = 0,
                    culling: bool = True, kind: str = "bound", emit: str = "inc",
                    capacity: int = 0, max_candidates: int = 2**31) -> Candidates:
    """All candidate pairs of the eye lobes with the cache [CULLING_SPEC 3, 4].

    Args:
        bvh: the BVH of the cache (:func:`build_light_bvh` of ``positions``, ``c``).
        lobes: one :class:`EyeLobe` per eligible eye vertex.
        positions, c: the cache vertex positions and constants (cache order).
        seed: pass seed.
        eye_offset: added to the lane to form the eye id of the random numbers.
        culling: box-test the tree nodes (False: visit every node, the test oracle).
        kind: lobe choice, see :func:`bsblc_mi.lobe.candidate_mask` ('bound' is the contract).
        emit: 'inc' (one traversal, scatter_inc, rerun on overflow) or 'count' (a counting
            traversal, a prefix sum and a filling traversal).
        capacity: initial number of leaf blocks for 'inc' (0: 16 per eye vertex).
        max_candidates: buffer entries allowed; more raise :class:`CandidateBudgetError`
            (Dr.Jit arrays hold at most 2^32 entries).

    Returns:
        :class:`Candidates` sorted by ``(eye, light)``, with per eye vertex statistics.
    """
    _check_kind(kind)
    if emit not in ("inc", "count"):
        raise ValueError(f"find_candidates: emit must be 'inc' or 'count', got {emit!r}")
    if dr.width(positions) != bvh.n or dr.width(c) != bvh.n:
        raise ValueError("find_candidates: positions / c do not match the BVH's cache size")
    n_eye = dr.width(lobes.psi)
    if n_eye == 0:
        z = mi.UInt32()
        return Candidates(z, mi.UInt32(), mi.Float(), TraversalStats(z, z, z, z))

    args = (bvh, lobes, slot_packets(bvh, positions, c), seed, eye_offset, culling, kind)

    ls = bvh.leaf_size
    if emit == "count":
        stats, _ = _traverse(*args, _CountSink())
        total = int(dr.sum(stats.candidates)[0])
        _check_budget(total, max_candidates)
        sink = _BufferSink(total, ls, dr.prefix_sum(stats.candidates))  # exclusive
        stats, _ = _traverse(*args, sink)
        used = total
    else:
        # Blocks of leaf_size entries; about 16 candidates per eye vertex by default.
        sink = _BufferSink(capacity if capacity > 0 else 16 * n_eye, ls)
        stats, _ = _traverse(*args, sink)
        # One kernel for the statistics and the candidates (the scatters are its side effects):
        # reading the counter alone would run the traversal again for the statistics.
        dr.eval(stats)
        blocks = int(sink.counter[0])
        _check_budget(blocks * ls, max_candidates)
        if blocks > sink.blocks:
            mi.Log(mi.LogLevel.Debug, f"find_candidates: {blocks} candidate blocks overflow the "
                   f"buffer of {sink.blocks}; rerunning with the exact size")
            sink = _BufferSink(blocks, ls)
            stats, _ = _traverse(*args, sink)
        used = blocks * ls
    dr.eval(stats)
    if used == 0:
        z = mi.UInt32()
        return Candidates(z, mi.UInt32(), mi.Float(), stats)
    eye, light, xi = sink.compact(used)
    if dr.width(eye) == 0:
        return Candidates(eye, light, xi, stats)
    eye, light, xi = _sorted(eye, light, xi, n_eye, bvh.n)
    return Candidates(eye, light, xi, stats)
