"""Private building blocks of :mod:`diffreg_ops.densify`: banded morphology, a 5x5 median
built from merge networks, a separable 5-tap blur and its adjoint.

One piece (~860 lines): every filter runs on the same bands, buffers and value domains.

Why it is written this way
--------------------------
Every filter is a selection (max, min, median) or a small linear filter, computed with
whole-tensor ``torch.minimum`` / ``torch.maximum`` / ``add`` on shifted slices. On a CPU
those ops are bound by memory traffic, so the maps are processed in bands of rows small
enough that a band's working set stays in the L2 cache (on CUDA the whole map is one
band). All maps of a batch live in one "tall" buffer ``(B, H + 2P, W + 2P)`` viewed as
``(B (H + 2P), W + 2P)``: the ``P`` pad rows between maps keep the filters of one map from
reading its neighbour, and a stage's border rule (ignore outside pixels, replicate,
reflect-101, zero) is a fill of those pad cells. Two such buffers are used in turn.

``torch.where`` and the other ops that read a ``bool`` mask are an order of magnitude slower
than ``minimum`` on CPU, so none is used in the hot paths: a threshold gives an exact 0/1
mask of the map's own dtype through ``clamp``, and a selection by mask is an exact blend
``a * m + b * (1 - m)`` of finite values (or a ``maximum`` against a very low constant).

Gradients route through selections. To know which input pixel each output was selected
from, the tracked pipeline runs the very same min/max code on int64 *keys*: the high 32 bits
are an order-preserving code of the value (the float32 bit pattern made sortable, or for
float64 the value's rank), the low 32 bits the source pixel's index + 1 (0 for a padding
constant). Comparing keys compares values (ties broken by the index), so every selection
carries its source along at no extra cost.
"""

from __future__ import annotations

import math
import struct
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from functools import cache

import torch
import torch.nn.functional as F

__all__: list[str] = []

Tensor = torch.Tensor

# Least pad width of the shared buffers: the widest fixed stage (the diamond-7 then full-5
# dilation) reads 5 pixels around each output, and the median needs one spare row. A Frame
# for a wider structuring element pads by its radius.
PAD = 5
# Least bytes per band tensor on CPU (band_rows: as few bands as keep each at least this,
# so up to twice it). Smaller bands keep the median's live temporaries nearer the cache,
# larger ones pay less per-op overhead (a few microseconds of Python per op). On the 1
# MiB-L2 EPYC VM of benchmarks/RESULTS.md, 768 KiB ran fill_in_fast 25-35 % faster than
# 256 KiB (which had been best on a 2 MiB-L2 core); there, folding the short last band
# into equal ones (375x1242: 2 bands instead of 3; 480x640: 1 instead of 2) gained 5-7 %.
BAND_BYTES = 768 * 1024

_I64_MIN = -(2**63)
_I64_MAX = 2**63 - 1
_LOW32 = 0xFFFFFFFF


# ------------------------------------------------------------------ value domains


@dataclass(frozen=True)
class Domain:
    """How the buffers represent values, and the constants that go with it.

    ``kind`` is ``"float"`` (the values themselves) or ``"key"`` (int64 keys).
    ``lo``/``hi``/``zero`` are the padding constants for "ignore outside" under a max, under
    a min, and zero padding. ``low`` is a value below every real one, for blends.
    For floats, ``scale`` turns a threshold test into an exact 0/1 mask: for ``x != c``
    in the dtype, ``|x S - c S| >= 1`` (``S`` a power of two above ``1 / ulp(c)``).
    For keys, ``below``/``above`` are the order levels of the threshold: ``x < c`` iff
    ``key >> 32 < below`` and ``x > c`` iff ``key >> 32 > above``.
    """

    kind: str
    lo: float | int
    hi: float | int
    zero: float | int
    low: float | int
    scale: float = 1.0
    threshold: float = 0.1
    below: int = 0
    above: int = 0

    def mask_below(self, x: Tensor, out: Tensor | None = None) -> Tensor:
        """Exact 0/1 mask (dtype of ``x``) of ``x < threshold``."""
        if out is None:
            out = torch.empty_like(x)
        if self.kind == "float":
            s = self.scale
            return torch.mul(x, -s, out=out).add_(self.threshold * s).clamp_(0, 1)
        return torch.bitwise_right_shift(x, 32, out=out).neg_().add_(self.below).clamp_(0, 1)

    def mask_above(self, x: Tensor, out: Tensor | None = None) -> Tensor:
        """Exact 0/1 mask (dtype of ``x``) of ``x > threshold``."""
        if out is None:
            out = torch.empty_like(x)
        if self.kind == "float":
            s = self.scale
            return torch.mul(x, s, out=out).sub_(self.threshold * s).clamp_(0, 1)
        return torch.bitwise_right_shift(x, 32, out=out).sub_(self.above).clamp_(0, 1)


@cache
def float_domain(dtype: torch.dtype, threshold: float) -> Domain:
    # 2^30 > 1 / ulp(0.1) in float32 (ulp = 2^-27); 2^60 for float64 (ulp = 2^-56)
    scale = 2.0**30 if torch.finfo(dtype).bits <= 32 else 2.0**60
    low = -(2.0**100) if torch.finfo(dtype).max > 2.0**101 else torch.finfo(dtype).min
    # the threshold as ``x > threshold`` sees it: rounded to the tensor's dtype (in plain
    # Python for float32 / float64: no tensor, so no graph break under torch.compile)
    t = _rounded(threshold, dtype)
    return Domain("float", -math.inf, math.inf, 0.0, low, scale, t)


