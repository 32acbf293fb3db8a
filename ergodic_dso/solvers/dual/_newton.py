"""The subproblem's dual, maximised by projected Newton steps batched over the steps, and
the two-direction model step of the outer iteration (:mod:`ergodic_dso.solvers.dual`)."""

from __future__ import annotations

import torch
from torch import Tensor

from ergodic_dso.solvers.dual._passes import Layout
from ergodic_dso.solvers.dual._tables import Tables


def dual_scalar(
    lay: Layout,
    g: Tensor,
    base: Tensor,
    r: Tensor,
    lam: Tensor,
    tau: float,
    dual_tol: Tensor,
    max_newton: int,
) -> tuple[Tensor, Tensor, int]:
    """:func:`dual_solve` when every step holds at most one constraint (``E == 1``).

    ``g (F*Tl, N)`` is each row's gradient field (zero where the row has no constraint).
    The dual is then one concave function of one multiplier per step, ``D'(lam) =
    sum_i E_{w_i}[g_i] - r`` decreasing; projected Newton steps ``lam <- max(0, lam + D' /
    (sum_i Var_{w_i}[g_i] / (1 + tau)))`` converge without a line search (the mean of ``g``
    under the tilted weights is a convex function of ``lam`` in the cases met here, and the
    outer iteration tolerates an inexact solve).

    Row ``f * Tl + j`` can only hold the constraint of its step ``j``, so the rows are
    viewed as ``(F, Tl, N)`` and the sums over agents are sums over the first axis (rows
    without a constraint contribute zero).
    """
    T = lay.Tl
    F = g.shape[0] // max(T, 1)
    ik = 1.0 / (1.0 + tau)
    g3 = g.view(F, T, -1)
    b3 = base.view(F, T, -1) * ik
    gk = g3 * ik
    reg = 1e-12 if base.dtype == torch.float64 else 1e-7
    steps = 0
    while True:
        z = torch.addcmul(b3, lam.view(1, T, 1), gk, value=-1.0)
        w = torch.softmax(z, -1)
        gw = g3 * w
        m = gw.sum(-1)  # (F, Tl)
        grad = m.sum(0) - r
        pg = torch.where(lam > 0, grad, grad.clamp_min(0.0))
        if steps >= max_newton or not bool((pg.abs() > dual_tol).any()):
            return torch.log_softmax(z, -1).view(F * T, -1), lam, steps
        steps += 1
        h = ((gw * gk).sum(-1) - m * m * ik).sum(0)
        lam = (lam + pg / (h + reg * (h.max() + 1e-30))).clamp_min(0.0)


def newton_direction(Hm: Tensor, pg: Tensor, reg: float, scale: Tensor) -> Tensor:
    """The projected Newton steps ``Hm^{-1} pg`` of a batch of steps: ``Hm (T, E, E)`` the
    dual's curvature on the free set (unit rows elsewhere) with ``reg scale`` on its
    diagonal, ``pg (T, E)``, ``scale (T, 1)``; ``(T, E)``.

    Where ``Hm`` is not positive definite (rounding in the covariances) its diagonal is
    shifted by ``1e3 reg scale``; where that fails too, the factor is partial and the step
    is the diagonal (Jacobi) one, ``pg_e / max(Hm_ee + shift, shift)`` (the twin of
    ``_numba.newton_direction``)."""
    L, info = torch.linalg.cholesky_ex(Hm)
    if not bool(info.any()):
        return torch.cholesky_solve(pg.unsqueeze(-1), L).squeeze(-1)
    shift = (1e3 * reg) * scale.expand_as(pg)
    shifted = Hm + torch.diag_embed(shift)
    L, info = torch.linalg.cholesky_ex(shifted)
    delta = torch.cholesky_solve(pg.unsqueeze(-1), L).squeeze(-1)
    bad = info > 0
    if bool(bad.any()):
        diag = torch.maximum(torch.diagonal(shifted, dim1=-2, dim2=-1), shift)
        delta = torch.where(bad.unsqueeze(-1), pg / diag, delta)
    return delta


