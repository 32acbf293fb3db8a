"""numba kernels of the dual solver's hot loops on the CPU (:mod:`ergodic_dso.solvers.dual`).

Imported only where numba is installed (:func:`ergodic_dso.solvers.dual._fused.kernels`);
:mod:`~ergodic_dso.solvers.dual._fused` wraps them as drop-in twins of the torch functions.
Every kernel works on numpy views of the solver's tensors, in their dtype (float32 or
float64), one thread.

**Fast exp.** ``exp(x) = 2^k exp(r)`` with ``k = round(x / ln 2)`` and ``r = x - k ln 2``
(``ln 2`` split in two parts, the first with trailing zero bits so that ``k ln2_hi`` is
exact), ``|r| <= ln(2) / 2``; ``exp(r)`` by its Taylor polynomial (degree 7 in float32,
truncation error ``r^8 / 8! < 6e-9``; degree 12 in float64, ``< 2e-16``), evaluated as ``1 +
(r + r^2 q(r))``; ``2^k`` by writing ``k`` into the exponent bits. Below the smallest
normal number it returns 0 (as a flushed subnormal), above ``88.37`` (float32) / ``709.43``
(float64) it saturates (2^127 and 2^1023 times ``exp(r)``). Measured relative error: at most
``1.5e-7`` (float32) and ``1e-15`` (float64) over the whole range
(``tests/solvers/test_fused.py`` checks it on a dense grid); ``torch.exp`` is within about
``1.2e-7`` / ``2.2e-16``. The loops that call it are compiled with FMA contraction only:
reassociation would undo the split reduction. The reductions (dot products) are compiled
with reassociation, so that they vectorise (partial sums, like a BLAS kernel's).

Why that accuracy is enough for the bound: every table entry is positive and within
``eps_exp`` (relative) of its value, so every field ``tilde K w`` and overlap ``w^T tilde K
w`` (sums of positive terms) is within ``eps_exp`` plus its summation error, the same
rounding the torch path has: the overlaps stay within about ``1e-6`` (float32) of the torch
path's, against tolerances of ``1e-5`` and above where float32 is used.
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic, overload

from ergodic_dso.solvers.dual._judge import judge_steps as _judge_steps

# exp and elementwise loops: FMA contraction only; reductions: reassociation too
_ELEM = {"contract"}
_SUM = {"contract", "reassoc", "nsz"}


def _bitcast(src, dst):
    @intrinsic
    def cast(typingctx, bits):
        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], context.get_value_type(dst))

        return dst(src), codegen

    return cast


# the float whose bits are the integer's (the integer converted to the width first)
_f32_bits = _bitcast(types.int32, types.float32)
_f64_bits = _bitcast(types.int64, types.float64)
_bits_f32 = _bitcast(types.float32, types.int32)
_bits_f64 = _bitcast(types.float64, types.int64)


@intrinsic
def _prefetch(typingctx, arr, idx):
    """Hint the CPU to fetch the cache line of ``arr[idx]`` (a 1-D array) for reading
    (``llvm.prefetch``; no effect on any value)."""

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(
            context, builder, aryty, ary, [args[1]], wraparound=False, boundscheck=False
        )
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0i8")
        # read (0), keep in all cache levels (3), data (1)
        builder.call(fn, [builder.bitcast(ptr, i8p), i32(0), i32(3), i32(1)])
        return context.get_dummy_value()

    return types.void(arr, idx), codegen


_PREFETCH_ROWS = 8  # a pass asks for the table row this many rows ahead of the one it reads
_PREFETCH_BYTES = 8 << 20  # ... where its tables hold more than this (beyond a cache's share)


_f4 = np.float32
_LO32, _HI32 = _f4(math.log(np.finfo(np.float32).tiny)), _f4(88.37)
_LO64, _HI64 = math.log(np.finfo(np.float64).tiny), 709.43
_LOG2E = 1.4426950408889634
_LOG2E32, _HALF32 = _f4(_LOG2E), _f4(0.5)
_LN2_HI32, _LN2_LO32 = _f4(0.693145751953125), _f4(1.428606765330187e-06)
_LN2_HI64, _LN2_LO64 = 6.93147180369123816490e-01, 1.90821492927058770002e-10
_C32 = tuple(_f4(1.0 / math.factorial(k)) for k in range(8))
_C64 = tuple(1.0 / math.factorial(k) for k in range(13))


@njit(error_model="numpy", fastmath=_ELEM)
def _exp32(x):
    xc = min(max(x, _LO32), _HI32)
    k = np.floor(xc * _LOG2E32 + _HALF32)
    r = (xc - k * _LN2_HI32) - k * _LN2_LO32
    q = _C32[7]
    for j in range(6, 1, -1):
        q = q * r + _C32[j]
    p = _f4(1.0) + (r + r * r * q)
    y = p * _f32_bits((np.int32(k) + np.int32(127)) << np.int32(23))
    return _f4(0.0) if x < _LO32 else y


@njit(error_model="numpy", fastmath=_ELEM)
def _exp64(x):
    xc = min(max(x, _LO64), _HI64)
    k = np.floor(xc * _LOG2E + 0.5)
    r = (xc - k * _LN2_HI64) - k * _LN2_LO64
    q = _C64[12]
    for j in range(11, 1, -1):
        q = q * r + _C64[j]
    p = 1.0 + (r + r * r * q)
    y = p * _f64_bits((np.int64(k) + np.int64(1023)) << np.int64(52))
    return 0.0 if x < _LO64 else y


def fast_exp(x):
    """``exp(x)`` (see the module docstring); a numba function of a float32 or float64."""
    raise NotImplementedError("fast_exp is compiled by numba only")


def _by_dtype(stub, f32, f64) -> None:
    """Compile calls of ``stub(x)`` to ``f32(x)`` or ``f64(x)`` by the type of ``x``."""

    @overload(stub)
    def typed(x):
        if x == types.float32:
            return lambda x: f32(x)
        if x == types.float64:
            return lambda x: f64(x)
        return None


_by_dtype(fast_exp, _exp32, _exp64)


_SQRT2_32 = _f4(math.sqrt(2.0))
_L32 = tuple(_f4(2.0 / (2 * k + 1)) for k in range(5))
_L64 = tuple(2.0 / (2 * k + 1) for k in range(12))


@njit(error_model="numpy", fastmath=_ELEM)
def _log32(x):
    b = _bits_f32(x)
    e = (b >> np.int32(23)) - np.int32(127)
    m = _f32_bits((b & np.int32(0x007FFFFF)) | np.int32(0x3F800000))  # in [1, 2)
    big = m > _SQRT2_32
    m = m * _f4(0.5) if big else m
    k = _f4(e + np.int32(1)) if big else _f4(e)
    f = m - _f4(1.0)
    t = f / (_f4(2.0) + f)
    z = t * t
    q = _L32[4]
    for j in range(3, 0, -1):
        q = q * z + _L32[j]
    y = k * _LN2_HI32 + (t * _L32[0] + (t * z * q + k * _LN2_LO32))
    return _f4(-np.inf) if x <= _f4(0.0) else y


@njit(error_model="numpy", fastmath=_ELEM)
def _log64(x):
    b = _bits_f64(x)
    e = (b >> np.int64(52)) - np.int64(1023)
    m = _f64_bits((b & np.int64(0x000FFFFFFFFFFFFF)) | np.int64(0x3FF0000000000000))
    big = m > 1.4142135623730951
    m = m * 0.5 if big else m
    k = np.float64(e + np.int64(1)) if big else np.float64(e)
    f = m - 1.0
    t = f / (2.0 + f)
    z = t * t
    q = _L64[11]
    for j in range(10, 0, -1):
        q = q * z + _L64[j]
    y = k * _LN2_HI64 + (t * _L64[0] + (t * z * q + k * _LN2_LO64))
    return -np.inf if x <= 0.0 else y


def fast_log(x):
    """``log(x)`` for positive normal ``x`` (``-inf`` at and below 0): ``x = 2^k m``, ``m``
    in ``[1/sqrt 2, sqrt 2)``, ``log m = 2 atanh(f / (2 + f))``, ``f = m - 1``, by its odd
    series (to ``t^9`` in float32, ``t^23`` in float64; ``|t| < 0.172``); a numba function
    of a float32 or float64."""
    raise NotImplementedError("fast_log is compiled by numba only")


_by_dtype(fast_log, _log32, _log64)


@njit(error_model="numpy", fastmath=_ELEM, cache=True)
def log_into(x, out):
    """``out[i] = fast_log(x[i])`` (1-D)."""
    for i in range(x.shape[0]):
        out[i] = fast_log(x[i])


def like(a, x):
    """``x`` in the array ``a``'s dtype (numba only)."""
    raise NotImplementedError("like is compiled by numba only")


@overload(like, inline="always")
def _like(a, x):
    dt = a.dtype

    def impl(a, x):
        return dt(x)

    return impl


def zero(a):
    """A zero of the array ``a``'s dtype (numba only)."""
    raise NotImplementedError("zero is compiled by numba only")


@overload(zero, inline="always")
def _zero(a):
    dt = a.dtype

    def impl(a):
        return dt(0)

    return impl


@njit(error_model="numpy", fastmath=_ELEM, cache=True)
def exp_into(x, out):
    """``out[i] = fast_exp(x[i])`` (1-D)."""
    for i in range(x.shape[0]):
        out[i] = fast_exp(x[i])


# ------------------------------------------------------------------------------- rows


@njit(error_model="numpy", fastmath=_ELEM, cache=True)
def exponent_row(x, ya, out):
    """``out[m] = sum_k x[k] ya[k, m]`` (``x (D,)``, ``ya (D, N)``), the ``k`` in order: a
    row of a table's exponent from augmented coordinates."""
    N = out.shape[0]
    for m in range(N):
        out[m] = x[0] * ya[0, m]
    for k in range(1, x.shape[0]):
        a = x[k]
        for m in range(N):
            out[m] += a * ya[k, m]


@njit(error_model="numpy", fastmath=_ELEM, cache=True)
def _exp_row(x, ya, floor, out):
    """``out[m] = exp(max(sum_k x[k] ya[k, m], floor))`` (``x (D,)``, ``ya (D, N)``)."""
    exponent_row(x, ya, out)
    for m in range(out.shape[0]):
        out[m] = fast_exp(max(out[m], floor))


@njit(error_model="numpy", fastmath=_SUM, cache=True)
def _row1(row, u, v, acc):
    """``row . v`` and ``acc += u row``, reading ``row`` once."""
    s = zero(row)
    for m in range(row.shape[0]):
        x = row[m]
        s += x * v[m]
        acc[m] += u * x
    return s


@njit(error_model="numpy", fastmath=_SUM, cache=True)
def _dot(a, b):
    s = zero(a)
    for m in range(a.shape[0]):
        s += a[m] * b[m]
    return s


@njit(error_model="numpy", cache=True)
def _products(row, n, wi, wj, c, d):
    """Row ``n`` of a table into the products of ``k`` weight sets: ``c[k, n] = row . wj[k]``
    and ``d[k] += wi[k, n] row`` (``wi, wj, c, d (k, N)``)."""
    for k in range(wi.shape[0]):
        c[k, n] = _row1(row, wi[k, n], wj[k], d[k])