def exact_mask_above(x: Tensor, threshold: float) -> Tensor:
    """0/1 mask of ``x > threshold`` in ``x``'s float dtype (no bool ops)."""
    return float_domain(x.dtype, threshold).mask_above(x)


def _sortable32(bits: Tensor) -> Tensor:
    """float32 bit patterns (int32) -> int32 codes with the same order as the floats."""
    return bits ^ (bits >> 31).bitwise_and_(0x7FFFFFFF)


def _rounded(value: float, dtype: torch.dtype) -> float:
    """``value`` rounded to ``dtype`` (a host-side constant)."""
    if dtype == torch.float64:
        return float(value)
    if dtype == torch.float32:
        return float(struct.unpack("<f", struct.pack("<f", value))[0])
    return float(torch.tensor(value, dtype=dtype).item())


def _threshold_code32(dtype: torch.dtype, threshold: float) -> int:
    """The order code of ``threshold`` rounded to ``dtype``, as ``x > threshold`` sees it:
    :func:`_sortable32` of its float32 bits, in plain Python."""
    (bits,) = struct.unpack("<i", struct.pack("<f", _rounded(threshold, dtype)))
    return int(bits ^ ((bits >> 31) & 0x7FFFFFFF))


class KeyCodec:
    """Encode float maps as int64 keys ``(order code << 32) | (index + 1)`` and decode.

    float32 (and narrower) values use their sortable bit pattern as order code; float64
    values use their rank among the map's values (and the padding constant 0), found by
    sorting once.
    """

    def __init__(self, values: Tensor, threshold: float) -> None:
        self.dtype = values.dtype
        flat = values.reshape(-1)
        self.n = flat.numel()
        tags = torch.arange(1, self.n + 1, device=values.device, dtype=torch.int64)
        self.sorted: Tensor | None = None
        if torch.finfo(values.dtype).bits <= 32:
            code = _sortable32(flat.to(torch.float32).view(torch.int32)).to(torch.int64)
            below = above = _threshold_code32(values.dtype, threshold)
            zero = 0
        else:
            ext = torch.cat([flat, flat.new_zeros(1)])  # the zero padding constant
            self.sorted, perm = torch.sort(ext)
            rank = torch.empty_like(perm).scatter_(
                0, perm, torch.arange(ext.numel(), device=perm.device)
            )
            code = rank[:-1]
            t = torch.tensor([threshold], dtype=values.dtype, device=values.device)
            below = int(torch.searchsorted(self.sorted, t, right=False).item())
            above = int(torch.searchsorted(self.sorted, t, right=True).item()) - 1
            zero = int(rank[-1].item()) << 32
        self.keys = (code << 32).bitwise_or_(tags).view(values.shape)
        self.domain = Domain(
            "key", _I64_MIN, _I64_MAX, zero, _I64_MIN, 1.0, threshold, below, above
        )

    def decode(self, keys: Tensor) -> tuple[Tensor, Tensor]:
        """``keys -> (values, tags)``; tag 0 is a padding constant, else index + 1."""
        tags = keys.bitwise_and(_LOW32)
        code = torch.bitwise_right_shift(keys, 32)
        if self.sorted is None:
            c32 = code.to(torch.int32)
            values = _sortable32(c32).view(torch.float32).to(self.dtype)
        else:
            values = self.sorted[code]
        return values, tags


# ------------------------------------------------------------------ scratch memory


_ARENAS = threading.local()


class Scratch:
    """Band temporaries carved from one reusable arena (LIFO free list of equal slots).

    Allocating and freeing a hundred band-sized (768 KiB) tensors per band makes glibc's
    malloc map and trim pages over and over (the page faults cost as much as the arithmetic);
    slots of a per-thread arena avoid that and keep recently freed (cache-hot) memory in use.
    Creating a tensor view costs more than a min/max on a band in Python, so the views of
    each slot are kept too. Off the CPU, or when the arena is exhausted, ``get`` falls back
    to ``torch.empty``.
    """

    def __init__(
        self, dtype: torch.dtype, device: torch.device, slot_elems: int, n_slots: int
    ) -> None:
        self.dtype, self.device = dtype, device
        self.slot_elems, self.n_slots = slot_elems, n_slots
        self.arena = torch.empty((n_slots, slot_elems), dtype=dtype, device=device)
        self.free = list(range(n_slots - 1, -1, -1))
        self.views: dict[tuple[int, tuple[int, ...]], Tensor] = {}
        self.slot_of: dict[int, int] = {}

    @staticmethod
    def for_band(like: Tensor, slot_elems: int, n_slots: int = 40) -> Scratch | None:
        """The calling thread's scratch for ``like``'s dtype (``None`` off the CPU, and
        while ``torch.compile`` traces: the arena's ``id()`` bookkeeping cannot be traced,
        and the compiled code allocates its own buffers anyway)."""
        if like.device.type != "cpu" or torch.compiler.is_compiling():
            return None
        cache: dict[torch.dtype, Scratch] = getattr(_ARENAS, "cache", None) or {}
        ws = cache.get(like.dtype)
        if ws is None or ws.slot_elems < slot_elems or ws.n_slots < n_slots:
            ws = Scratch(like.dtype, like.device, slot_elems, n_slots)
            cache[like.dtype] = ws
            _ARENAS.cache = cache
        ws.free = list(range(ws.n_slots - 1, -1, -1))
        return ws

    def get(self, shape: tuple[int, ...]) -> Tensor:
        if not self.free or math.prod(shape) > self.slot_elems:
            return torch.empty(shape, dtype=self.dtype, device=self.device)
        i = self.free.pop()
        t = self.views.get((i, shape))
        if t is None:
            t = self.arena[i, : math.prod(shape)].view(shape)
            self.views[(i, shape)] = t
            self.slot_of[id(t)] = i
        return t

    def put(self, *ts: Tensor) -> None:
        for t in ts:
            i = self.slot_of.get(id(t))
            if i is not None and self.views.get((i, tuple(t.shape))) is t:
                self.free.append(i)


