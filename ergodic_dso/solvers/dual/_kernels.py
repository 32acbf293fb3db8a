"""The kernel tables' arithmetic (:mod:`ergodic_dso.solvers.dual`): augmented coordinates
whose product is a block's exponent, chunked scans that build blocks and read them while
they sit in cache, and the reusable per-thread workspace that holds them."""

from __future__ import annotations

import threading

import torch
from torch import Tensor

_CHUNK_BYTES = 1 << 21  # table bytes per chunk of a pass (about the L2 cache)
EXP_FLOOR = {torch.float32: -87.0, torch.float64: -700.0}  # exp below: (sub)normal, slow


_local = threading.local()


def workspace(numel: int, dtype: torch.dtype, device: torch.device, name: str) -> Tensor:
    """A flat buffer of at least ``numel`` elements, reused across solves (per thread)."""
    key = (name, dtype, str(device))
    store = getattr(_local, "buffers", None)
    if store is None:
        store = _local.buffers = {}
    buf = store.get(key)
    if buf is None or buf.numel() < numel:
        store.pop(key, None)
        buf = torch.empty(max(numel, 1), dtype=dtype, device=device)
        store[key] = buf
    return buf[:numel]


def release_workspace() -> None:
    """Free the kernel-table workspace that :func:`~ergodic_dso.solvers.dual.solve_dual`
    keeps in this thread."""
    _local.buffers = {}


def chunk(N: int, kdt: torch.dtype) -> int:
    """Blocks per chunk of a pass."""
    return max(1, _CHUNK_BYTES // (N * N * (torch.finfo(kdt).bits // 8)))


def augmented(
    xc: Tensor,
    ia: Tensor,
    ja: Tensor,
    t: Tensor,
    mu: Tensor,
    var: Tensor,
    logc: Tensor,
    kdt: torch.dtype,
) -> tuple[Tensor, Tensor]:
    """Coordinates ``(B, N, d + 2)`` and ``(B, d + 2, N)`` whose product is the exponent
    ``logc - |x_n - y_m|^2 / (2 var)`` of each block.

    With ``x = mu_i + x'``, ``y = mu_j + y'`` (``xc`` the centred particles ``(A, T, d, N)``)
    and ``D = mu_i - mu_j``: ``|x - y|^2 = |x' + D|^2 + |y' - D|^2 - |D|^2 - 2 x'.y'``, so the
    exponent is ``x'/var . y' + a_n + b_m`` with ``a_n = logc - |x'_n + D|^2 / (2 var)`` and
    ``b_m = (|D|^2 - |y'_m - D|^2) / (2 var)``. (The first is a transposed view.)
    """
    B, d, N = ia.numel(), xc.shape[2], xc.shape[3]
    # coordinate-major (B, d, N): elementwise work runs along N (a last axis of d = 2
    # defeats vectorisation)
    xi, xj = xc[ia, t], xc[ja, t]
    D = (mu[ia, t] - mu[ja, t]).unsqueeze(-1)  # (B, d, 1)
    h = (0.5 / var).unsqueeze(-1)  # (B, 1)
    ei, ej = xi + D, xj - D  # |x'|^2 + 2 D.x' + |D|^2 = |x' + D|^2, likewise for y'
    xt = torch.empty(B, d + 2, N, dtype=kdt, device=xc.device)  # xa, transposed
    ya = torch.empty(B, d + 2, N, dtype=kdt, device=xc.device)
    xt[:, :d] = xi * (2.0 * h).unsqueeze(-1)
    xt[:, d] = logc.unsqueeze(-1) - h * sum(ei[:, k] * ei[:, k] for k in range(d))
    xt[:, d + 1] = 1.0
    ya[:, :d] = xj
    ya[:, d] = 1.0
    ya[:, d + 1] = h * ((D * D).sum(1) - sum(ej[:, k] * ej[:, k] for k in range(d)))
    return xt.transpose(1, 2), ya


def scan(
    xa: Tensor, ya: Tensor, wi: Tensor, wj: Tensor, kdt: torch.dtype, table: Tensor | None
) -> tuple[Tensor, Tensor, Tensor]:
    """Build blocks chunk by chunk and read them while they are in cache.

    ``xa (B, N, d+2)``, ``ya (B, d+2, N)`` augmented coordinates, ``wi, wj (B, k, N)`` the
    weights of the blocks' two agents. Returns ``s (B, k) = w_i^T tilde K w_j``, ``c (B, k,
    N) = tilde K w_j`` and ``d (B, k, N) = tilde K^T w_i``; with ``table (B, N, N)`` the
    blocks are written into it, else built in a scratch buffer and dropped.
    """
    B, N = xa.shape[0], xa.shape[1]
    ch = chunk(N, kdt)
    floor = EXP_FLOOR[kdt]
    dev = xa.device
    scratch = None
    if table is None:
        scratch = workspace(min(ch, B) * N * N, kdt, dev, "scratch").view(-1, N, N)
    k = wj.shape[1]
    c = torch.empty(B, k, N, dtype=kdt, device=dev)
    d = torch.empty(B, k, N, dtype=kdt, device=dev)
    wjk, wik = wj.to(kdt), wi.to(kdt)
    for s0 in range(0, B, ch):
        e = min(B, s0 + ch)
        sc = table[s0:e] if table is not None else scratch[: e - s0]
        torch.bmm(xa[s0:e], ya[s0:e], out=sc)
        sc.clamp_(min=floor).exp_()
        torch.bmm(wjk[s0:e], sc.transpose(1, 2), out=c[s0:e])
        torch.bmm(wik[s0:e], sc, out=d[s0:e])
    return (wik * c).sum(-1), c, d