# ----------------------------------------------------------------------------- blocks


@njit(error_model="numpy", fastmath=_SUM, inline="always")
def _take1(x, m, v, acc, u, s):
    """Entry ``x`` of column ``m`` into a row's product with ``v`` (returned: ``s + x
    v[m]``) and into ``acc += u x`` (inlined into the sweeps)."""
    acc[m] += u * x
    return s + x * v[m]


@njit(error_model="numpy", fastmath=_SUM, inline="always")
def _take2(x, m, v0, v1, acc0, acc1, u0, u1, s0, s1):
    """:func:`_take1` for two weight sets."""
    acc0[m] += u0 * x
    acc1[m] += u1 * x
    return s0 + x * v0[m], s1 + x * v1[m]


@njit(error_model="numpy", fastmath=_ELEM, cache=True)
def _acc2(acc, m, u0, x0, u1, x1):
    """``acc[m] += u0 x0``, then ``+= u1 x1``: two rows of a table into a column product in
    the rows' order, as row by row (no reassociation: this function's flags, which its
    instructions keep where LLVM inlines it)."""
    a = acc[m] + u0 * x0
    acc[m] = a + u1 * x1


@njit(error_model="numpy", fastmath=_SUM, cache=True)
def build_blocks(xt, ya, floor, wi, wj, table, store, c, d, s):
    """Build blocks from their augmented coordinates and read them while they are in cache.

    ``xt, ya (B, D, N)`` (the exponent of entry ``(n, m)`` is ``sum_k xt[b, k, n] ya[b, k,
    m]``), ``floor`` the exponent's floor; ``wi, wj (B, k, N)`` weights (``k`` may be 0).
    Writes ``c = tilde K w_j``, ``d = tilde K^T w_i (B, k, N)`` and ``s = w_i . c (B, k)``;
    with ``store`` the blocks into ``table (B, N, N)``, else each row is dropped once read.
    Where ``D = 4`` (particles in the plane) and ``k <= 2`` a row's exponent, ``exp`` and
    products are one sweep (``exp`` keeps its own flags: the reassociation allowed here
    reaches only the sums).
    """
    B, D, N = xt.shape
    kk = wi.shape[1]
    buf = np.empty(N, dtype=c.dtype)
    xa = np.empty(D, dtype=xt.dtype)
    for b in range(B):
        for k in range(kk):
            d[b, k, :] = 0
        if D == 4 and kk <= 2:
            y0, y1, y2, y3 = ya[b, 0], ya[b, 1], ya[b, 2], ya[b, 3]
            for n in range(N):
                a0, a1, a2, a3 = xt[b, 0, n], xt[b, 1, n], xt[b, 2, n], xt[b, 3, n]
                out = table[b, n] if store else buf
                if kk == 0:
                    for m in range(N):
                        e = a0 * y0[m] + a1 * y1[m] + a2 * y2[m] + a3 * y3[m]
                        out[m] = fast_exp(max(e, floor))
                elif kk == 1:
                    u, v, acc = wi[b, 0, n], wj[b, 0], d[b, 0]
                    s0 = zero(out)
                    for m in range(N):
                        e = a0 * y0[m] + a1 * y1[m] + a2 * y2[m] + a3 * y3[m]
                        x = fast_exp(max(e, floor))
                        out[m] = x
                        s0 = _take1(x, m, v, acc, u, s0)
                    c[b, 0, n] = s0
                else:
                    u0, u1, v0, v1 = wi[b, 0, n], wi[b, 1, n], wj[b, 0], wj[b, 1]
                    acc0, acc1 = d[b, 0], d[b, 1]
                    s0 = zero(out)
                    s1 = zero(out)
                    for m in range(N):
                        e = a0 * y0[m] + a1 * y1[m] + a2 * y2[m] + a3 * y3[m]
                        x = fast_exp(max(e, floor))
                        out[m] = x
                        s0, s1 = _take2(x, m, v0, v1, acc0, acc1, u0, u1, s0, s1)
                    c[b, 0, n] = s0
                    c[b, 1, n] = s1
        else:
            for n in range(N):
                for k in range(D):
                    xa[k] = xt[b, k, n]
                out = table[b, n] if store else buf
                _exp_row(xa, ya[b], floor, out)
                if kk:
                    _products(out, n, wi[b], wj[b], c[b], d[b])
        for k in range(kk):
            s[b, k] = _dot(wi[b, k], c[b, k])


@njit(error_model="numpy", cache=True)
def augmented_into(xc, ia, ja, t, mu, var, logc, xt, ya):
    """``_kernels.augmented`` for planar particles (``d = 2``), the same roundings: every
    value is the float64 expression the tensor operations evaluate, in their order and
    without contraction, then rounded to the tables' dtype. ``xc (A, T, 2, N)`` the
    centred particles, ``mu (A, T, 2)``, blocks ``(ia[b], ja[b], t[b])``, ``var, logc
    (B,)``; writes ``xt, ya (B, 4, N)`` (``xt`` the transposed ``xa``)."""
    B, N = ia.shape[0], xc.shape[3]
    dt = xt.dtype
    for b in range(B):
        ai, aj, tb = ia[b], ja[b], t[b]
        D0 = mu[ai, tb, 0] - mu[aj, tb, 0]
        D1 = mu[ai, tb, 1] - mu[aj, tb, 1]
        h = 0.5 / var[b]
        h2 = 2.0 * h
        dd = D0 * D0 + D1 * D1
        lc = logc[b]
        xi0, xi1 = xc[ai, tb, 0], xc[ai, tb, 1]
        xj0, xj1 = xc[aj, tb, 0], xc[aj, tb, 1]
        for n in range(N):
            a0, a1 = xi0[n], xi1[n]
            e0, e1 = a0 + D0, a1 + D1
            xt[b, 0, n] = dt.type(a0 * h2)
            xt[b, 1, n] = dt.type(a1 * h2)
            xt[b, 2, n] = dt.type(lc - h * (e0 * e0 + e1 * e1))
            xt[b, 3, n] = 1.0
            c0, c1 = xj0[n], xj1[n]
            f0, f1 = c0 - D0, c1 - D1
            ya[b, 0, n] = dt.type(c0)
            ya[b, 1, n] = dt.type(c1)
            ya[b, 2, n] = 1.0
            ya[b, 3, n] = dt.type(h * (dd - (f0 * f0 + f1 * f1)))


@njit(error_model="numpy", cache=True)
def boxes_into(XT, usable, big, lo, hi):
    """The bounding boxes ``lo, hi (A, T, d)`` of the usable particles of ``XT (A, T, d,
    N)`` (``usable (A, T, N)``; ``big`` and ``-big`` where none is)."""
    A, T, d, N = XT.shape
    for a in range(A):
        for t in range(T):
            for k in range(d):
                mn, mx = big, -big
                for n in range(N):
                    if usable[a, t, n]:
                        x = XT[a, t, k, n]
                        mn = x if x < mn else mn
                        mx = x if x > mx else mx
                lo[a, t, k] = mn
                hi[a, t, k] = mx


@njit(error_model="numpy", inline="always")
def _far_from(XT, usable, i, j, t, m, big):
    """The largest squared distance from the usable particles of agent ``i`` at step ``t``
    to particle ``m`` of agent ``j`` there (``-big`` where none is usable), summed over the
    coordinates in order as the tensor operations do."""
    d, N = XT.shape[2], XT.shape[3]
    top = -big
    for n in range(N):
        if usable[i, t, n]:
            acc = 0.0
            for k in range(d):
                dx = XT[i, t, k, n] - XT[j, t, k, m]
                acc += dx * dx
            top = acc if acc > top else top
    return top


@njit(error_model="numpy", cache=True)
def far_from_first(XT, usable, first_ok, ic, jc, tc, big, out):
    """``out[q]``: :func:`_far_from` the first usable particle of agent ``jc[q]`` at step
    ``tc[q]``, for agent ``ic[q]``."""
    for q in range(ic.shape[0]):
        i, j, t = ic[q], jc[q], tc[q]
        out[q] = _far_from(XT, usable, i, j, t, first_ok[j, t], big)


@njit(error_model="numpy", cache=True)
def _first_block(P, T, test):
    """The first ``p * T + t`` (row-major) with ``test[p, t]``, -1 where none."""
    for p in range(P):
        for t in range(T):
            if test[p, t]:
                return p * T + t
    return -1


@njit(error_model="numpy", cache=True)
def candidate_blocks(XT, usable, first_ok, lo, hi, mu, cov, pidx, ia, ja, var, logc, logb, thr,
                     big, hot):  # fmt: skip
    """``_tables._candidates``' tests and order for the agent pairs ``(ia[p], ja[p])``
    (``var, logc, logb, thr (P, T)``), the tensor operations' values and order: the box
    test (``d_min^2 = sum_k max(lo_j - hi_i, lo_i - hi_j, 0)^2 < thr``, candidates;
    ``d_max^2 < thr``, every entry above 1), the far-particle test on the candidates
    (:func:`far_from_first`) and the exact largest distance where it cannot decide, the
    Gaussian estimates (:func:`gauss_estimates`), and the candidates ordered hot ones
    (estimate ``>= hot``) first, each group step-major. The sums run over the coordinates
    in order, without contraction, as the tensor operations do. Returns ``(bad, hit, pair,
    a, b, t, var, logc, logb, n_hot)``: ``bad``/``hit`` the first block (``p * T + t``)
    whose boxes / particles put every entry above 1 (-1 where none; then the rest is
    empty), the candidates' fields ``(n,)``."""
    A, T, d, N = XT.shape
    P = ia.shape[0]
    cand = np.zeros((P, T), dtype=np.bool_)
    test = np.zeros((P, T), dtype=np.bool_)
    for p in range(P):
        i, j = ia[p], ja[p]
        for t in range(T):
            dmin = 0.0
            dmax = 0.0
            for k in range(d):
                g = max(lo[j, t, k] - hi[i, t, k], lo[i, t, k] - hi[j, t, k])
                g = g if g > 0.0 else 0.0
                sp = max(hi[j, t, k] - lo[i, t, k], hi[i, t, k] - lo[j, t, k])
                dmin += g * g
                dmax += sp * sp
            cand[p, t] = dmin < thr[p, t]
            test[p, t] = dmax < thr[p, t]
    ei = np.empty(0, dtype=ia.dtype)
    ef = np.empty(0)
    bad = _first_block(P, T, test)
    if bad >= 0:
        return bad, -1, ei, ei, ei, ei, ef, ef, ef, 0
    # the far-particle test on the candidates; the exact largest distance where it fails
    for p in range(P):
        i, j = ia[p], ja[p]
        for t in range(T):
            test[p, t] = False
            if not cand[p, t]:
                continue
            if not _far_from(XT, usable, i, j, t, first_ok[j, t], big) < thr[p, t]:
                continue  # a particle far enough: not every entry is above 1
            top = -big
            for m in range(N):
                if usable[j, t, m]:
                    far = _far_from(XT, usable, i, j, t, m, big)
                    top = far if far > top else top
            test[p, t] = top < thr[p, t]
    hit = _first_block(P, T, test)
    if hit >= 0:
        return -1, hit, ei, ei, ei, ei, ef, ef, ef, 0
    est = np.empty((P, T))
    gauss_estimates(mu, cov, ia, ja, var, logb, est)
    n = 0
    n_hot = 0
    for p in range(P):
        for t in range(T):
            if cand[p, t]:
                n += 1
                n_hot += est[p, t] >= hot
    o_pair, o_a = np.empty(n, dtype=ia.dtype), np.empty(n, dtype=ia.dtype)
    o_b, o_t = np.empty(n, dtype=ia.dtype), np.empty(n, dtype=ia.dtype)
    o_var, o_logc, o_logb = np.empty(n), np.empty(n), np.empty(n)
    q = 0
    for group in range(2):  # the hot blocks, then the others, each step-major
        for t in range(T):
            for p in range(P):
                if cand[p, t] and (est[p, t] >= hot) == (group == 0):
                    o_pair[q], o_a[q], o_b[q], o_t[q] = pidx[p], ia[p], ja[p], t
                    o_var[q], o_logc[q], o_logb[q] = var[p, t], logc[p, t], logb[p, t]
                    q += 1
    return -1, -1, o_pair, o_a, o_b, o_t, o_var, o_logc, o_logb, n_hot