class NoScratch:
    """Plain allocation (CUDA's caching allocator already recycles temporaries)."""

    def __init__(self, like: Tensor) -> None:
        self.dtype, self.device = like.dtype, like.device

    def get(self, shape: tuple[int, ...]) -> Tensor:
        return torch.empty(shape, dtype=self.dtype, device=self.device)

    def put(self, *ts: Tensor) -> None:
        pass


# ------------------------------------------------------------------ merge networks


@dataclass(frozen=True)
class Program:
    """A pruned comparator network: ``ops`` are ``(is_max, a, b, out)`` on wire ids (the
    inputs are wires ``0 .. n_inputs - 1``, op ``k`` writes wire ``n_inputs + k``), each op's
    result kept in the buffer ``buffers[k]`` of ``n_buffers``."""

    n_inputs: int
    ops: tuple[tuple[bool, int, int, int], ...]
    outputs: tuple[int, ...]
    buffers: tuple[int, ...]
    n_buffers: int


def _assign_buffers(
    ops: Sequence[tuple[bool, int, int, int]], n_inputs: int, outputs: Sequence[int]
) -> tuple[tuple[int, ...], int]:
    """A buffer for each op's result, reused once the wire it holds is dead: a wire last
    read by an op frees its buffer for that op's own result (an elementwise op may write
    over its input), outputs keep theirs to the end. A dozen live buffers instead of one
    per wire keep the band's working set small and spare the scratch bookkeeping."""
    last: dict[int, int] = {}
    for k, (_, a, b, _) in enumerate(ops):
        last[a] = last[b] = k
    free: list[int] = []
    held: dict[int, int] = {}
    buffers = []
    n_buffers = 0
    for k, (_, a, b, o) in enumerate(ops):
        for wire in {a, b}:
            if wire >= n_inputs and last[wire] == k and wire not in outputs:
                free.append(held.pop(wire))
        if not free:
            free.append(n_buffers)
            n_buffers += 1
        held[o] = free.pop()
        buffers.append(held[o])
    return tuple(buffers), n_buffers


@cache
def merge_program(m: int, n: int, ranks: tuple[int, ...]) -> Program:
    """Batcher's odd-even merge of two sorted lists (lengths ``m`` and ``n``, padded with
    ``+inf`` to a power of two and constant-folded), pruned to the outputs ``ranks``.

    Comparators whose result is not needed are dropped, and a comparator of which only the
    min (or only the max) is needed costs one op.
    """
    inf = -1
    ops: list[tuple[bool, int, int, int]] = []
    memo: dict[tuple[bool, int, int], int] = {}
    counter = [m + n]

    def op(is_max: bool, a: int, b: int) -> int:
        if a == inf:
            return inf if is_max else b
        if b == inf:
            return inf if is_max else a
        key = (is_max, min(a, b), max(a, b))
        if key not in memo:
            memo[key] = counter[0]
            ops.append((is_max, a, b, counter[0]))
            counter[0] += 1
        return memo[key]

    def oe_merge(a: list[int], b: list[int]) -> list[int]:
        if len(a) == 1:
            return [op(False, a[0], b[0]), op(True, a[0], b[0])]
        even = oe_merge(a[0::2], b[0::2])
        odd = oe_merge(a[1::2], b[1::2])
        res = [even[0]]
        for i in range(len(odd) - 1):
            res += [op(False, odd[i], even[i + 1]), op(True, odd[i], even[i + 1])]
        return [*res, odd[-1]]

    size = 1
    while size < max(m, n):
        size *= 2
    a = list(range(m)) + [inf] * (size - m)
    b = list(range(m, m + n)) + [inf] * (size - n)
    merged = [w for w in oe_merge(a, b) if w != inf]
    outputs = [merged[r] for r in ranks]
    need = set(outputs)
    kept = []
    for o in reversed(ops):
        if o[3] in need:
            kept.append(o)
            need.update(o[1:3])
    kept.reverse()
    # renumber the kept ops' results: op k writes wire m + n + k
    wire = {w: w for w in range(m + n)}
    for k, o in enumerate(kept):
        wire[o[3]] = m + n + k
    kept = [(f, wire[a_], wire[b_], wire[o]) for f, a_, b_, o in kept]
    outs = tuple(wire[o] for o in outputs)
    buffers, n_buffers = _assign_buffers(kept, m + n, outs)
    return Program(m + n, tuple(kept), outs, buffers, n_buffers)


def run_program(prog: Program, wires: Sequence[Tensor], ws: Scratch | NoScratch) -> list[Tensor]:
    """Run ``prog`` on ``wires``, its intermediates in ``prog.n_buffers`` tensors of ``ws``.
    The outputs belong to the caller (``ws.put`` them)."""
    shape = tuple(wires[0].shape)
    bufs = [ws.get(shape) for _ in range(prog.n_buffers)]
    w = [*wires, *(bufs[i] for i in prog.buffers)]
    for is_max, a, b, o in prog.ops:
        (torch.maximum if is_max else torch.minimum)(w[a], w[b], out=w[o])
    outputs = [w[o] for o in prog.outputs]
    kept = {id(t) for t in outputs}
    ws.put(*(t for t in bufs if id(t) not in kept))
    return outputs