def dual_solve(
    lay: Layout,
    G: Tensor,
    base: Tensor,
    r: Tensor,
    lam: Tensor,
    tau: float,
    dual_tol: Tensor,
    max_newton: int,
) -> tuple[Tensor, Tensor, int]:
    """Maximise the subproblem's dual over ``lam >= 0`` by projected Newton steps.

    On the steps of ``lay``: ``G (F*Tl, S, N)`` gradient fields per slot, ``base (F*Tl, N)
    = log v + tau log w``, ``r (Tl*E,)``, ``lam (Tl*E,)`` the warm start.

    .. math:: z_i = (base_i - \\sum_e \\lambda_e g_{e,i}) / (1 + \\tau), \\quad
              D(\\lambda) = -(1 + \\tau) \\sum_i \\mathrm{lse}(z_i) - \\lambda \\cdot r

    The Newton step solves ``sum_i Cov_{w_i}(g) / (1 + tau) delta = grad D`` on the free set
    (``lam > 0`` or ``grad > 0``); it is shortened, per step, until the dual value does not
    decrease by more than its rounding (relative to its terms), and a step where no try
    succeeds is left as it is. Stops when the projected gradient (the linearised
    constraints' violation and the complementarity) is at most ``dual_tol``. Returns
    ``(log w'(lam), lam, steps)``.
    """
    T, E = lay.Tl, lay.E
    k = 1.0 + tau
    ik = 1.0 / k
    dt, dev = base.dtype, base.device
    FT = G.shape[0]
    scalar = G.shape[1] == 1  # one slot per row (always so when E == 1)
    gcon = lay.gcon
    gflat = gcon.reshape(-1)
    g1 = G[:, 0] if scalar else None
    zero = lam.new_zeros(1)
    reg = 1e-10 if dt == torch.float64 else 1e-6
    tiny = 1e-13 if dt == torch.float64 else 1e-6
    nE = T * E

    def primal(lam_flat: Tensor) -> tuple[Tensor, Tensor]:
        ls = torch.cat([lam_flat, zero])[gcon]  # (FT, S)
        if scalar:
            z = (base - ls * g1) * ik
        else:
            z = (base - torch.bmm(ls.unsqueeze(1), G).squeeze(1)) * ik
        return z, torch.logsumexp(z, -1)

    def value(lz: Tensor, lam_flat: Tensor) -> Tensor:
        v = lam_flat * r
        return -k * lz.view(-1, T).sum(0) - (v if E == 1 else v.view(T, E).sum(-1))

    z, lz = primal(lam)
    cur = value(lz, lam)
    failed = torch.zeros(T, dtype=torch.bool, device=dev)  # line search found no ascent
    steps = 0
    while True:
        w = torch.exp(z - lz.unsqueeze(-1))
        if scalar:
            gw = g1 * w
            m = gw.sum(-1, keepdim=True)  # (FT, 1)
        else:
            gw = G * w.unsqueeze(1)  # (FT, S, N)
            m = gw.sum(-1)  # (FT, S)
        grad = torch.zeros(nE + 1, dtype=dt, device=dev).index_add_(0, gflat, m.view(-1))
        grad = grad[:-1] - r
        freev = (lam > 0) | (grad > 0)
        pg = grad * freev
        pg_t = pg.abs() if E == 1 else pg.abs().view(T, E).amax(-1)
        live = (pg_t > dual_tol) & ~failed  # (T,) steps whose subproblem is not solved yet
        if steps >= max_newton or not bool(live.any()):
            break
        steps += 1
        if scalar:  # diagonal Hessian: the variances, per constraint
            var = (gw * g1).sum(-1) - m[:, 0] * m[:, 0]
            h = torch.zeros(nE + 1, dtype=dt, device=dev).index_add_(0, gflat, var)[:-1] * ik
            if E == 1:
                delta = pg / (h + reg * h.amax().clamp_min(1e-30))
            else:
                delta = pg / (h + reg * h.view(T, E).amax(-1).clamp_min(1e-30).repeat_interleave(E))
        else:
            cov = torch.bmm(gw, G.transpose(1, 2))
            cov = cov - m.unsqueeze(-1) * m.unsqueeze(1)
            H = torch.zeros(T * (E + 1) * (E + 1), dtype=dt, device=dev)
            H = H.index_add_(0, lay.hidx, cov.view(-1)).view(T, E + 1, E + 1)[:, :E, :E]
            fr = freev.view(T, E).to(dt)
            Hm = H * (fr.unsqueeze(-1) * fr.unsqueeze(1)) * ik
            scale = torch.diagonal(Hm, dim1=-2, dim2=-1).amax(-1, keepdim=True).clamp_min(1e-30)
            Hm.diagonal(dim1=-2, dim2=-1).add_((1.0 - fr) + reg * scale)  # Hm is fresh
            delta = newton_direction(Hm, pg.view(T, E), reg, scale).reshape(-1)
        livef = live.to(dt)
        alpha = livef  # per step: 0 for the solved ones (left as they are)
        # the rounding of the value is relative to its terms (each log-normaliser to about
        # eps (1 + |lse|): its weighty entries lie within a few units of it), not to their
        # cancelling sum; a gain below it cannot be seen, and the Newton step is then taken
        lr_ = (lam * r).abs()
        lr_ = lr_ if E == 1 else lr_.view(T, E).sum(-1)
        slack = tiny * (k * (1.0 + lz.abs()).view(-1, T).sum(0) + lr_)
        for _ in range(8):  # shorten the step where the dual value would fall
            a_e = alpha if E == 1 else alpha.repeat_interleave(E)
            cand = (lam + a_e * delta).clamp_min(0.0)
            zc, lzc = primal(cand)
            vc = value(lzc, cand)
            ok = vc >= cur - slack
            if bool(ok.all()):
                break
            alpha = alpha * (0.3 + 0.7 * ok.to(dt))
        okf = ok.to(dt)
        if bool(ok.all()):
            lam, z, lz, cur = cand, zc, lzc, vc
            continue
        # a step whose every try lowered the dual value is left as it is: its gain is below
        # the rounding of the value (a tiny projected gradient), and the next Newton step
        # from the same multipliers would be the same
        failed = failed | ~ok
        lam = lam + (okf if E == 1 else okf.repeat_interleave(E)) * (cand - lam)
        okr = okf.repeat(FT // T)
        z = z + okr.unsqueeze(-1) * (zc - z)
        lz = lz + okr * (lzc - lz)
        cur = cur + okf * (vc - cur)
    return z - lz.unsqueeze(-1), lam, steps


def model_step(
    tb: Tables,
    lay: Layout,
    w: Tensor,
    lr: Tensor,
    wt: Tensor,
    c: Tensor,
    s: Tensor,
    lam_e: Tensor,
    rho: float,
    Dw: Tensor,
    Dc: Tensor,
) -> Tensor:
    """Per-step coefficients ``u (Tl, 2)`` of the step ``u_1 D_1 + u_2 D_2``.

    On the steps of ``lay``: ``w, lr = log w - log v, wt = w' (F*Tl, N)``, ``Dw (F*Tl,
    2, N)`` the directions (``D_1 = w' - w``, ``D_2`` the previous step), ``c (nbl, N)`` the
    blocks' fields ``tilde K w_j``, ``Dc (nbl, 2, N)`` their change along the directions,
    ``s, lam_e (Cl,)``. Along the directions ``s_b(u) = s_b + u . a_b + u^T B_b u`` exactly,
    with ``a_kb = D_k,i . c_b + w_i . Dc_kb`` and ``B_klb = D_k,i . Dc_lb``; linear for the
    other constraints. The merit
    ``sum KL + sum_e lam_e (s_e - 1) + rho / 2 sum_{e active} (s_e - 1)^2`` is modelled with
    KL to second order (Hessian ``diag(1 / w)``) and the penalty with ``s`` linearised; its
    minimiser, ``(1, 0)`` where the model is not convex, is clipped to the box ``[0.25, 4]
    x [-0.5, 2]`` and moved towards ``(1, 0)`` until the weights stay above a tenth of
    ``w'``.
    """
    T, F = lay.Tl, len(tb.free)
    dt = w.dtype
    nb = lay.blk.numel()
    tiny = torch.finfo(dt).tiny
    # (batched products with a single column are slow on the CPU: products and sums here)
    winv = (w > 0) / w.clamp_min(tiny)
    gf = (Dw * lr.unsqueeze(1)).sum(-1).view(F, T, 2).sum(0)  # (T, 2)
    Hf = torch.bmm(Dw * winv.unsqueeze(1), Dw.transpose(1, 2)).view(F, T, 2, 2).sum(0)
    Dwi = Dw.index_select(0, lay.bi)  # (nb, 2, N)
    a_ff = (Dwi * c.unsqueeze(1) + Dc * w.index_select(0, lay.bi).unsqueeze(1)).sum(-1)
    Bq = torch.bmm(Dwi, Dc.transpose(1, 2))  # (nb, 2, 2)
    parts = [a_ff]
    if lay.cx.shape[0]:
        parts.append((Dw.index_select(0, lay.xi) * lay.cx.unsqueeze(1)).sum(-1))
    if lay.mw.shape[0]:
        parts.append((Dw.index_select(0, lay.wi) * lay.mw.unsqueeze(1)).sum(-1))
    a = torch.cat(parts) if len(parts) > 1 else a_ff  # (Cl, 2)
    act = ((lam_e > 0) | (s > 1.0)).to(dt)
    coef = lam_e + rho * act * (s - 1.0)
    g = gf.index_add(0, lay.con_t, a * coef.unsqueeze(-1))
    H = Hf.index_add(0, lay.con_t, (rho * act)[:, None, None] * a.unsqueeze(-1) * a.unsqueeze(1))
    if nb:  # lam_e (B + B^T) / 2, twice
        H = H.index_add(0, lay.bt, lam_e[:nb, None, None] * (Bq + Bq.transpose(1, 2)))
    h00, h01, h10, h11 = H.view(T, 4).unbind(1)
    g0, g1 = g.unbind(1)
    det = h00 * h11 - h01 * h10
    ok = (h00 > 0) & (det > 1e-12 * h00 * h11)
    dd = det + (~ok).to(dt)
    # v = u - (1, 0): the departure from the subproblem's solution
    v0 = (h01 * g1 - h11 * g0) / dd - 1.0
    v1 = (h10 * g0 - h00 * g1) / dd
    ok = ok & torch.isfinite(v0) & torch.isfinite(v1)
    v0 = torch.where(ok, v0, 0.0).clamp(0.25 - 1.0, 4.0 - 1.0)
    v = torch.stack([v0, torch.where(ok, v1, 0.0).clamp(-0.5, 2.0)], -1)
    # positivity: w' + theta * delta >= w' / 10, delta the departure from w'
    delta = torch.bmm(v[lay.rowstep].unsqueeze(1), Dw).squeeze(1)  # (F*Tl, N)
    need = (-delta).clamp_min(0.0) / (0.9 * wt + tiny)  # above 1 where too long
    theta = 1.0 / need.amax(-1).view(F, T).amax(0).clamp_min(1.0)
    v = theta.unsqueeze(-1) * v
    return torch.stack([v[:, 0] + 1.0, v[:, 1]], -1)