@njit(error_model="numpy", fastmath=_SUM, cache=True)
def moments_into(XT, W, mu, cov):
    """Weighted means ``mu (K, A, T, d)`` and covariances ``cov (K, A, T, d, d)`` of the
    particles ``XT (A, T, d, N)`` under the ``K`` weight sets ``W (K, A, T, N)``:
    ``mu_k = sum_n w_n x_kn``, ``cov_kl = sum_n w_n (x_kn - mu_k)(x_ln - mu_l)``."""
    K, A, T, N = W.shape
    d = XT.shape[2]
    for k in range(K):
        for a in range(A):
            for t in range(T):
                w, x = W[k, a, t], XT[a, t]
                for i in range(d):
                    acc = 0.0
                    for n in range(N):
                        acc += x[i, n] * w[n]
                    mu[k, a, t, i] = acc
                for i in range(d):
                    for j in range(i + 1):
                        acc = 0.0
                        mi, mj = mu[k, a, t, i], mu[k, a, t, j]
                        for n in range(N):
                            acc += (x[i, n] - mi) * w[n] * (x[j, n] - mj)
                        cov[k, a, t, i, j] = acc
                        cov[k, a, t, j, i] = acc


@njit(error_model="numpy", cache=True)
def gauss_estimates(mu, cov, ia, ja, var, logb, out):
    """``out[p, t] = max_k N(mu_k[ia[p], t] - mu_k[ja[p], t]; 0, C_i + C_j + var[p, t] I)
    / b[p, t]`` (``b = exp(logb)``) over the ``K`` moment sets ``mu (K, A, T, d)``, ``cov
    (K, A, T, d, d)``: the overlaps of moment-matched Gaussians, by a Cholesky factor of the
    ``d x d`` covariance (:func:`_cholesky`; ``inf``, the blocks built first, where it is
    not positive definite)."""
    K, _, T, d = mu.shape
    P = ia.shape[0]
    S = np.empty((d, d))
    L = np.empty((d, d))
    z = np.empty(d)
    half_log_2pi = 0.5 * d * math.log(2.0 * math.pi)
    for p in range(P):
        i, j = ia[p], ja[p]
        for t in range(T):
            best = -np.inf
            for k in range(K):
                for r in range(d):
                    for c in range(d):
                        S[r, c] = cov[k, i, t, r, c] + cov[k, j, t, r, c]
                    S[r, r] += var[p, t]
                if not _cholesky(S, L, d):
                    best = np.inf
                    break
                quad = 0.0
                logdet = 0.0
                for r in range(d):  # L z = mu_i - mu_j
                    acc = mu[k, i, t, r] - mu[k, j, t, r]
                    for q in range(r):
                        acc -= L[r, q] * z[q]
                    z[r] = acc / L[r, r]
                    quad += z[r] * z[r]
                    logdet += 2.0 * math.log(L[r, r])
                v = -(half_log_2pi + 0.5 * logdet + 0.5 * quad) - logb[p, t]
                best = v if v > best else best
            out[p, t] = math.exp(best)


@njit(error_model="numpy", cache=True)
def _grid(x, lo, hi, G, cell, iv, occ):
    """The ``G x G`` grid over one cloud's bounding box ``[lo, hi]`` (``x (2, N)``,
    coordinate-major): ``cell[k, n]`` the column (``k = 0``) and row (``k = 1``) of particle
    ``n``, ``iv[k, 0/1, g]`` the least and largest coordinate ``k`` of the particles in
    column/row ``g`` (``+inf, -inf`` where it is empty), ``occ (G, G)`` the cells that hold
    a particle."""
    N = x.shape[1]
    occ[:, :] = False
    for k in range(2):
        span = hi[k] - lo[k]
        scale = G / span if span > 0 else 0.0
        for g in range(G):
            iv[k, 0, g] = np.inf
            iv[k, 1, g] = -np.inf
        for n in range(N):
            v = x[k, n]
            g = min(max(int((v - lo[k]) * scale), 0), G - 1)
            cell[k, n] = g
            iv[k, 0, g] = min(iv[k, 0, g], v)
            iv[k, 1, g] = max(iv[k, 1, g], v)
    for n in range(N):
        occ[cell[0, n], cell[1, n]] = True


@njit(error_model="numpy", fastmath=_ELEM, cache=True)
def _gaps(ivi, ivj, k, h, E):
    """``E[a, b] = exp(-h g_ab^2)``, ``g_ab`` the gap between the intervals of column/row
    ``a`` of one cloud and ``b`` of the other along coordinate ``k`` (about 0 where either
    is empty: its gap is infinite, and it holds no mass)."""
    G = E.shape[0]
    lo_j, hi_j = ivj[k, 0], ivj[k, 1]
    for a in range(G):
        lo_i, hi_i = ivi[k, 0, a], ivi[k, 1, a]
        row = E[a]
        for b in range(G):
            g = max(max(lo_j[b] - hi_i, lo_i - hi_j[b]), 0.0)
            row[b] = fast_exp(max(-h * g * g, -745.0))


@njit(error_model="numpy", fastmath=_SUM, cache=True)
def _sandwich(L, M, RT, occ, tmp, tmpT, out):
    """``out = L M RT`` for ``G x G`` matrices where ``occ`` (the cells of the other
    cloud that hold particles) is set, ``M`` sparse (a cloud's cell masses: at most one
    nonzero per particle), row by row (``tmp, tmpT`` buffers)."""
    G = M.shape[0]
    for a in range(G):
        for c in range(G):
            tmp[a, c] = 0.0
    for a in range(G):
        for b in range(G):
            x = M[a, b]
            if x != 0.0:
                for c in range(G):
                    tmp[a, c] += x * RT[b, c]
    for a in range(G):
        for c in range(G):
            tmpT[c, a] = tmp[a, c]
    for a in range(G):
        for c in range(G):
            if occ[a, c]:
                x = 0.0
                for b in range(G):
                    x += L[a, b] * tmpT[c, b]
                out[a, c] = x


@njit(error_model="numpy", cache=True)
def tile_fields(XT, lo, hi, Wc, a, b, t, var, logc, G, margin, floor, c0, d0, ub):
    """Upper bounds on the overlaps and fields of blocks from a grid over each cloud,
    without their tables (``_tables._pair_blocks``'s cold blocks, planar particles).

    ``XT (A, T, 2, N)`` the particles, ``lo, hi (A, T, 2)`` their bounding boxes, ``Wc (k,
    A, T, N)`` weight sets; block ``q`` pairs agent ``a[q]`` with ``b[q]`` at step ``t[q]``,
    its kernel ``exp(logc - |x - y|^2 / (2 var))``. Each cloud is cut into the ``G x G``
    cells of a grid over its box; for particles in columns ``a_x, b_x`` and rows ``a_y,
    b_y`` the kernel is at most ``C E_x[a_x, b_x] E_y[a_y, b_y]`` (``C = exp(logc)``,
    ``E = exp(-g^2 / (2 var))`` with ``g`` the gap between the columns' (rows') extents), so
    with ``M`` the clouds' cell masses ``tilde K w_j <= F_i[cell(n)]``, ``F_i = C E_x M_j
    E_y^T``, and ``w_i^T tilde K w_j <= sum M_i F_i``. Writes ``ub[q, k]`` that bound for
    weight set ``k``, and for the last set the fields' bounds ``c0[q, n] >= (tilde K
    w_j)_n`` and ``d0[q, m] >= (tilde K^T w_i)_m``; each is inflated by ``1 + margin`` and
    by the tables' floor ``floor`` (an entry is at least that) so that it bounds the
    tables' rounded values too."""
    nq, k, N = a.shape[0], Wc.shape[0], XT.shape[3]
    A, T = XT.shape[0], XT.shape[1]
    # every cloud's grid and cell masses once (a cloud is in several blocks): ``slot[a, t]``
    # its row in the arrays below, -1 where no block holds it
    slot = np.full((A, T), -1, dtype=np.int64)
    nc = 0
    for q in range(nq):
        for ag in (a[q], b[q]):
            if slot[ag, t[q]] < 0:
                slot[ag, t[q]] = nc
                nc += 1
    cells = np.empty((nc, 2, N), dtype=np.int64)
    ivs = np.empty((nc, 2, 2, G))
    occs = np.empty((nc, G, G), dtype=np.bool_)
    Ms = np.zeros((nc, k, G, G))
    sums = np.zeros((nc, k))
    for ag in range(A):
        for tq in range(T):
            r = slot[ag, tq]
            if r < 0:
                continue
            _grid(XT[ag, tq], lo[ag, tq], hi[ag, tq], G, cells[r], ivs[r], occs[r])
            cr = cells[r]
            for kk in range(k):
                w = Wc[kk, ag, tq]
                M = Ms[r, kk]
                sw = 0.0
                for n in range(N):
                    M[cr[0, n], cr[1, n]] += w[n]
                    sw += w[n]
                sums[r, kk] = sw
    Ex, Ey = np.empty((G, G)), np.empty((G, G))
    ExT, EyT, tmp = np.empty((G, G)), np.empty((G, G)), np.empty((G, G))
    F, Fd, tmpT = np.empty((G, G)), np.empty((G, G)), np.empty((G, G))
    up = 1.0 + margin
    for q in range(nq):
        ai, bj, tq = a[q], b[q], t[q]
        ri, rj = slot[ai, tq], slot[bj, tq]
        cell_i, iv_i, occ_i = cells[ri], ivs[ri], occs[ri]
        cell_j, iv_j, occ_j = cells[rj], ivs[rj], occs[rj]
        h = 0.5 / var[q]
        C = math.exp(logc[q])
        _gaps(iv_i, iv_j, 0, h, Ex)
        _gaps(iv_i, iv_j, 1, h, Ey)
        for g1 in range(G):
            for g2 in range(G):
                ExT[g1, g2] = Ex[g2, g1]
                EyT[g1, g2] = Ey[g2, g1]
        for kk in range(k):
            Mi, Mj = Ms[ri, kk], Ms[rj, kk]
            si, sj = sums[ri, kk], sums[rj, kk]
            _sandwich(Ex, Mj, EyT, occ_i, tmp, tmpT, F)  # F = E_x M_j E_y^T
            tot = 0.0
            for gx in range(G):
                for gy in range(G):
                    if occ_i[gx, gy]:
                        tot += Mi[gx, gy] * F[gx, gy]
            ub[q, kk] = up * C * tot + floor * si * sj
            if kk == k - 1:
                _sandwich(ExT, Mi, Ey, occ_j, tmp, tmpT, Fd)  # the transposed block's
                for n in range(N):
                    c0[q, n] = up * C * F[cell_i[0, n], cell_i[1, n]] + floor * sj
                    d0[q, n] = up * C * Fd[cell_j[0, n], cell_j[1, n]] + floor * si


