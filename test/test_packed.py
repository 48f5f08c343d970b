"""knee_contact.packed: arrays packed for a compiled call, viewed back in the compiled code."""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit

from knee_contact.packed import Pack, PackError, fscalar, fview1, fview2, fview3, fview4, iscalar, iview1, iview2


@njit(cache=False)
def _read(f, i, h):
    """Every entry of a pack of (float 1-4 D, int 1-2 D, float and int scalars), summed as the
    compiled code sees it, and its last float array scaled in place."""
    a, b, c, d = fview1(f, h, 0), fview2(f, h, 1), fview3(f, h, 2), fview4(f, h, 3)
    e, g = iview1(i, h, 4), iview2(i, h, 5)
    x, n = fscalar(f, h, 6), iscalar(i, h, 7)
    d *= 2.0
    return (a.sum(), b.sum(), c.sum(), c[1, 2, 3], d.shape[3], e.sum(), g[1, 0], x, n, b.shape[0])


@njit(cache=False)
def _wrong(f, i, h):
    return fview2(f, h, 0).sum()  # entry 0 is one-dimensional


def _entries():
    rng = np.random.default_rng(3)
    return [rng.normal(size=5), rng.normal(size=(3, 4)), rng.normal(size=(2, 3, 5)), rng.normal(size=(2, 1, 3, 2)),
            np.arange(6, dtype=np.int64), np.array([[True, False], [False, True]]), 0.25, 7]


def test_views_are_the_entries_and_writes_come_back():
    e = _entries()
    p = Pack(e)
    assert len(p) == 8 and p.f.dtype == np.float64 and p.i.dtype == np.int64
    for k in range(6):
        assert p.views[k].shape == np.shape(e[k]) and np.array_equal(p.views[k], e[k])
    assert p.views[6].tolist() == [0.25] and p.views[7].tolist() == [7]
    got = _read(*p.args)
    assert got[:3] == pytest.approx((e[0].sum(), e[1].sum(), e[2].sum()), rel=1e-13)  # numpy sums pairwise
    assert got[3:] == (e[2][1, 2, 3], 2, 15, 0, 0.25, 7, 3)
    assert np.array_equal(p.views[3], 2.0 * e[3])  # the compiled write, seen from Python
    assert np.array_equal(e[3], _entries()[3])  # the entries were copied in, not aliased


@njit(cache=False)
def _rows(f, i, h):
    return fview2(f, h, 1).shape[0], fview1(f, h, 2)[0]


def test_an_empty_entry_is_viewed_as_empty():
    p = Pack([np.ones(2), np.zeros((0, 2)), np.array([7.0])])
    assert p.views[1].shape == (0, 2) and p.views[2].tolist() == [7.0]
    assert _rows(*p.args) == (0, 7.0)


def test_an_entry_of_another_rank_is_refused_in_the_compiled_code():
    with pytest.raises(ValueError, match="rank or kind"):
        _wrong(*Pack([np.zeros(4)]).args)
    with pytest.raises(ValueError, match="rank or kind"):
        _wrong(*Pack([np.zeros((2, 2), dtype=np.int64)]).args)  # the right rank, the wrong kind


def test_entries_a_pack_cannot_hold_are_named():
    with pytest.raises(PackError, match="entry 1: rank 5"):
        Pack([np.zeros(1), np.zeros((1,) * 5)])
    with pytest.raises(PackError, match="entry 0: dtype complex128"):
        Pack([np.zeros(2, dtype=complex)])