_MERGE_5_5 = merge_program(5, 5, tuple(range(10)))
# The 5x5 median from a 20-element block and one more sorted 5-row lies in ranks 7..12
# of the block (see median_band).
_MERGE_10_10_MID = merge_program(10, 10, tuple(range(7, 13)))


# ------------------------------------------------------------------ buffers and bands


def reflect101(i: int, n: int) -> int:
    """Index of pixel ``i`` (possibly outside ``[0, n)``) under OpenCV's BORDER_REFLECT_101."""
    if n == 1:
        return 0
    while i < 0 or i >= n:
        i = -i if i < 0 else 2 * (n - 1) - i
    return i


def pad_reflect101(x: Tensor, r: int) -> Tensor:
    """``(B, H, W) -> (B, H + 2r, W + 2r)`` with the border reflected (reflect-101)."""
    H, W = x.shape[-2:]
    if r < H and r < W:  # torch's "reflect" is reflect-101, and much faster than gathers
        return F.pad(x[:, None], (r, r, r, r), mode="reflect")[:, 0]
    rows = torch.tensor([reflect101(i, H) for i in range(-r, H + r)], device=x.device)
    cols = torch.tensor([reflect101(i, W) for i in range(-r, W + r)], device=x.device)
    return x.index_select(-2, rows).index_select(-1, cols)


def _fold_dim(g: Tensor, r: int, dim: int, n: int) -> Tensor:
    """Fold the reflect-101 padding of ``r < n`` cells on each side of ``dim`` back: pad cell
    ``-k`` came from ``k``, pad cell ``n - 1 + k`` from ``n - 1 - k`` (``k = 1 .. r``)."""
    mid = g.narrow(dim, r, n)
    top = g.narrow(dim, 0, r).flip(dim)  # sources 1 .. r
    bottom = g.narrow(dim, n + r, r).flip(dim)  # sources n - 1 - r .. n - 2
    zeros = [0, 0] * (g.dim() - 1 - dim)
    return mid + F.pad(top, [*zeros, 1, n - 1 - r]) + F.pad(bottom, [*zeros, n - 1 - r, 1])


def fold_reflect101(gp: Tensor, x: Tensor, r: int) -> Tensor:
    """Adjoint of :func:`pad_reflect101`: add each padded cell's gradient to its source.

    With slices, flips and adds (no scatter): deterministic on CUDA, where
    ``reflection_pad2d_backward`` raises under ``torch.use_deterministic_algorithms``, and
    differentiable and vmappable as it is."""
    H, W = x.shape[-2:]
    if r < H and r < W:
        return _fold_dim(_fold_dim(gp, r, 1, H), r, 2, W)
    rows = torch.tensor([reflect101(i, H) for i in range(-r, H + r)], device=gp.device)
    cols = torch.tensor([reflect101(i, W) for i in range(-r, W + r)], device=gp.device)
    g = gp.new_zeros(gp.shape[0], H, W + 2 * r).index_add_(1, rows, gp)
    return gp.new_zeros(gp.shape[0], H, W).index_add_(2, cols, g)