@njit(error_model="numpy", inline="always")
def _fetch_ahead(Kb, Kn, more, n, N, step):
    """Prefetch the row ``_PREFETCH_ROWS`` rows after row ``n`` of table ``Kb``, in the next
    table ``Kn`` (where ``more``) once past ``Kb``'s last row: a pass streams its tables from
    memory, and the hardware prefetcher alone reads them below the machine's read rate."""
    ahead = n + _PREFETCH_ROWS
    if ahead < N:
        row = Kb[ahead]
    elif more:
        row = Kn[ahead - N]
    else:
        return
    for off in range(0, N, step):
        _prefetch(row, off)


@njit(error_model="numpy", fastmath=_SUM, cache=True)
def pass_blocks(K, blk, bi, bj, W, sel, c, d):
    """One pass: for every ``q`` with ``sel[q]``, ``c[q, k] = K[blk[q]] W[k, bj[q]]`` and
    ``d[q, k] = K[blk[q]]^T W[k, bi[q]]`` for the ``k`` weight sets of ``W (k, R, N)``,
    each table read once (two rows at a time for two weight sets, else row by row; both
    products and every weight set while the rows are in the L1 cache; the rows a few rows
    ahead prefetched); the other rows of ``c, d (nq, k, N)`` are left as they are. The row
    products' sums are vectorised (their order is the compiler's), the column products
    summed row after row."""
    nq = blk.shape[0]
    kk, N = W.shape[0], W.shape[2]
    step = max(64 // K.itemsize, 1)  # entries per 64-byte cache line
    nsel = 0
    for q in range(nq):
        nsel += sel[q]
    # prefetch only tables that stream from memory (in the cache it is pure overhead)
    fetch = nsel * N * N * K.itemsize > _PREFETCH_BYTES
    for q in range(nq):
        if not sel[q]:
            continue
        Kb = K[blk[q]]
        q2 = q + 1  # the next table read, for the prefetches past this one's end
        while q2 < nq and not sel[q2]:
            q2 += 1
        more = q2 < nq
        Kn = K[blk[q2]] if more else Kb
        i, j = bi[q], bj[q]
        for k in range(kk):
            d[q, k, :] = 0
        if kk == 1:
            v, acc = W[0, j], d[q, 0]
            for n in range(N):
                if fetch:
                    _fetch_ahead(Kb, Kn, more, n, N, step)
                row = Kb[n]
                u = W[0, i, n]
                s0 = zero(row)
                for m in range(N):
                    s0 = _take1(row[m], m, v, acc, u, s0)
                c[q, 0, n] = s0
        elif kk == 2:
            # two rows at a time: each entry of the weights and of the column products read
            # once for both (half the loads and stores of one row at a time, which bound the
            # pass in the cache); an odd table's last row alone
            v0, v1, acc0, acc1 = W[0, j], W[1, j], d[q, 0], d[q, 1]
            w0, w1 = W[0, i], W[1, i]
            for n in range(0, N - 1, 2):
                if fetch:
                    _fetch_ahead(Kb, Kn, more, n, N, step)
                    _fetch_ahead(Kb, Kn, more, n + 1, N, step)
                r0, r1 = Kb[n], Kb[n + 1]
                u00, u10, u01, u11 = w0[n], w1[n], w0[n + 1], w1[n + 1]
                s00 = zero(r0)
                s10 = zero(r0)
                s01 = zero(r0)
                s11 = zero(r0)
                for m in range(N):
                    x0, x1 = r0[m], r1[m]
                    _acc2(acc0, m, u00, x0, u01, x1)
                    _acc2(acc1, m, u10, x0, u11, x1)
                    a, b = v0[m], v1[m]
                    s00 += x0 * a
                    s10 += x0 * b
                    s01 += x1 * a
                    s11 += x1 * b
                c[q, 0, n] = s00
                c[q, 1, n] = s10
                c[q, 0, n + 1] = s01
                c[q, 1, n + 1] = s11
            if N % 2:
                n = N - 1
                row = Kb[n]
                s0 = zero(row)
                s1 = zero(row)
                for m in range(N):
                    s0, s1 = _take2(row[m], m, v0, v1, acc0, acc1, w0[n], w1[n], s0, s1)
                c[q, 0, n] = s0
                c[q, 1, n] = s1
        else:
            for n in range(N):
                if fetch:
                    _fetch_ahead(Kb, Kn, more, n, N, step)
                for k in range(kk):
                    c[q, k, n] = _row1(Kb[n], W[k, i, n], W[k, j], d[q, k])


# ------------------------------------------------------------------------- the dual


@njit(error_model="numpy", fastmath=_ELEM, cache=True)
def _tilt(base, g, lam, ik, z):
    """``z = (base - lam g) ik`` (``z (N,)``, ``base, g (N,)`` one row)."""
    for n in range(z.shape[0]):
        z[n] = base[n] * ik - lam * (g[n] * ik)


@njit(error_model="numpy", fastmath=_ELEM, cache=True)
def _shifted_exp(z, top, e):
    """``e = exp(z - top)``."""
    for n in range(z.shape[0]):
        e[n] = fast_exp(z[n] - top)


@njit(error_model="numpy", fastmath=_SUM, cache=True)
def _top(z):
    m = z[0]
    for n in range(1, z.shape[0]):
        m = max(m, z[n])
    return m


@njit(error_model="numpy", fastmath=_SUM, cache=True)
def _moments(e, g):
    """``sum e``, ``sum g e`` and ``sum g^2 e``."""
    s0 = zero(e)
    s1 = zero(e)
    s2 = zero(e)
    for n in range(e.shape[0]):
        x = e[n]
        y = g[n] * x
        s0 += x
        s1 += y
        s2 += g[n] * y
    return s0, s1, s2


@njit(error_model="numpy", fastmath=_ELEM, cache=True)
def _log_normalised(z, top, logs, out):
    """``out = z - top - logs`` (a log-softmax with its pieces)."""
    for n in range(z.shape[0]):
        out[n] = z[n] - top - logs


@njit(error_model="numpy", cache=True)
def dual_scalar(src, gidx, base, r, lam, ik, dtol, max_newton, reg, T, out):
    """The single-constraint dual (``_newton.dual_scalar``): projected Newton steps on one
    multiplier per step, all steps in lockstep (their regularisation shares the largest
    curvature). Row ``f T + t`` has the gradient field ``src[gidx[row]]`` and ``base (F*T,
    N)``; ``r, lam, dtol (T,)`` (``lam`` updated in place), ``ik = 1 / (1 + tau)``; writes
    the log-weights into ``out (F*T, N)``; returns the Newton steps made."""
    FT, N = base.shape
    F = FT // T
    z = np.empty(N, dtype=base.dtype)
    e = np.empty(N, dtype=base.dtype)
    pg = np.empty(T, dtype=base.dtype)
    h = np.empty(T, dtype=base.dtype)
    steps = 0
    while True:
        big = False
        for t in range(T):
            gs = zero(base)
            hs = zero(base)
            for f in range(F):
                row = f * T + t
                g = src[gidx[row]]
                _tilt(base[row], g, lam[t], ik, z)
                top = _top(z)
                _shifted_exp(z, top, e)
                s0, s1, s2 = _moments(e, g)
                _log_normalised(z, top, np.log(s0), out[row])
                m = s1 / s0
                gs += m
                hs += (s2 / s0) * ik - m * m * ik
            grad = gs - r[t]
            p = grad if lam[t] > 0 else max(grad, zero(base))
            pg[t] = p
            h[t] = hs
            if abs(p) > dtol[t]:
                big = True
        if steps >= max_newton or not big:
            return steps
        steps += 1
        hmax = h.max()
        for t in range(T):
            lam[t] = max(lam[t] + pg[t] / (h[t] + reg * (hmax + 1e-30)), 0.0)


@njit(error_model="numpy", cache=True)
def _primal(src, gsrc, gcon, base, t, T, lam_flat, ik, z, lz, only=None, lz_other=None):
    """``z_f = (base_f - sum_s lam[gcon_fs] G_fs) ik`` and ``lz_f = lse(z_f)`` for the rows
    ``f T + t`` of step ``t``, ``G_fs = src[gsrc_fs]`` (``lam_flat`` holds the step's
    multipliers at ``t E ..``; a slot without a constraint, ``gcon = T E``, has none). With
    ``only (F,)`` just the agents it marks; the others' ``lz_f`` are copied from
    ``lz_other`` and their ``z_f`` left as they are."""
    F, N = z.shape
    S = gsrc.shape[1]
    nE = lam_flat.shape[0]
    for f in range(F):
        if only is not None and not only[f]:
            lz[f] = lz_other[f]
            continue
        row = f * T + t
        zf = z[f]
        for n in range(N):
            zf[n] = base[row, n]
        for s in range(S):
            q = gcon[row, s]
            if q < nE:
                _axpy(-lam_flat[q], src[gsrc[row, s]], zf)
        _scale(zf, ik)
        top = _top(zf)
        lz[f] = top + np.log(_sum_exp(zf, top))


@njit(error_model="numpy", fastmath=_ELEM, cache=True)
def _axpy(a, x, y):
    for n in range(y.shape[0]):
        y[n] += a * x[n]


@njit(error_model="numpy", fastmath=_ELEM, cache=True)
def _scale(y, a):
    for n in range(y.shape[0]):
        y[n] *= a


@njit(error_model="numpy", fastmath=_SUM, cache=True)
def _sum_exp(z, top):
    s = zero(z)
    for n in range(z.shape[0]):
        s += fast_exp(z[n] - top)
    return s


@njit(error_model="numpy", cache=True)
def _cholesky(H, L, n):
    """``L L^T = H`` on the leading ``n x n`` blocks (lower ``L``); False where ``H`` is not
    positive definite."""
    for i in range(n):
        for j in range(i + 1):
            s = H[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0:
                    return False
                L[i, i] = np.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
        for j in range(i + 1, n):
            L[i, j] = 0
    return True


@njit(error_model="numpy", cache=True)
def _cholesky_solve(L, b, x, n):
    """``L L^T x = b`` on the leading ``n`` entries."""
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@njit(error_model="numpy", cache=True)
def newton_direction(H, L, g, x, n, reg, scale):
    """The projected Newton step ``x = H^{-1} g`` on the leading ``n`` entries, ``H`` the
    dual's curvature on the free set with ``reg scale`` already on its diagonal (``H`` and
    ``L`` are work arrays of at least ``n x n``; ``H``'s diagonal may be shifted in place).

    Where ``H`` is not positive definite (rounding in the covariances), the diagonal is
    shifted by ``1e3 reg scale`` and factorised again; where that fails too, the factor is
    partial and the step is the diagonal (Jacobi) one, ``x_a = g_a / max(H_aa, shift)``.
    Returns 0 (factorised), 1 (after the shift) or 2 (the diagonal step)."""
    if _cholesky(H, L, n):
        _cholesky_solve(L, g, x, n)
        return 0
    shift = 1e3 * reg * scale
    for a in range(n):
        H[a, a] += shift
    if _cholesky(H, L, n):
        _cholesky_solve(L, g, x, n)
        return 1
    for a in range(n):
        x[a] = g[a] / max(H[a, a], shift)
    return 2


@njit(error_model="numpy", cache=True)
def dual_matrix(src, gsrc, gcon, base, r, lam, ik, dtol, max_newton, T, E, reg, tiny, out):
    """The dual of several constraints per step (``_newton.dual_solve``), step by step
    (its steps are independent): projected Newton steps with a backtracking line search.

    Slot ``s`` of row ``f T + t`` has the gradient field ``src[gsrc[row, s]]`` and the flat
    constraint position ``gcon[row, s]`` (``T E`` for none); ``base (F*T, N)``, ``r, lam
    (T*E,)`` (``lam`` updated in place), ``dtol (T,)``; writes the log-weights into ``out
    (F*T, N)``; returns the most Newton steps any step made."""
    FT, S = gsrc.shape
    N = base.shape[1]
    F = FT // T
    dt = base.dtype
    k = 1.0 / ik
    nE = T * E
    z = np.empty((F, N), dtype=dt)
    zc = np.empty((F, N), dtype=dt)
    lz = np.empty(F, dtype=dt)
    lzc = np.empty(F, dtype=dt)
    w = np.empty(N, dtype=dt)
    m = np.empty((F, S), dtype=dt)
    grad = np.empty(E, dtype=dt)
    pg = np.empty(E, dtype=dt)
    fr = np.empty(E, dtype=dt)
    H = np.empty((E, E), dtype=dt)
    L = np.empty((E, E), dtype=dt)
    delta = np.empty(E, dtype=dt)
    pga = np.empty(E, dtype=dt)  # the step's gradient and solution on the free set
    dla = np.empty(E, dtype=dt)
    act = np.empty(E, dtype=np.int64)  # free set position -> constraint
    pos = np.empty(E, dtype=np.int64)  # constraint -> free set position, or -1
    slot = np.empty(S, dtype=np.int64)  # an agent's slots of free constraints
    slot_a = np.empty(S, dtype=np.int64)  # ... and their free set positions
    # the agents a Newton step moves (a free constraint among their slots): the others keep
    # their tilted weights, log-normaliser and moments, which are not computed again
    touch = np.empty(F, dtype=np.bool_)
    moved = np.empty(F, dtype=np.bool_)  # ... moved by the last step taken
    lam_c = lam.copy()
    most = 0
    for t in range(T):
        o = t * E
        _primal(src, gsrc, gcon, base, t, T, lam, ik, z, lz)
        cur = -k * lz.sum()
        for e in range(E):
            cur -= lam[o + e] * r[o + e]
        failed = False
        steps = 0
        moved[:] = True
        while True:
            # the moments of the fields under the tilted weights
            for f in range(F):
                if not moved[f]:
                    continue
                row = f * T + t
                _shifted_exp(z[f], lz[f], w)
                for s in range(S):
                    if gcon[row, s] < nE:  # (a slot without a constraint has no moment)
                        m[f, s] = _dot(src[gsrc[row, s]], w)
            for e in range(E):
                grad[e] = -r[o + e]
            for f in range(F):
                for s in range(S):
                    q = gcon[f * T + t, s]
                    if q < nE:
                        grad[q - o] += m[f, s]
            worst = 0.0
            for e in range(E):
                free = lam[o + e] > 0 or grad[e] > 0
                fr[e] = 1.0 if free else 0.0
                pg[e] = grad[e] * fr[e]
                worst = max(worst, abs(pg[e]))
            if steps >= max_newton or not (worst > dtol[t]) or failed:
                break
            steps += 1
            for f in range(F):
                touch[f] = False
                for s in range(S):
                    q = gcon[f * T + t, s]
                    if q < nE and 0 <= q - o < E and fr[q - o] > 0:
                        touch[f] = True
                        break
            # the Hessian of -D: sum_i Cov(g) / (1 + tau), on the free set
            if S == 1:  # diagonal: the variances
                H[:, :] = 0
                for f in range(F):
                    row = f * T + t
                    e1 = gcon[row, 0] - o
                    if gcon[row, 0] >= nE or e1 >= E or e1 < 0:
                        continue
                    _shifted_exp(z[f], lz[f], w)
                    g1 = src[gsrc[row, 0]]
                    H[e1, e1] += _dot3(g1, g1, w) - m[f, 0] * m[f, 0]
                hmax = 0.0
                for e in range(E):
                    H[e, e] *= ik
                    hmax = max(hmax, H[e, e])
                for e in range(E):
                    delta[e] = pg[e] / (H[e, e] + reg * max(hmax, 1e-30))
            else:
                # only the free constraints' rows: the others have zero rows and columns, a
                # unit diagonal and a zero step, so they are left out of the products and the
                # factorisation (the same sums in the same order: the same numbers)
                na = 0
                for e in range(E):
                    if fr[e] > 0:
                        pos[e] = na
                        act[na] = e
                        na += 1
                    else:
                        pos[e] = -1
                for a1 in range(na):
                    for a2 in range(na):
                        H[a1, a2] = 0
                for f in range(F):
                    row = f * T + t
                    nf = 0
                    for s1 in range(S):
                        q = gcon[row, s1]
                        if q >= nE or q - o >= E or q - o < 0 or pos[q - o] < 0:
                            continue
                        slot[nf] = s1
                        slot_a[nf] = pos[q - o]
                        nf += 1
                    if nf == 0:
                        continue
                    _shifted_exp(z[f], lz[f], w)
                    for u1 in range(nf):
                        s1 = slot[u1]
                        g1 = src[gsrc[row, s1]]
                        for u2 in range(u1 + 1):
                            s2 = slot[u2]
                            v = _dot3(g1, src[gsrc[row, s2]], w) - m[f, s1] * m[f, s2]
                            H[slot_a[u1], slot_a[u2]] += v
                            if u2 != u1:
                                H[slot_a[u2], slot_a[u1]] += v
                scale = 0.0
                for a1 in range(na):
                    for a2 in range(na):
                        H[a1, a2] *= ik
                    scale = max(scale, H[a1, a1])
                scale = max(scale, 1e-30)
                for a in range(na):
                    H[a, a] += reg * scale
                    pga[a] = pg[act[a]]
                newton_direction(H, L, pga, dla, na, reg, scale)
                for e in range(E):
                    delta[e] = dla[pos[e]] if pos[e] >= 0 else 0.0
            # shorten the step until the dual value does not fall by more than its rounding
            lr = 0.0
            for e in range(E):
                lr += abs(lam[o + e] * r[o + e])
            slack = 0.0
            for f in range(F):
                slack += 1.0 + abs(lz[f])
            slack = tiny * (k * slack + lr)
            alpha = 1.0
            ok = False
            for _ in range(8):
                for e in range(E):
                    lam_c[o + e] = max(lam[o + e] + alpha * delta[e], 0.0)
                _primal(src, gsrc, gcon, base, t, T, lam_c, ik, zc, lzc, touch, lz)
                vc = -k * lzc.sum()
                for e in range(E):
                    vc -= lam_c[o + e] * r[o + e]
                if vc >= cur - slack:
                    ok = True
                    break
                alpha *= 0.3
            if ok:
                for e in range(E):
                    lam[o + e] = lam_c[o + e]
                for f in range(F):
                    if touch[f]:
                        z[f] = zc[f]
                    moved[f] = touch[f]
                lz[:] = lzc
                cur = vc
            else:  # no ascent: the gain is below the value's rounding (left as it is)
                failed = True
        most = max(most, steps)
        for f in range(F):
            for n in range(N):
                out[f * T + t, n] = z[f, n] - lz[f]
    return most


@njit(error_model="numpy", fastmath=_SUM, cache=True)
def _dot3(a, b, c):
    s = zero(a)
    for n in range(a.shape[0]):
        s += a[n] * b[n] * c[n]
    return s


# ----------------------------------------------------------------- the outer step


@njit(error_model="numpy", fastmath=_ELEM, cache=True)
def _exp_rows(lt, keep, rowstep, l, wt):
    """``wt = exp(lt)`` on the rows of the live steps, ``exp(l)`` on the others."""
    FT, N = lt.shape
    for r in range(FT):
        src = lt[r] if keep[rowstep[r]] else l[r]
        out = wt[r]
        for n in range(N):
            out[n] = fast_exp(src[n])


@njit(error_model="numpy", fastmath=_ELEM, cache=True)
def _step_row(w, D1, D2, u0, u1, floor, dead, step, w_out, l_out):
    """One row of ``w + u_0 D_1 + u_1 D_2`` (floored at 0), the step and its log-weights
    (floored, plus ``dead``)."""
    for n in range(w.shape[0]):
        x = u0 * D1[n] + u1 * D2[n]
        step[n] = x
        y = max(w[n] + x, zero(w))
        w_out[n] = y
        l_out[n] = max(fast_log(y), floor) + dead[n]


@njit(error_model="numpy", fastmath=_SUM, cache=True)
def _model(w, lr, wt, Da, Db, cc, pc, c, s, lam, bi, bt, xi, cx, wi, mw, con_t, rowstep, rho, F,
           T):  # fmt: skip
    """The coefficients ``u (T, 2)`` of the two-direction step (``_newton.model_step``):
    ``Da, Db (F*T, N)`` the directions (``w' - w`` and the previous step), their fields
    ``cc[:, 1]`` and ``pc (nb, N)`` (``cc (nb, 2, N)`` the pass's), ``lr = log w - log v``,
    ``wt = w'``; ``c, s, lam`` the blocks' fields, the values and multipliers."""
    FT, N = w.shape
    nb, nx, nw = bi.shape[0], xi.shape[0], wi.shape[0]
    tiny = like(w, np.finfo(w.dtype).tiny)
    g = np.zeros((T, 2))
    H = np.zeros((T, 2, 2))
    for r in range(FT):  # (local sums: the row loops vectorise)
        t = rowstep[r]
        g0 = g1 = h00 = h01 = h11 = 0.0
        D0, D1, lrr, wr = Da[r], Db[r], lr[r], w[r]
        for n in range(N):
            x = wr[n]
            winv = 1.0 / max(x, tiny) if x > 0 else 0.0
            a0, a1 = D0[n], D1[n]
            g0 += a0 * lrr[n]
            g1 += a1 * lrr[n]
            h00 += a0 * winv * a0
            h01 += a0 * winv * a1
            h11 += a1 * winv * a1
        g[t, 0] += g0
        g[t, 1] += g1
        H[t, 0, 0] += h00
        H[t, 0, 1] += h01
        H[t, 1, 1] += h11
    H[:, 1, 0] = H[:, 0, 1]
    a = np.zeros((nb + nx + nw, 2))
    for b in range(nb):
        i, t = bi[b], bt[b]
        a0 = a1 = B00 = B01 = B10 = B11 = 0.0
        Di0, Di1, cb, wi_, E0, E1 = Da[i], Db[i], c[b], w[i], cc[b, 1], pc[b]
        for n in range(N):
            a0 += Di0[n] * cb[n] + E0[n] * wi_[n]
            a1 += Di1[n] * cb[n] + E1[n] * wi_[n]
            B00 += Di0[n] * E0[n]
            B01 += Di0[n] * E1[n]
            B10 += Di1[n] * E0[n]
            B11 += Di1[n] * E1[n]
        a[b, 0], a[b, 1] = a0, a1
        q = lam[b]
        H[t, 0, 0] += q * 2.0 * B00
        H[t, 0, 1] += q * (B01 + B10)
        H[t, 1, 0] += q * (B10 + B01)
        H[t, 1, 1] += q * 2.0 * B11
    for x in range(nx):
        a[nb + x, 0] = _dot(Da[xi[x]], cx[x])
        a[nb + x, 1] = _dot(Db[xi[x]], cx[x])
    for y in range(nw):
        a[nb + nx + y, 0] = _dot(Da[wi[y]], mw[y])
        a[nb + nx + y, 1] = _dot(Db[wi[y]], mw[y])
    for e in range(nb + nx + nw):
        t = con_t[e]
        act = 1.0 if (lam[e] > 0 or s[e] > 1.0) else 0.0
        coef = lam[e] + rho * act * (s[e] - 1.0)
        g[t, 0] += a[e, 0] * coef
        g[t, 1] += a[e, 1] * coef
        for k1 in range(2):
            for k2 in range(2):
                H[t, k1, k2] += rho * act * a[e, k1] * a[e, k2]
    v = np.zeros((T, 2))
    for t in range(T):
        h00, h01, h10, h11 = H[t, 0, 0], H[t, 0, 1], H[t, 1, 0], H[t, 1, 1]
        g0, g1 = g[t, 0], g[t, 1]
        det = h00 * h11 - h01 * h10
        ok = h00 > 0 and det > 1e-12 * h00 * h11
        dd = det if ok else det + 1.0
        # the departure from the subproblem's solution (1, 0)
        v0 = (h01 * g1 - h11 * g0) / dd - 1.0
        v1 = (h10 * g0 - h00 * g1) / dd
        ok = ok and np.isfinite(v0) and np.isfinite(v1)
        v[t, 0] = min(max(v0 if ok else 0.0, 0.25 - 1.0), 4.0 - 1.0)
        v[t, 1] = min(max(v1 if ok else 0.0, -0.5), 2.0)
    # positivity: w' + theta delta >= w' / 10
    need = np.ones(T)
    for r in range(FT):
        t = rowstep[r]
        v0, v1 = v[t, 0], v[t, 1]
        for n in range(N):
            delta = v0 * Da[r, n] + v1 * Db[r, n]
            if delta < 0:
                need[t] = max(need[t], -delta / (0.9 * wt[r, n] + tiny))
    u = np.empty((T, 2))
    for t in range(T):
        u[t, 0] = v[t, 0] / need[t] + 1.0
        u[t, 1] = v[t, 1] / need[t]
    return u


@njit(error_model="numpy", cache=True)
def advance(
    K, blk, bi, bj, bt, xi, cx, wi, mw, con_t, rowstep, dead, keep, lt, l, w, c, d, s, lam,
    lv, prev_w, prev_c, prev_d, has_prev, accelerate, rho, floor, F, T,
    l_out, w_out, c_out, d_out, s_out, pw_out, pc_out, pd_out,
):  # fmt: skip
    """One outer step of the live steps (``_loop._advance``): ``w' = exp(lt)`` on the steps
    with ``keep``, one pass at ``w'`` and ``w' - w`` over their blocks, the model step
    combining ``w' - w`` with the previous step (``prev_*``, where ``has_prev``), the fields
    by linearity. Writes the new log-weights, weights, fields, values and step into the
    ``*_out`` arrays (rows ``(F*T, N)``, blocks ``(nb, N)``)."""
    FT, N = l.shape
    nb, nx, nw = bi.shape[0], xi.shape[0], wi.shape[0]
    dt = w.dtype
    W = np.empty((2, FT, N), dtype=dt)
    _exp_rows(lt, keep, rowstep, l, W[0])
    for r in range(FT):
        for n in range(N):
            W[1, r, n] = W[0, r, n] - w[r, n]
    # the pass over the blocks of the live steps; the others keep their fields
    sel = np.empty(nb, dtype=np.bool_)
    cc = np.empty((nb, 2, N), dtype=dt)  # (the pass writes the rows it selects)
    dd = np.empty((nb, 2, N), dtype=dt)
    for b in range(nb):
        sel[b] = keep[bt[b]]
        if not sel[b]:
            cc[b, 0] = c[b]
            dd[b, 0] = d[b]
            cc[b, 1] = 0.0
            dd[b, 1] = 0.0
    pass_blocks(K, blk, bi, bj, W, sel, cc, dd)
    u = np.zeros((T, 2))
    u[:, 0] = 1.0
    if has_prev and accelerate:
        lr = l - lv
        u = _model(w, lr, W[0], W[1], prev_w, cc, prev_c, c, s, lam, bi, bt, xi, cx, wi, mw,
                   con_t, rowstep, rho, F, T)  # fmt: skip
    for t in range(T):
        if not keep[t]:
            u[t, 0] = 0.0
            u[t, 1] = 0.0
    # w + sum_k u_k D_k; the fields anchored on the fresh ones at w' = w + D_1
    fl = like(w, floor)
    for r in range(FT):
        u0 = like(w, u[rowstep[r], 0])
        u1 = like(w, u[rowstep[r], 1] if has_prev else 0.0)
        _step_row(w[r], W[1, r], prev_w[r] if has_prev else W[1, r], u0, u1, fl, dead[r],
                  pw_out[r], w_out[r], l_out[r])  # fmt: skip
    for b in range(nb):
        u0, u1 = u[bt[b], 0], u[bt[b], 1]
        for n in range(N):
            cn = cc[b, 0, n] + (u0 - 1.0) * cc[b, 1, n]
            dn = dd[b, 0, n] + (u0 - 1.0) * dd[b, 1, n]
            if has_prev:
                cn += u1 * prev_c[b, n]
                dn += u1 * prev_d[b, n]
            c_out[b, n] = cn
            d_out[b, n] = dn
            pc_out[b, n] = cn - c[b, n]
            pd_out[b, n] = dn - d[b, n]
    for b in range(nb):
        s_out[b] = _dot(w_out[bi[b]], c_out[b])
    for x in range(nx):
        s_out[nb + x] = _dot(w_out[xi[x]], cx[x])
    for y in range(nw):
        s_out[nb + nx + y] = _dot(w_out[wi[y]], mw[y])


@njit(error_model="numpy", cache=True)
def step_stats(lt, l, w, lv, s, con_t, F, T, tau):
    """Per local step: the largest ``s - 1`` (``-1`` without constraints), the Fisher norm
    ``(1 + tau) sqrt(sum w (lt - l)^2)`` of the subproblem's step, and the KL ``sum w (l -
    lv)``; ``(3, T)``."""
    FT, N = l.shape
    out = np.zeros((3, T))
    out[0, :] = -1.0
    for e in range(s.shape[0]):
        out[0, con_t[e]] = max(out[0, con_t[e]], s[e] - 1.0)
    for r in range(FT):
        t = r % T
        a = 0.0
        b = 0.0
        for n in range(N):
            x = w[r, n]
            q = lt[r, n] - l[r, n]
            a += x * q * q
            b += x * (l[r, n] - lv[r, n])
        out[1, t] += a
        out[2, t] += b
    for t in range(T):
        out[1, t] = (1.0 + tau) * np.sqrt(out[1, t])
    return out


@njit(error_model="numpy", fastmath=_SUM, cache=True)
def read_sum(x):
    """The sum of a 1-D array, vectorised: a probe of the memory read rate (benchmarks)."""
    s = zero(x)
    for i in range(x.shape[0]):
        s += x[i]
    return s


@njit(error_model="numpy", cache=True)
def subproblem_inputs(c, d, cx, mw, s, lam, flatpos, both, lv, l, tau, nE):
    """The subproblem's pieces (``_loop._subproblem``): the gradient fields' sources
    ``[c, d, cx, mw, 0] (nb + nb + nx + nw + 1, N)``, ``r = 1 + both s`` and the multipliers on
    the ``(T E,)`` grid, and ``base = lv + tau l``."""
    N = lv.shape[1]
    nb, nx, nw = c.shape[0], cx.shape[0], mw.shape[0]
    src = np.zeros((2 * nb + nx + nw + 1, N), dtype=lv.dtype)
    src[:nb] = c
    src[nb : 2 * nb] = d
    src[2 * nb : 2 * nb + nx] = cx
    src[2 * nb + nx : 2 * nb + nx + nw] = mw
    r = np.ones(nE, dtype=lv.dtype)
    lamg = np.zeros(nE, dtype=lv.dtype)
    for e in range(flatpos.shape[0]):
        q = flatpos[e]
        r[q] += both[q] * s[e]
        lamg[q] = lam[e]
    t = like(lv, tau)
    base = np.empty_like(lv)
    for i in range(lv.shape[0]):
        for n in range(N):
            base[i, n] = lv[i, n] + t * l[i, n]
    return src, r, lamg, base


@njit(error_model="numpy", fastmath=_SUM, cache=True)
def cold_bounds(W, bi, bj, c0, d0, wi0, wj0, alive, thr):
    """Upper bounds on the cold blocks' overlaps at the weights ``W (rows, N)``
    (``_passes.cold_check``): ``min(rho_j w_i . c0, rho_i d0 . w_j)``, ``rho = max_m w_m /
    w0_m`` (infinite where ``w0_m = 0 < w_m``); and which of the alive blocks exceed
    ``thr``."""
    n, N = c0.shape
    ub = np.empty(n, dtype=W.dtype)
    need = np.zeros(n, dtype=np.bool_)
    for b in range(n):
        wi, wj = W[bi[b]], W[bj[b]]
        ri = zero(W)
        rj = zero(W)
        si = zero(W)
        sj = zero(W)
        for m in range(N):
            if wi0[b, m] > 0:
                ri = max(ri, wi[m] / max(wi0[b, m], like(W, 1e-300)))
            elif wi[m] > 0:
                ri = like(W, np.inf)
            if wj0[b, m] > 0:
                rj = max(rj, wj[m] / max(wj0[b, m], like(W, 1e-300)))
            elif wj[m] > 0:
                rj = like(W, np.inf)
            si += wi[m] * c0[b, m]
            sj += d0[b, m] * wj[m]
        ub[b] = min(rj * si, ri * sj)
        need[b] = ub[b] > thr and alive[b]
    return ub, need


@njit(error_model="numpy", cache=True)
def cold_check(W, bi, bj, c0, d0, wi0, wj0, alive, thr, xt, ya, floor, ub):
    """The cold blocks' check (``_passes.cold_check``) in one kernel: their bounds
    (:func:`cold_bounds`) at the weights ``W (rows, N)`` into ``ub (n,)``; every alive block
    whose bound exceeds ``thr`` rebuilt from its augmented coordinates ``xt, ya (n, D, N)``
    (one :func:`build_blocks` sweep of that block, its table dropped) and evaluated exactly:
    its overlap into ``ub``, its fields at ``W`` into ``c0, d0 (n, N)`` and those weights
    into ``wi0, wj0`` (the bounds' new references, in place). Returns the number of blocks
    rebuilt."""
    n, N = c0.shape
    bound, need = cold_bounds(W, bi, bj, c0, d0, wi0, wj0, alive, thr)
    kdt = xt.dtype
    wi = np.empty((1, 1, N), dtype=kdt)
    wj = np.empty((1, 1, N), dtype=kdt)
    c = np.empty((1, 1, N), dtype=kdt)
    d = np.empty((1, 1, N), dtype=kdt)
    s = np.empty((1, 1), dtype=kdt)
    none = np.empty((0, N, N), dtype=kdt)
    built = 0
    for b in range(n):
        ub[b] = bound[b]
        if not need[b]:
            continue
        wi[0, 0, :] = W[bi[b]]
        wj[0, 0, :] = W[bj[b]]
        build_blocks(xt[b : b + 1], ya[b : b + 1], floor, wi, wj, none, False, c, d, s)
        c0[b] = c[0, 0]
        d0[b] = d[0, 0]
        wi0[b] = W[bi[b]]
        wj0[b] = W[bj[b]]
        ub[b] = s[0, 0]
        built += 1
    return built


# ------------------------------------------------------------------- the loop, compiled

# the judgement of the steps, the Python body's own function compiled
judge_steps = njit(error_model="numpy", cache=True)(_judge_steps)

# where a run of :func:`run_segment` stops (``_loop.Event`` names them)
(_EV_CHECK, _EV_DONE, _EV_DIVERGED, _EV_LAST, _EV_SHRINK, _EV_FAILED, _EV_END, _EV_PAUSE,
 _EV_PROMOTE) = range(9)


@njit(inline="always")
def _pmax(a, b):
    """Python's ``max(a, b)``: ``a`` unless ``b > a`` (so a NaN first stays)."""
    return b if b > a else a


@njit(error_model="numpy", cache=True)
def run_segment(
    K, blk, bi, bj, bt, xi, cx, wi, mw, con_t, rowstep, dead, flatpos, both, gsrc, gsrc0,
    gcon, E, F, Tl, lsteps, L, Wt, C, Dd, S, PW, PC, PD, cur, has_prev, lam, lv, lt,
    vprev, stall, stuck, live, tol, gtol, tau, rho, accelerate, max_newton, floor,
    reg_scalar, reg_matrix, tiny, it, tail, max_iter, pause_at, since_check, check_every,
    check_cold, n_pass, rest_viol, rest_finite, shrink, shrink_min, stall_max, dual_rel, gtol_floor,
    dual_floor, stalled, diverge, rec, rec_kl, fw, rows, cbi, cbj, c0, d0, wi0, wj0, alive, thr,
    s_cold, cxt, cya, kfloor,
):  # fmt: skip
    """Outer iterations of the loop on one layout (``_loop.run_loop``), until something
    the kernels cannot do is due: the same kernels, in the same order, on the same values
    as the loop's Python body, without returning to Python between iterations.

    The state of the live steps is in two buffers (``L, Wt (2, F*Tl, N)`` log-weights and
    weights, ``C, Dd (2, nb, N)`` fields, ``S (2, Cl)`` values, ``PW, PC, PD`` the previous
    step), ``cur`` the current one, each pass writing the other; ``lam (Cl,)`` the
    multipliers and ``lt (F*Tl, N)`` the subproblem's solution are updated in place, as are
    the per-step records ``vprev, stall, stuck, live (T,)``. A due check of the cold
    blocks is made here (:func:`cold_check` at the full weights ``fw (F*T, N)``, whose
    local ``rows`` take the current ones; ``thr`` the promotion threshold; ``cxt, cya``
    the blocks' augmented coordinates, ``kfloor`` their exponent's floor): the bounds and
    exact overlaps go into ``s_cold``, and the iteration goes on unless a block is to be
    promoted, which the loop does. From iteration ``it`` (its second half, from the
    convergence checks on, where ``tail``): per iteration the subproblem's dual, the
    per-step statistics and the judgement of every step (history into ``rec[it] =
    (violation, stationarity, dual steps, passes, live steps, Tl)`` and ``rec_kl[it,
    :Tl]``), then the pass and model step. Returns ``(event, it, cur, has_prev,
    since_check, n_pass, dual steps made, last iteration recorded, whether ``s_cold`` was
    written, tables the checks rebuilt)``; ``event`` is one of the ``_EV_*`` codes: blocks
    to promote after a check made here (``it``'s first half made), every step frozen,
    diverging multipliers, the last iteration, a smaller layout due (``it``'s pass made),
    non-finite iterates, the iterations spent, or a pause before iteration ``pause_at``
    (nothing of it made: the loop calls the run again, having had the chance to take a
    signal such as Ctrl-C, which Python handles only between calls).
    """
    FT, N = lv.shape
    nS = gsrc.shape[1]
    inner = 0
    last_rec = -1
    checked = False
    built = 0
    dtol = np.empty(Tl, dtype=lv.dtype)
    ik = like(lv, 1.0 / (1.0 + tau))
    keep = np.empty(Tl, dtype=np.bool_)
    done = np.empty(Tl, dtype=np.bool_)
    Fs = FT // max(Tl, 1)
    T = live.shape[0]
    while True:
        if not tail:
            if it >= max_iter:
                return (_EV_END, it, cur, has_prev, since_check, n_pass, inner, last_rec,
                        checked, built)
            if it >= pause_at:
                return (_EV_PAUSE, it, cur, has_prev, since_check, n_pass, inner, last_rec,
                        checked, built)
            l, w, c, d, s = L[cur], Wt[cur], C[cur], Dd[cur], S[cur]
            for j in range(Tl):
                dtol[j] = _pmax(dual_rel * vprev[lsteps[j]], dual_floor * tol)
            src, r, lamg, base = subproblem_inputs(
                c, d, cx, mw, s, lam, flatpos, both, lv, l, tau, Tl * E
            )
            if E == 1:
                ns = dual_scalar(src, gsrc0, base, r, lamg, ik, dtol, max_newton, reg_scalar,
                                 Tl, lt)  # fmt: skip
            else:
                ns = dual_matrix(src, gsrc, gcon, base, r, lamg, ik, dtol, max_newton, Tl, E,
                                 reg_matrix, tiny, lt)  # fmt: skip
            for e in range(lam.shape[0]):
                lam[e] = lamg[flatpos[e]]
            inner += ns
            stats = step_stats(lt, l, w, lv, s, con_t, Fs, Tl, tau)
            # the history: viol = max(max(viol_p, default=-1), rest_viol, 0), as Python's max
            viol = -1.0
            res = 0.0
            finite = rest_finite
            res_finite = True
            for j in range(Tl):
                viol = stats[0, j] if j == 0 else _pmax(viol, stats[0, j])
                res = stats[1, j] if j == 0 else _pmax(res, stats[1, j])
                res_finite = res_finite and np.isfinite(stats[1, j])
                finite = finite and np.isfinite(stats[2, j])
                rec_kl[it, j] = stats[2, j]
            viol = _pmax(_pmax(viol, rest_viol), 0.0)
            if not res_finite:
                res = np.nan
            n_live = 0
            for t in range(T):
                n_live += live[t]
            rec[it, 0], rec[it, 1], rec[it, 2] = viol, res, ns
            rec[it, 3], rec[it, 4], rec[it, 5] = n_pass, n_live, Tl
            last_rec = it
            if not (finite and res_finite):
                return (_EV_FAILED, it, cur, has_prev, since_check, n_pass, inner, last_rec,
                        checked, built)
            # the steps done
            judge_steps(lsteps, stats[0], stats[1], stats[2], vprev, stall, stuck, done, tol,
                        gtol, gtol_floor, stalled, stall_max)  # fmt: skip
            for j in range(Tl):
                keep[j] = not done[j]
                if done[j]:
                    live[lsteps[j]] = False
            any_live = False
            for t in range(T):
                any_live = any_live or live[t]
            since_check += 1
            if check_cold and (not any_live or it == max_iter - 1 or since_check >= check_every):
                since_check = 0
                w = Wt[cur]
                for r in range(FT):
                    fw[rows[r]] = w[r]
                built += cold_check(fw, cbi, cbj, c0, d0, wi0, wj0, alive, thr, cxt, cya, kfloor,
                                    s_cold)  # fmt: skip
                checked = True
                for b in range(s_cold.shape[0]):
                    if alive[b] and s_cold[b] > thr:  # blocks to promote: the loop's work
                        return (_EV_PROMOTE, it, cur, has_prev, since_check, n_pass, inner,
                                last_rec, checked, built)  # fmt: skip
        tail = False
        any_live = False
        for t in range(T):
            any_live = any_live or live[t]
        if not any_live:
            return (_EV_DONE, it, cur, has_prev, since_check, n_pass, inner, last_rec,
                    checked, built)
        top = lam[0] if lam.shape[0] else like(lam, -np.inf)
        for e in range(lam.shape[0]):  # torch's max: a NaN wins
            if np.isnan(lam[e]):
                top = lam[e]
                break
            top = _pmax(top, lam[e])
        if top > diverge:
            return (_EV_DIVERGED, it, cur, has_prev, since_check, n_pass, inner, last_rec,
                    checked, built)
        if it == max_iter - 1:
            return (_EV_LAST, it, cur, has_prev, since_check, n_pass, inner, last_rec,
                    checked, built)
        for j in range(Tl):
            keep[j] = live[lsteps[j]]
        o = 1 - cur
        mr = FT if has_prev else 0  # no previous step: empty, as ``_fused.advance`` passes
        mb = C.shape[1] if has_prev else 0
        pw, pc, pd = PW[cur][:mr], PC[cur][:mb], PD[cur][:mb]
        advance(K, blk, bi, bj, bt, xi, cx, wi, mw, con_t, rowstep, dead, keep, lt, L[cur],
                Wt[cur], C[cur], Dd[cur], S[cur], lam, lv, pw, pc, pd, has_prev, accelerate,
                rho, floor, F, Tl, L[o], Wt[o], C[o], Dd[o], S[o], PW[o], PC[o],
                PD[o])  # fmt: skip
        cur = o
        has_prev = True
        n_pass += 1
        n_live = 0
        for t in range(T):
            n_live += live[t]
        frozen = (Tl - n_live) * (FT * nS) // max(Tl, 1) * N
        if n_live <= shrink * Tl and frozen >= shrink_min:
            return (_EV_SHRINK, it, cur, has_prev, since_check, n_pass, inner, last_rec,
                    checked, built)
        it += 1


# ------------------------------------------------------------------------ the layout


@njit(error_model="numpy", cache=True)
def local_state(rows, blk, cons, l, w, c, d, s, lam, lv, pw, pc, pd, has_prev):
    """The live steps' state for :func:`run_segment`, gathered from the full state: its two
    buffers ``L, Wt (2, F*Tl, N)``, ``C, Dd (2, nb, N)``, ``S (2, Cl)`` and ``PW, PC, PD``
    (the previous step, zero where ``has_prev`` is false) with the local rows ``rows``,
    blocks ``blk`` and constraints ``cons`` of ``l, w, lv (F*T, N)``, ``c, d, pw, pc, pd``
    and ``s, lam`` in the first; the multipliers ``lam_l (Cl,)``, the reference
    ``lv_l (F*Tl, N)``, a zero subproblem solution ``lt`` and a copy of the full weights."""
    FT, N, nb, nc = rows.shape[0], l.shape[1], blk.shape[0], cons.shape[0]
    dt = l.dtype
    L = np.empty((2, FT, N), dtype=dt)
    Wt = np.empty((2, FT, N), dtype=dt)
    C = np.empty((2, nb, N), dtype=dt)
    Dd = np.empty((2, nb, N), dtype=dt)
    S = np.empty((2, nc), dtype=dt)
    PW = np.zeros((2, FT, N), dtype=dt)
    PC = np.zeros((2, nb, N), dtype=dt)
    PD = np.zeros((2, nb, N), dtype=dt)
    lam_l = np.empty(nc, dtype=dt)
    lv_l = np.empty((FT, N), dtype=dt)
    for r in range(FT):
        q = rows[r]
        L[0, r] = l[q]
        Wt[0, r] = w[q]
        lv_l[r] = lv[q]
        if has_prev:
            PW[0, r] = pw[q]
    for b in range(nb):
        q = blk[b]
        C[0, b] = c[q]
        Dd[0, b] = d[q]
        if has_prev:
            PC[0, b] = pc[q]
            PD[0, b] = pd[q]
    for e in range(nc):
        S[0, e] = s[cons[e]]
        lam_l[e] = lam[cons[e]]
    return L, Wt, C, Dd, S, PW, PC, PD, lam_l, lv_l, np.zeros((FT, N), dtype=dt), w.copy()


@njit(error_model="numpy", cache=True)
def leave_local(rows, blk, cons, l, w, c, d, s, lam, pw, pc, pd, Ll, Wl, Cl, Dl, Sl, laml, PWl,
                PCl, PDl, has_prev):  # fmt: skip
    """The local state written back into the full one, in place (``_loop._leave``): rows
    ``rows`` of ``l, w`` from ``Ll, Wl``, blocks ``blk`` of ``c, d`` from ``Cl, Dl``,
    constraints ``cons`` of ``s, lam`` from ``Sl, laml``; where ``has_prev``, the previous
    step ``pw, pc, pd`` zeroed and given the local one's rows and blocks."""
    for r in range(rows.shape[0]):
        l[rows[r]] = Ll[r]
        w[rows[r]] = Wl[r]
    for b in range(blk.shape[0]):
        c[blk[b]] = Cl[b]
        d[blk[b]] = Dl[b]
    for e in range(cons.shape[0]):
        s[cons[e]] = Sl[e]
        lam[cons[e]] = laml[e]
    if has_prev:
        pw[:] = 0
        pc[:] = 0
        pd[:] = 0
        for r in range(rows.shape[0]):
            pw[rows[r]] = PWl[r]
        for b in range(blk.shape[0]):
            pc[blk[b]] = PCl[b]
            pd[blk[b]] = PDl[b]


@njit(cache=True)
def _rank_in_group(key, groups):
    """Stable position of every entry of ``key`` among those with the same key (the order
    of appearance) and the largest group (``_passes._rank_in_group``)."""
    counts = np.zeros(max(groups, 1), dtype=np.int64)
    rank = np.empty(key.shape[0], dtype=np.int64)
    most = 0
    for e in range(key.shape[0]):
        k = key[e]
        rank[e] = counts[k]
        counts[k] += 1
        most = max(most, counts[k])
    return rank, most


@njit(cache=True)
def layout_maps(live, F, hot_bt, hot_bi, hot_bj, xt, xi_full, wt, wi_full):
    """The index maps of the layout of the ``live (T,)`` steps (``_passes.make_layout``):
    returns ``steps, rows, cons, blk, bi, bj, bt, xk, xi, wk, wi, con_t, flatpos, gsrc,
    gcon, runs (n, 3), E``; integers only, so the same as the tensor operations'."""
    T = live.shape[0]
    stepmap = np.full(T, -1, dtype=np.int64)
    Tl = 0
    for t in range(T):
        if live[t]:
            stepmap[t] = Tl
            Tl += 1
    steps = np.empty(Tl, dtype=np.int64)
    for t in range(T):
        if live[t]:
            steps[stepmap[t]] = t
    FTl = F * Tl
    rows = np.empty(FTl, dtype=np.int64)
    for f in range(F):
        for j in range(Tl):
            rows[f * Tl + j] = f * T + steps[j]
    nh, nx = hot_bt.shape[0], xt.shape[0]

    def pick(tt):
        n = 0
        for e in range(tt.shape[0]):
            n += live[tt[e]]
        out = np.empty(n, dtype=np.int64)
        n = 0
        for e in range(tt.shape[0]):
            if live[tt[e]]:
                out[n] = e
                n += 1
        return out

    blk, xk, wk = pick(hot_bt), pick(xt), pick(wt)
    nbl, nxl, nwl = blk.shape[0], xk.shape[0], wk.shape[0]
    cons = np.empty(nbl + nxl + nwl, dtype=np.int64)
    cons[:nbl] = blk
    cons[nbl : nbl + nxl] = nh + xk
    cons[nbl + nxl :] = nh + nx + wk
    bi = np.empty(nbl, dtype=np.int64)
    bj = np.empty(nbl, dtype=np.int64)
    bt = np.empty(nbl, dtype=np.int64)
    for q in range(nbl):
        b = blk[q]
        bi[q] = (hot_bi[b] // T) * Tl + stepmap[hot_bi[b] % T]
        bj[q] = (hot_bj[b] // T) * Tl + stepmap[hot_bj[b] % T]
        bt[q] = stepmap[hot_bt[b]]
    xi = np.empty(nxl, dtype=np.int64)
    for q in range(nxl):
        r = xi_full[xk[q]]
        xi[q] = (r // T) * Tl + stepmap[r % T]
    wi = np.empty(nwl, dtype=np.int64)
    for q in range(nwl):
        r = wi_full[wk[q]]
        wi[q] = (r // T) * Tl + stepmap[r % T]
    con_t = np.empty(nbl + nxl + nwl, dtype=np.int64)
    con_t[:nbl] = bt
    for q in range(nxl):
        con_t[nbl + q] = stepmap[xt[xk[q]]]
    for q in range(nwl):
        con_t[nbl + nxl + q] = stepmap[wt[wk[q]]]
    pos, E = _rank_in_group(con_t, max(Tl, 1))
    E = max(E, 1)
    flatpos = con_t * E + pos
    ns = 2 * nbl + nxl + nwl
    srows = np.empty(ns, dtype=np.int64)
    srcs = np.empty(ns, dtype=np.int64)
    scons = np.empty(ns, dtype=np.int64)
    for q in range(nbl):
        srows[q], srcs[q], scons[q] = bi[q], q, flatpos[q]
        srows[nbl + q], srcs[nbl + q], scons[nbl + q] = bj[q], nbl + q, flatpos[q]
    for q in range(nxl + nwl):
        srows[2 * nbl + q] = xi[q] if q < nxl else wi[q - nxl]
        srcs[2 * nbl + q] = 2 * nbl + q
        scons[2 * nbl + q] = flatpos[nbl + q]
    srank, S = _rank_in_group(srows, max(FTl, 1))
    S = max(S, 1)
    gsrc = np.full((FTl, S), 2 * nbl + nxl + nwl, dtype=np.int64)
    gcon = np.full((FTl, S), Tl * E, dtype=np.int64)
    for q in range(ns):
        gsrc[srows[q], srank[q]] = srcs[q]
        gcon[srows[q], srank[q]] = scons[q]
    # maximal runs of consecutive blocks: (first, end, offset)
    nr = 0
    for q in range(nbl):
        nr += q == 0 or blk[q] != blk[q - 1] + 1
    runs = np.empty((nr, 3), dtype=np.int64)
    r = -1
    for q in range(nbl):
        if q == 0 or blk[q] != blk[q - 1] + 1:
            r += 1
            runs[r, 0], runs[r, 2] = blk[q], q
        runs[r, 1] = blk[q] + 1
    return (steps, rows, cons, blk, bi, bj, bt, xk, xi, wk, wi, con_t, flatpos, gsrc, gcon,
            runs, E)  # fmt: skip


@njit(cache=True)
def layout_all(live, F, hot_bt, hot_bi, hot_bj, xt, xi_full, wt, wi_full, usable, cx_full,
               mw_full, neg, like_w):  # fmt: skip
    """:func:`layout_maps` and the layout's masks and fields in one call: also ``both
    (Tl*E,)`` (dtype of ``like_w``) 1 at the blocks' flat positions, ``dead (F*Tl, N)``
    float32 ``neg`` on the unusable particles of the local rows (``usable (F*T, N)``) and
    ``-0.0`` elsewhere (``(~usable) * neg``, as the tensor operations give it), ``rowstep
    (F*Tl,)`` the local step of every local row, and the fixed-partner fields and wall
    masses of the live steps, ``cx_full[xk]`` and ``mw_full[wk]``."""
    (steps, rows, cons, blk, bi, bj, bt, xk, xi, wk, wi, con_t, flatpos, gsrc, gcon, runs,
     E) = layout_maps(live, F, hot_bt, hot_bi, hot_bj, xt, xi_full, wt, wi_full)  # fmt: skip
    Tl, FTl, N = steps.shape[0], rows.shape[0], usable.shape[1]
    both = np.zeros(Tl * E, dtype=like_w.dtype)
    for q in range(blk.shape[0]):
        both[flatpos[q]] = 1.0
    dead = np.empty((FTl, N), dtype=np.float32)
    nz = np.float32(-0.0)
    for r in range(FTl):
        for n in range(N):
            dead[r, n] = nz if usable[rows[r], n] else neg
    rowstep = np.empty(FTl, dtype=np.int64)
    for r in range(FTl):
        rowstep[r] = r % max(Tl, 1)
    cx = np.empty((xk.shape[0], cx_full.shape[1]), dtype=cx_full.dtype)
    for q in range(xk.shape[0]):
        cx[q] = cx_full[xk[q]]
    mw = np.empty((wk.shape[0], mw_full.shape[1]), dtype=mw_full.dtype)
    for q in range(wk.shape[0]):
        mw[q] = mw_full[wk[q]]
    return (steps, rows, cons, blk, bi, bj, bt, xk, xi, wk, wi, con_t, flatpos, gsrc, gcon,
            runs, E, both, dead, rowstep, cx, mw)  # fmt: skip
