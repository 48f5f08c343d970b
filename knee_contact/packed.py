"""Arrays packed for a compiled call: any number of arrays as three.

numba unboxes every array argument of a call from Python, ~85 ns each (measured on this project's
kernels); the six-DOF cycle's compiled right-hand side took 41 arguments, ~3.5 us of its ~12 us,
and one six-DOF wrench 22. A :class:`Pack` lays its float arrays end to end in one float64
buffer and its integer and bool arrays in one int64 buffer, with a header row per entry: its
kind and rank, its offset and its shape. A compiled function takes the three arrays
(:attr:`Pack.args`) and views each entry back (:func:`fview1` ... :func:`iview1`, :func:`fscalar`,
:func:`iscalar`: a view, no copy), in the order the pack was made.

Written here because numba's own structures that hold arrays (jitclass, structref) are not
kept by its on-disk cache reliably (numba issues #6522, #10021), and the kernels must load from
the cache. What a kernel writes into a pack's views, Python reads from :attr:`Pack.views`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.core.imputils import impl_ret_borrowed
from numba.extending import intrinsic
from numba.np.arrayobj import make_array, populate_array

# The header's columns: code (rank * 2 + kind, kind 0 float, 1 integer), offset, then the shape
# (up to 4 axes, 1 where unused). A scalar is rank 0, one element.
_CODE, _OFFSET, _SHAPE = 0, 1, 2
MAX_RANK = 4


class PackError(ValueError):
    """An entry a pack cannot hold (a rank above 4, a dtype neither float nor integer nor bool)."""


class Pack:
    """``entries`` (arrays, Python floats or ints) packed in order: floats into one float64
    buffer :attr:`f`, integers and bools into one int64 buffer :attr:`i`, with the header
    :attr:`head` (k, 6) int64. :attr:`views` (k,) are numpy views of each entry in its buffer
    (a scalar's a (1,) view): what the compiled function writes there, Python reads back.
    The entries are copied in; a pack is not tied to the arrays it was made from."""

    def __init__(self, entries: Sequence[np.ndarray | float | int | bool]):
        kinds, arrays = [], []
        for k, e in enumerate(entries):
            a = np.asarray(e)
            if a.ndim > MAX_RANK:
                raise PackError(f"pack entry {k}: rank {a.ndim}, at most {MAX_RANK} expected")
            if a.dtype.kind == "f":
                kinds.append(0)
            elif a.dtype.kind in "iub":
                kinds.append(1)
            else:
                raise PackError(f"pack entry {k}: dtype {a.dtype}, expected float, integer or bool")
            arrays.append(a)
        sizes = [a.size for a in arrays]
        self.head = np.ones((len(arrays), _SHAPE + MAX_RANK), dtype=np.int64)
        ends = [0, 0]
        for k, (a, kind) in enumerate(zip(arrays, kinds, strict=True)):
            self.head[k, _CODE] = a.ndim * 2 + kind
            self.head[k, _OFFSET] = ends[kind]
            self.head[k, _SHAPE:_SHAPE + a.ndim] = a.shape
            ends[kind] += max(sizes[k], 1)
        self.f = np.zeros(ends[0])
        self.i = np.zeros(ends[1], dtype=np.int64)
        views = []
        for k, (a, kind) in enumerate(zip(arrays, kinds, strict=True)):
            buf = self.i if kind else self.f
            o = int(self.head[k, _OFFSET])
            v = buf[o:o + a.size]  # an empty entry keeps one element of room: its offset stays in the buffer
            v = v.reshape(a.shape) if a.ndim else v
            v[...] = a
            views.append(v)
        self.views: tuple[np.ndarray, ...] = tuple(views)
        self.args: tuple[np.ndarray, np.ndarray, np.ndarray] = (self.f, self.i, self.head)

    def __len__(self) -> int:
        return len(self.views)


# c_view(base, offset, shape): a C-contiguous view of a 1-D C buffer from an element offset, with
# a given shape (a tuple of ints), unchecked (the views below check). Written as an
# intrinsic because numba's reshape calls a C helper (numba_attempt_nocopy_reshape) that is not
# inlined: ~40 ns a view, against ~3 ns here, and a six-DOF call views some 25 entries. The view
# borrows the buffer's memory (its reference count taken), as numba's own slices do.
@intrinsic
def c_view(typingctx, base, offset, shape):
    if not (isinstance(base, types.Array) and base.ndim == 1 and base.layout == "C"
            and isinstance(offset, types.Integer) and isinstance(shape, types.UniTuple)
            and isinstance(shape.dtype, types.Integer)):
        return None
    view = base.copy(ndim=len(shape), layout="C")

    def codegen(context, builder, sig, args):
        ary = make_array(sig.args[0])(context, builder, args[0])
        out = make_array(view)(context, builder)
        shp = cgutils.unpack_tuple(builder, args[2])
        strides, step = [], ary.itemsize
        for n in reversed(shp):
            strides.append(step)
            step = builder.mul(step, n)
        populate_array(out, data=builder.gep(ary.data, [args[1]]), shape=shp, strides=strides[::-1],
                       itemsize=ary.itemsize, meminfo=ary.meminfo)
        return impl_ret_borrowed(context, builder, view, out._getvalue())

    return view(base, offset, shape), codegen


@njit("void(int64)", cache=True, nogil=True)
def _bad_entry(k):  # pragma: no cover - compiled
    raise ValueError("packed entry of another rank or kind than the compiled function expects")


# The views. Each checks the entry's rank and kind against what the compiled caller expects (a
# pack made in another order fails loudly, not with wrong numbers): one integer comparison; the
# raise is out of line. Each has one signature: without it numba compiles a version per literal
# entry index, ~0.3 s each (a six-DOF kernel views 24 entries).
@njit("int64(int64[:, ::1], int64, int64)", cache=True, nogil=True)
def _at(h, k, code):  # pragma: no cover - compiled
    if h[k, _CODE] != code:
        _bad_entry(k)
    return h[k, _OFFSET]


@njit("float64(float64[::1], int64[:, ::1], int64)", cache=True, nogil=True)
def fscalar(f, h, k):  # pragma: no cover - compiled
    """Entry k, a float scalar."""
    return f[_at(h, k, 0)]


@njit("int64(int64[::1], int64[:, ::1], int64)", cache=True, nogil=True)
def iscalar(i, h, k):  # pragma: no cover - compiled
    """Entry k, an integer scalar."""
    return i[_at(h, k, 1)]


@njit("float64[::1](float64[::1], int64[:, ::1], int64)", cache=True, nogil=True)
def fview1(f, h, k):  # pragma: no cover - compiled
    """Entry k, a float array (d0,)."""
    return c_view(f, _at(h, k, 2), (h[k, 2],))


@njit("int64[::1](int64[::1], int64[:, ::1], int64)", cache=True, nogil=True)
def iview1(i, h, k):  # pragma: no cover - compiled
    """Entry k, an integer array (d0,)."""
    return c_view(i, _at(h, k, 3), (h[k, 2],))


@njit("float64[:, ::1](float64[::1], int64[:, ::1], int64)", cache=True, nogil=True)
def fview2(f, h, k):  # pragma: no cover - compiled
    """Entry k, a float array (d0, d1)."""
    return c_view(f, _at(h, k, 4), (h[k, 2], h[k, 3]))


@njit("int64[:, ::1](int64[::1], int64[:, ::1], int64)", cache=True, nogil=True)
def iview2(i, h, k):  # pragma: no cover - compiled
    """Entry k, an integer array (d0, d1)."""
    return c_view(i, _at(h, k, 5), (h[k, 2], h[k, 3]))


@njit("float64[:, :, ::1](float64[::1], int64[:, ::1], int64)", cache=True, nogil=True)
def fview3(f, h, k):  # pragma: no cover - compiled
    """Entry k, a float array (d0, d1, d2)."""
    return c_view(f, _at(h, k, 6), (h[k, 2], h[k, 3], h[k, 4]))


@njit("float64[:, :, :, ::1](float64[::1], int64[:, ::1], int64)", cache=True, nogil=True)
def fview4(f, h, k):  # pragma: no cover - compiled
    """Entry k, a float array (d0, d1, d2, d3)."""
    return c_view(f, _at(h, k, 8), (h[k, 2], h[k, 3], h[k, 4], h[k, 5]))


__all__ = ["MAX_RANK", "Pack", "PackError", "c_view", "fscalar", "fview1", "fview2", "fview3", "fview4", "iscalar",
           "iview1", "iview2"]