def band_rows(total: int, row_bytes: int, least_bytes: int) -> int:
    """Rows per band for ``total`` rows: as few bands as keep each at least ``least_bytes``
    (and 8 rows), of equal heights. A band costs a few hundred op dispatches whatever its
    height, so a short last band would be mostly overhead."""
    least = max(8, least_bytes // row_bytes)
    n_bands = max(1, total // least)
    return -(-total // n_bands)


class Frame:
    """Geometry of the shared padded buffers for a batch of ``(H, W)`` maps."""

    def __init__(self, B: int, H: int, W: int, device: torch.device, pad: int = PAD) -> None:
        self.B, self.H, self.W, self.pad = B, H, W, max(pad, PAD)
        self.Hp, self.Wp = H + 2 * self.pad, W + 2 * self.pad
        self.lo, self.hi = self.pad, B * self.Hp - self.pad  # output rows of the tall view
        # compiled code gets one band: inductor fuses the filters, the bands would only
        # multiply the graph
        self.cpu = device.type == "cpu" and not torch.compiler.is_compiling()

    def new(self, like: Tensor, dtype: torch.dtype | None = None) -> Tensor:
        return torch.empty(
            (self.B, self.Hp, self.Wp), dtype=dtype or like.dtype, device=like.device
        )

    def interior(self, buf: Tensor) -> Tensor:
        P = self.pad
        return buf[:, P : P + self.H, P : P + self.W]

    def bands(self, even: bool, itemsize: int) -> Iterator[tuple[int, int]]:
        """Row ranges ``[r0, r1)`` of the tall view covering every map's interior rows: on
        the CPU :func:`band_rows` high (even), elsewhere one band."""
        total = self.hi - self.lo
        rows = total
        if self.cpu:
            rows = band_rows(total, self.Wp * itemsize, BAND_BYTES)
            rows += rows % 2
        r0 = self.lo
        while r0 < self.hi:
            r1 = min(r0 + rows, self.hi)
            if even and (r1 - r0) % 2:
                r1 += 1  # one spare row inside the last map's bottom padding
            yield r0, r1
            r0 = r1

    def fill_border(self, buf: Tensor, mode: str, value: float | int, halo: int) -> None:
        """Set the ``halo`` cells around each map's interior by the border rule."""
        H, W, P = self.H, self.W, self.pad
        if mode == "constant":
            buf[:, P - halo : P, :] = value
            buf[:, P + H : P + H + halo, :] = value
            buf[:, :, P - halo : P] = value
            buf[:, :, P + W : P + W + halo] = value
            return
        for k in range(1, halo + 1):
            top = 0 if mode == "replicate" else reflect101(-k, H)
            bottom = H - 1 if mode == "replicate" else reflect101(H - 1 + k, H)
            buf[:, P - k, P : P + W] = buf[:, P + top, P : P + W]
            buf[:, P + H - 1 + k, P : P + W] = buf[:, P + bottom, P : P + W]
        rows = slice(P - halo, P + H + halo)
        for k in range(1, halo + 1):
            left = 0 if mode == "replicate" else reflect101(-k, W)
            right = W - 1 if mode == "replicate" else reflect101(W - 1 + k, W)
            buf[:, rows, P - k] = buf[:, rows, P + left]
            buf[:, rows, P + W - 1 + k] = buf[:, rows, P + right]


BandFn = Callable[[Tensor, Tensor, Domain, "Scratch | NoScratch"], None]


@dataclass(frozen=True)
class Stage:
    """One banded filter: ``fn(x_band, out_band, domain, scratch)`` reads ``halo`` pixels around
    its output. ``border`` is the rule for pixels outside the map: ``"lo"`` / ``"hi"``
    (ignored by a max / a min), ``"zero"``, ``"replicate"`` or ``"reflect"`` (reflect-101)."""

    fn: BandFn
    halo: int
    border: str
    even: bool = False


def run_stage(
    frame: Frame,
    stage: Stage,
    src: Tensor,
    dst: Tensor,
    domain: Domain,
    prelude: Callable[[Tensor, Scratch | NoScratch], Tensor] | None = None,
    border_value: float | None = None,
) -> None:
    """Apply ``stage`` to the interior of ``src``, writing the interior of ``dst``.

    ``prelude`` maps each input band first (an elementwise map, so it may be fused here
    instead of making a pass of its own); ``border_value`` then overrides the constant the
    border is filled with (the value whose image under ``prelude`` is the border rule's).
    """
    h = stage.halo
    if border_value is not None:
        frame.fill_border(src, "constant", border_value, h)
    elif stage.border in ("lo", "hi", "zero"):
        value = {"lo": domain.lo, "hi": domain.hi, "zero": domain.zero}[stage.border]
        frame.fill_border(src, "constant", value, h)
    else:
        frame.fill_border(src, stage.border, 0, h)
    tin, tout = src.view(-1, frame.Wp), dst.view(-1, frame.Wp)
    P = frame.pad
    cols_in, cols_out = slice(P - h, P + frame.W + h), slice(P, P + frame.W)
    bands = list(frame.bands(stage.even, src.element_size()))
    rows = max(r1 - r0 for r0, r1 in bands) + 2 * h
    ws: Scratch | NoScratch = Scratch.for_band(src, rows * (frame.W + 2 * h)) or NoScratch(src)
    for r0, r1 in bands:
        x = tin[r0 - h : r1 + h, cols_in]
        if prelude is not None:
            x = prelude(x, ws)
        stage.fn(x, tout[r0:r1, cols_out], domain, ws)
        ws.put(x)


def invert(
    x: Tensor,
    max_depth: float,
    domain: Domain,
    ws: Scratch | NoScratch | None = None,
    out: Tensor | None = None,
) -> Tensor:
    """IP-Basic's inversion: ``max_depth - x`` where ``x > threshold``, else ``x``.

    As ``x s + max_depth (1 - s) / 2`` with the sign ``s = -1`` where ``x > threshold``,
    else ``+1``: ``x s`` and the second term are exact, so the sum rounds once, like
    ``max_depth - x``."""
    ws = ws or NoScratch(x)
    shape = tuple(x.shape)
    s = ws.get(shape)
    if domain.kind == "float":
        # s = clamp((2 c S - 2 x S) + 1, -1, 1): the difference is exact near c (and
        # |.| >= 16 when x != c), the + 1 is a separate op so that x == c gives +1
        k = 2 * domain.scale
        torch.mul(x, -k, out=s).add_(domain.threshold * k).add_(1).clamp_(-1, 1)
    else:
        domain.mask_above(x, out=s).mul_(-2).add_(1)
    t = torch.mul(x, s, out=out if out is not None else ws.get(shape))
    t.add_(s.mul_(-0.5 * max_depth).add_(0.5 * max_depth))
    ws.put(s)
    return t


# ------------------------------------------------------------------ morphology
# Each primitive returns a scratch tensor (the caller puts it back) or writes ``out``.


def _shape(x: Tensor, dim: int, size: int) -> tuple[int, ...]:
    shape = list(x.shape)
    shape[dim] = size
    return tuple(shape)


def cross(is_max: bool, x: Tensor, ws: Scratch | NoScratch, out: Tensor | None = None) -> Tensor:
    """Max (min) over the 3x3 cross; shrinks by 1 on every side."""
    f = torch.maximum if is_max else torch.minimum
    R, C = x.shape
    t = out if out is not None else ws.get((R - 2, C - 2))
    f(x[1:-1, 1:-1], x[:-2, 1:-1], out=t)
    f(t, x[2:, 1:-1], out=t)
    f(t, x[1:-1, :-2], out=t)
    return f(t, x[1:-1, 2:], out=t)


def window(
    is_max: bool,
    x: Tensor,
    win: int,
    dim: int,
    ws: Scratch | NoScratch | None = None,
    out: Tensor | None = None,
) -> Tensor:
    """Max (min) over ``x[c : c + win]`` along ``dim`` for every ``c``; shrinks ``dim`` by
    ``win - 1``. By doubling, windows of 1, 2, 4, ... and one op for the rest: ``O(log
    win)`` ops (3 for 5 or 7 taps). Intermediates live in ``ws`` (allocated without)."""
    f = torch.maximum if is_max else torch.minimum
    shifts = []
    w = 1
    while 2 * w <= win:
        shifts.append(w)
        w *= 2
    if w < win:
        shifts.append(win - w)
    if not shifts:  # a window of one
        return x if out is None else out.copy_(x)
    ws = ws or NoScratch(x)
    v = x
    for k, shift in enumerate(shifts):
        L = v.shape[dim] - shift
        last = k == len(shifts) - 1
        t = out if out is not None and last else ws.get(_shape(v, dim, L))
        f(v.narrow(dim, 0, L), v.narrow(dim, shift, L), out=t)
        if v is not x:
            ws.put(v)
        v = t
    return v


def square(
    is_max: bool, x: Tensor, radius: int, ws: Scratch | NoScratch, out: Tensor | None = None
) -> Tensor:
    """Max (min) over the full ``(2r+1) x (2r+1)`` square, separably (columns, then rows)."""
    h = window(is_max, x, 2 * radius + 1, 1, ws)
    v = window(is_max, h, 2 * radius + 1, 0, ws, out)
    ws.put(h)
    return v


def blend_fill(
    centre: Tensor, filled: Tensor, domain: Domain, ws: Scratch | NoScratch, out: Tensor
) -> Tensor:
    """``out = filled`` where ``centre < threshold``, else ``centre`` (exact, no bool ops).

    ``filled`` is overwritten. For floats, ``filled >= centre`` (a dilation), so a
    ``maximum`` of ``centre`` with ``filled`` or with a value below everything selects
    exactly; int64 keys use ``centre ^ ((centre ^ filled) & mask)``."""
    shape = tuple(centre.shape)
    if domain.kind == "float":  # filled + 0, or filled - 2^100 (below every depth)
        m = domain.mask_below(centre, out=ws.get(shape))
        filled.add_(m.sub_(1).mul_(-domain.low))
        ws.put(m)
        return torch.maximum(centre, filled, out=out)
    # int64 keys (no headroom for an offset): a bitwise select, mask = -1 where below
    mask = torch.bitwise_right_shift(centre, 32, out=ws.get(shape))
    mask.sub_(domain.below).clamp_(-1, 0)
    torch.bitwise_xor(centre, filled, out=filled).bitwise_and_(mask)
    ws.put(mask)
    return torch.bitwise_xor(centre, filled, out=out)


def diamond_then_square(
    x: Tensor, radius: int, then_square: int, ws: Scratch | NoScratch, out: Tensor
) -> None:
    """Max over the diamond ``|i| + |j| <= radius`` dilated by the full square of radius
    ``then_square`` (``s``), written to ``out``; ``x`` has ``radius + s`` more pixels on
    every side. The element is the diamond dilated by the row of ``2 s + 1`` pixels (its
    row offset ``i``, ``|i| <= radius``, a run of ``2 (s + radius - |i|) + 1`` pixels), then
    by the column of ``2 s + 1``: one run of ``2 s + 1`` (by doubling), each wider run from
    the last by one op, two ops per ring of the diamond, and the column window (12 ops for
    radii 2 and 2, where the 3x3 crosses and then the square take 14)."""
    f = torch.maximum
    r, R, W = radius, x.shape[0], out.shape[1]
    # column c of the run at step t is centred on column c + s + t of x
    run = window(True, x, 2 * then_square + 1, 1, ws)
    # the diamond of runs so far (radius t): row c is centred on row c + t of x
    acc = run[:, r : r + W]
    for t in range(1, r + 1):
        grown = f(acc[:-2], acc[2:], out=ws.get((R - 2 * t, W)))
        wider = f(run[:, :-2], run[:, 2:], out=ws.get((R, run.shape[1] - 2)))
        ws.put(run)
        if t > 1:
            ws.put(acc)
        f(grown, wider[t : R - t, r - t : r - t + W], out=grown)
        run, acc = wider, grown
    window(True, acc, 2 * then_square + 1, 0, ws, out)
    ws.put(run, acc)


def stage_dilate_diamond(radius: int, then_square: int) -> BandFn:
    """Dilation by the diamond ``|i| + |j| <= radius`` (``radius`` 3x3 crosses), optionally
    followed by a full square dilation of radius ``then_square`` (halo: their sum), fused
    into one element (:func:`diamond_then_square`). With borders that ignore outside pixels
    the composition equals OpenCV's separate dilations: the structuring elements are
    convex and symmetric, so every pixel pair linked through an outside pixel is also
    linked through an inside one."""

    def fn(x: Tensor, out: Tensor, domain: Domain, ws: Scratch | NoScratch) -> None:
        if then_square:
            diamond_then_square(x, radius, then_square, ws, out)
            return
        v = x
        for k in range(radius):
            w = cross(True, v, ws, out if k == radius - 1 else None)
            if v is not x:
                ws.put(v)
            v = w

    return fn


def kernel_runs(kernel: Sequence[Sequence[bool]]) -> tuple[tuple[int, int, int], ...]:
    """The horizontal runs ``(row, first, last)`` of a ``(k, k)`` structuring element, as
    offsets from its centre."""
    r = len(kernel) // 2
    runs = []
    for i, row in enumerate(kernel):
        j = 0
        while j < len(row):
            if row[j]:
                j0 = j
                while j + 1 < len(row) and row[j + 1]:
                    j += 1
                runs.append((i - r, j0 - r, j - r))
            j += 1
    return tuple(runs)


def stage_kernel(is_max: bool, runs: tuple[tuple[int, int, int], ...], radius: int) -> BandFn:
    """Max (min) over any structuring element given by its :func:`kernel_runs` (halo
    ``radius``), as OpenCV's ``dilate`` (``erode``) with the anchor at the centre: each
    run is a window along the row, shared by the runs of equal length, then shifted."""
    f = torch.maximum if is_max else torch.minimum

    def fn(x: Tensor, out: Tensor, domain: Domain, ws: Scratch | NoScratch) -> None:
        h = radius
        rows, W = x.shape[0] - 2 * h, x.shape[1] - 2 * h
        windows: dict[int, Tensor] = {}
        for k, (di, j0, j1) in enumerate(runs):
            n = j1 - j0 + 1
            if n not in windows:
                windows[n] = window(is_max, x, n, 1)
            piece = windows[n][h + di : h + di + rows, h + j0 : h + j0 + W]
            if k == 0:
                out.copy_(piece)
            else:
                f(out, piece, out=out)

    return fn


def stage_square(is_max: bool, radius: int) -> BandFn:
    def fn(x: Tensor, out: Tensor, domain: Domain, ws: Scratch | NoScratch) -> None:
        square(is_max, x, radius, ws, out)

    return fn


def stage_fill(radius: int) -> BandFn:
    """Where the value is below the threshold, take the full square dilation's value."""

    def fn(x: Tensor, out: Tensor, domain: Domain, ws: Scratch | NoScratch) -> None:
        r = radius
        dil = square(True, x, r, ws)
        blend_fill(x[r:-r, r:-r], dil, domain, ws, out)
        ws.put(dil)

    return fn


def dilation_stages(kernel: Sequence[Sequence[bool]], then_square: int, border: str) -> list[Stage]:
    """Dilation by ``kernel`` (a ``(k, k)`` structuring element as nested host booleans, so
    that planning reads nothing from a device), then (``then_square``) a full square
    dilation of that radius, fused into one stage where the two compose exactly (diamonds
    and squares)."""
    r = len(kernel) // 2
    rows = [[bool(v) for v in row] for row in kernel]
    diamond = all(
        rows[i][j] == (abs(i - r) + abs(j - r) <= r)
        for i in range(2 * r + 1)
        for j in range(2 * r + 1)
    )
    if r and diamond:
        return [Stage(stage_dilate_diamond(r, then_square), r + then_square, border)]
    if r and all(all(row) for row in rows):
        return [Stage(stage_square(True, r + then_square), r + then_square, border)]
    stages = [Stage(stage_kernel(True, kernel_runs(rows), r), r, border)]
    if then_square:
        stages.append(Stage(stage_square(True, then_square), then_square, border))
    return stages


# ------------------------------------------------------------------ 5x5 median


def _row_sort5(x: Tensor, ws: Scratch | NoScratch) -> list[Tensor]:
    """Sorted windows of 5 consecutive columns: ``(R, W + 4) -> 5 x (R, W)`` (in ``ws``).

    Pairs are sorted once and shared by the 4-sorts two columns apart; the 5th element is
    inserted into the sorted 4 (16 ops per pixel).
    """
    R, W = x.shape[0], x.shape[1] - 4
    mn, mx = torch.minimum, torch.maximum
    lo = mn(x[:, :-1], x[:, 1:], out=ws.get((R, W + 3)))  # pair (c, c+1)
    hi = mx(x[:, :-1], x[:, 1:], out=ws.get((R, W + 3)))
    l0, l2, h0, h2 = lo[:, : W + 1], lo[:, 2:], hi[:, : W + 1], hi[:, 2:]
    a = mn(l0, l2, out=ws.get((R, W + 1)))
    d = mx(h0, h2, out=ws.get((R, W + 1)))
    b = mx(l0, l2, out=ws.get((R, W + 1)))
    c = mn(h0, h2, out=ws.get((R, W + 1)))
    ws.put(lo, hi)
    t = mn(b, c, out=ws.get((R, W + 1)))
    mx(b, c, out=c)
    ws.put(b)
    b = t  # a <= b <= c <= d: sorted columns c..c+3
    e = x[:, 4:]
    a_, b_, c_, d_ = a[:, :W], b[:, :W], c[:, :W], d[:, :W]
    s0 = mn(a_, e, out=ws.get((R, W)))
    s4 = mx(d_, e, out=ws.get((R, W)))
    s1 = mn(b_, e, out=ws.get((R, W)))
    mx(a_, s1, out=s1)
    s2 = mn(c_, e, out=ws.get((R, W)))
    mx(b_, s2, out=s2)
    s3 = mn(d_, e, out=ws.get((R, W)))
    mx(c_, s3, out=s3)
    ws.put(a, b, c, d)
    return [s0, s1, s2, s3, s4]


def _sixth_of_eleven(
    a: Sequence[Tensor], b: Sequence[Tensor], out: Tensor, ws: Scratch | NoScratch
) -> None:
    """6th smallest of sorted ``a`` (6) and sorted ``b`` (5): ``min_i max(a_i, b_{4-i})``
    over ``i = 0..4``, and ``a_5``."""
    mn, mx = torch.minimum, torch.maximum
    u = mx(a[0], b[4], out=ws.get(out.shape))
    v = mx(a[1], b[3], out=ws.get(out.shape))
    mn(u, v, out=u)
    for i in (2, 3, 4):
        mx(a[i], b[4 - i], out=v)
        mn(u, v, out=u)
    mn(u, a[5], out=out)
    ws.put(u, v)


def median_band(x: Tensor, out: Tensor, domain: Domain, ws: Scratch | NoScratch) -> None:
    """5x5 median of a band: ``x (n + 4, W + 4) -> out (n, W)``, ``n`` even.

    1. sort every horizontal run of 5 (``S_0 <= ... <= S_4``);
    2. output rows ``r`` and ``r + 1`` share the four rows ``r+1 .. r+4``: merge rows
       ``(r+1, r+2)`` and ``(r+3, r+4)`` into sorted 10s (every other row, each shared by two
       pairs of outputs), then merge those into the ranks 7..12 of the 20-element block:
       ranks 0..6 of the block are below the median of any 25 that contain it, 13..19 above;
    3. each output is the 6th smallest of those 6 and its own 5th row (row ``r`` or
       ``r + 5``). About 57 min/max per pixel.
    """
    n = x.shape[0] - 4
    S = _row_sort5(x, ws)
    P = run_program(_MERGE_5_5, [s[1 : n + 2 : 2] for s in S] + [s[2 : n + 3 : 2] for s in S], ws)
    G = run_program(_MERGE_10_10_MID, [p[:-1] for p in P] + [p[1:] for p in P], ws)
    ws.put(*P)
    _sixth_of_eleven(G, [s[0:n:2] for s in S], out[0::2], ws)
    _sixth_of_eleven(G, [s[5 : n + 5 : 2] for s in S], out[1::2], ws)
    ws.put(*G, *S)


# ------------------------------------------------------------------ 5-tap blur


def gaussian_taps(sigma: float | None) -> tuple[float, float, float]:
    """Taps ``(k0, k1, k2)`` of the symmetric 5-tap kernel ``[k0, k1, k2, k1, k0]``.

    ``None`` gives OpenCV's fixed ``sigma <= 0`` kernel ``[1, 4, 6, 4, 1] / 16``; otherwise
    ``exp(-i^2 / (2 sigma^2))`` normalised (OpenCV's and torchvision's formula).
    """
    if sigma is None:
        return 1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0
    w = [math.exp(-0.5 * (i / sigma) ** 2) for i in (2, 1, 0)]
    s = 2.0 * w[0] + 2.0 * w[1] + w[2]
    return w[0] / s, w[1] / s, w[2] / s


def blur_line(
    x: Tensor, taps: tuple[float, float, float], dim: int, ws: Scratch | NoScratch
) -> Tensor:
    k0, k1, k2 = taps
    L = x.shape[dim] - 4
    shape = _shape(x, dim, L)
    t = torch.add(x.narrow(dim, 0, L), x.narrow(dim, 4, L), out=ws.get(shape)).mul_(k0)
    u = torch.add(x.narrow(dim, 1, L), x.narrow(dim, 3, L), out=ws.get(shape))
    t.add_(u, alpha=k1)
    ws.put(u)
    return t.add_(x.narrow(dim, 2, L), alpha=k2)


def stage_blur(taps: tuple[float, float, float] | None, max_depth: float | None) -> BandFn:
    """Blur (rows then columns, as OpenCV's separable filter), written only where the
    value is above the threshold; with ``max_depth``, also the final inversion."""

    def fn(x: Tensor, out: Tensor, domain: Domain, ws: Scratch | NoScratch) -> None:
        centre = x[2:-2, 2:-2]
        if taps is None:
            z = centre
        else:
            h = blur_line(x, taps, 1, ws)
            z = blur_line(h, taps, 0, ws)
            ws.put(h)
            m = domain.mask_above(centre, out=ws.get(tuple(centre.shape)))
            z.mul_(m).add_(m.neg_().add_(1).mul_(centre))  # exact blend for a 0/1 mask
            ws.put(m)
        if max_depth is None:
            out.copy_(z)
        else:
            invert(z, max_depth, domain, ws, out)
        ws.put(z)

    return fn


def blur_adjoint(g: Tensor, taps: tuple[float, float, float]) -> Tensor:
    """Adjoint of the reflect-101 padded separable blur on ``(B, H, W)`` maps: spread each
    pixel's gradient over the padded map's taps, then fold the padding back."""
    H, W = g.shape[-2:]
    k0, k1, k2 = taps
    full = g.new_zeros(g.shape[0], H + 4, W + 4)
    rows = g.new_zeros(g.shape[0], H, W + 4)
    for a, k in ((0, k0), (1, k1), (2, k2), (3, k1), (4, k0)):
        rows[:, :, a : a + W].add_(g, alpha=k)
    for a, k in ((0, k0), (1, k1), (2, k2), (3, k1), (4, k0)):
        full[:, a : a + H, :].add_(rows, alpha=k)
    return fold_reflect101(full, g, 2)


# ------------------------------------------------------------------ extrapolation


def extrapolate(v: Tensor, domain: Domain, radius: int, pad: str) -> Tensor:
    """IP-Basic's extrapolation on ``(B, H, W)`` maps: fill each column above its first
    value ``> threshold`` with that value, then fill what is below the threshold from the
    full ``(2r+1)^2`` dilation (border ``pad``: ``"lo"`` or ``"zero"``). Not banded."""
    B, H, W = v.shape
    above = domain.mask_above(v).to(torch.uint8)
    first = above.argmax(dim=1, keepdim=True)  # (B, 1, W); 0 for an empty column
    top = (torch.arange(H, device=v.device).view(1, H, 1) < first).to(v.dtype)
    v = torch.addcmul(v * (1 - top), v.gather(1, first).expand_as(v), top)
    r = radius
    value = domain.lo if pad == "lo" else domain.zero
    p = v.new_full((B, H + 2 * r, W + 2 * r), value)
    p[:, r : r + H, r : r + W] = v
    dil = window(True, window(True, p, 2 * r + 1, 2), 2 * r + 1, 1).contiguous()
    return blend_fill(v, dil, domain, NoScratch(v), torch.empty_like(v))
