"""Plans that are motions: the temporal coupling of a :class:`~ergodic_dso.CouplingProblem`.

The per-step problem has no term linking step ``t`` to step ``t + 1``; :class:`Motion` adds
these families of constraints (``g <= 0`` when met, rows of ``T``):

* **speed of the intent**, for every free agent ``i`` and step ``t = 0..T-1``:

  .. math:: g = \\frac{|\\mu_i^t - \\mu_i^{t-1}|^2}{\\ell_i^2} - 1 \\le 0,
            \\qquad \\mu_i^{-1} = x_i^{now}, \\quad \\ell_i = v_i\\, dt

  (a second-order cone in the means; for particles ``mu`` is the weighted mean
  ``sum_n w_n x_n``);
* **acceleration of the intent** (optional, for the agents given a finite ``max_turn``):
  the step may change by at most ``a_i dt^2`` from one step to the next,

  .. math:: g = \\frac{|\\delta_i^t - \\delta_i^{t-1}|^2}{(a_i\\, dt^2)^2} - 1 \\le 0,
            \\qquad \\delta_i^t = \\mu_i^t - \\mu_i^{t-1}, \\quad
            \\delta_i^{-1} = v_i^{now}\\, dt

  (also a cone in the means: the intent's velocity changes by at most ``a_i dt`` per
  step, starting from the agent's observed velocity);
* **rate of the spread** (optional, for the Gaussian agents whose covariance is optimised
  and that have a finite ``max_spread_step``): with ``x = mu + L z`` (``z`` fixed, the
  sample paths of the interpolation below), the deviation ``L z`` of a path from the
  intent changes by ``(L^t - L^{t-1}) z``, whose mean square is ``||L^t - L^{t-1}||_F^2``:

  .. math:: g = \\frac{\\|L_i^t - L_i^{t-1}\\|_F^2}{c_i^2} - 1 \\le 0,
            \\qquad L_i^{-1} = \\text{the anchor (default: the reference's } L_i^0)

  so the spread cannot collapse or blow up faster than ``c_i`` per step (the strategies
  take ``c_i`` = the step bound ``v_i dt``: a spread that changes no faster than the agent
  can walk). Without it a sub-step's overlap can be met by widening the next step's
  spread instead of moving the intent;
* **safety between the steps**: the pair overlaps ``log <P_i, P_j> - log b_ij`` and the wall
  masses ``P_i(W) / p_wall - 1`` also at ``k = substeps`` interpolated instants
  ``s = 1/(k+1) .. k/(k+1)`` of every interval ``(t - 1, t)``, the first from the agents'
  current positions (see :func:`interpolate`); that first interval, the one the robot
  executes, is checked against :meth:`~ergodic_dso.CouplingProblem.first_interval_log_bounds`
  (a pair already closer than its bound may not come closer), its walls where the agent
  stands outside them (:meth:`~ergodic_dso.CouplingProblem.first_interval_checked`).

Why the sub-steps suffice: with the speed bound two agents move at most ``(v_i + v_j) dt``
relative to each other per step, so between two checked instants their relative intent moves
at most ``(v_i + v_j) dt / (k + 1)``. With ``k = 1`` in the bottleneck case study that is
``(1.5 + 1.8) 0.2 / 2 = 0.33 m``, below the contact distance of ``0.6 m``: the two intents
cannot pass through each other between checks without a checked instant at which they
are closer than half the contact distance, where the overlap bound fails. The same holds
for a wall thicker than ``v_i dt / (k + 1)`` plus the inflation radius. The recorded
pedestrians' 0.4 s steps and speed limits up to 3 m/s need ``k = 3``
(:func:`~ergodic_dso.studies.crowd_eval.study_substeps`).

The interpolation is that of sample paths: a Gaussian ``x = mu + L z`` with ``z`` held fixed
moves on a straight line, so the interpolated preference is ``N((1-s) mu^{t-1} + s mu^t,
L_s L_s^T)`` with ``L_s = (1-s) L^{t-1} + s L^t``; particles move on straight lines between
their positions (kernel widths interpolated the same way), keeping the weights of step
``t``. The current position is a point (``L = 0``, width 0).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from ergodic_dso.distributions.base import Preference
from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.distributions.particles import ParticlePreference

__all__ = [
    "Motion",
    "accel_rows",
    "interpolate",
    "max_planned_speed",
    "project_trajectories",
    "spread_rows",
]


@dataclass(frozen=True)
class Motion:
    """The temporal coupling of a plan.

    Attributes
    ----------
    start : Tensor (A, d)
        Every agent's current position (the intent's step ``-1``).
    max_step : Tensor (A,)
        The longest step of each agent's intent, ``v_i dt`` (m); ``inf`` leaves an agent's
        speed unbounded (its sub-step safety is still checked).
    substeps : int
        Interpolated instants checked between consecutive steps (0: steps only).
    last_step : Tensor (A, d) or None
        Every agent's step before the present, ``v^{now} dt`` (m): the ``delta^{-1}`` of the
        acceleration rows. Needed with ``max_turn``.
    max_turn : Tensor (A,) or None
        The largest change of an agent's step from one step to the next, ``a dt^2`` (m);
        ``inf`` leaves an agent's acceleration unbounded; ``None``: nobody's is bounded.
    max_spread_step : Tensor (A,) or None
        The largest change of an agent's spread from one step to the next, ``c_i`` (m):
        ``||L^t - L^{t-1}||_F <= c_i`` for the Cholesky factors of a Gaussian whose
        covariance is optimised (the ``"spread"`` rows). ``inf`` leaves an agent's spread
        free; ``None``: nobody's is bounded.
    spread_anchor : Tensor (A, d, d) or None
        The factors ``L^{-1}`` the spread rows start from (a receding-horizon plan: what
        the last plan said for the present); ``None``: the references' (priors') step 0.
    """

    start: Tensor
    max_step: Tensor
    substeps: int = 1
    last_step: Tensor | None = None
    max_turn: Tensor | None = None
    max_spread_step: Tensor | None = None
    spread_anchor: Tensor | None = None

    @classmethod
    def from_speeds(
        cls,
        start: Tensor | Sequence,
        speed_limit: float | Sequence[float],
        dt: float,
        substeps: int = 1,
        velocity: Tensor | Sequence | None = None,
        accel_limit: float | Sequence[float] | None = None,
    ) -> Motion:
        """``Motion(start, speed_limit * dt, substeps, velocity * dt, accel_limit * dt^2)``.

        Parameters
        ----------
        start : (A, d) current positions
        speed_limit : float or (A,), the agents' speed limits (m/s)
        dt : float, step length (s)
        velocity : (A, d), the agents' current velocities (m/s); needed with ``accel_limit``
        accel_limit : float or (A,), the agents' acceleration limits (m/s^2; ``inf``: none),
            or ``None`` for no acceleration rows
        """
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite number, got {dt!r}")
        start = torch.as_tensor(start, dtype=torch.float64)
        if start.dim() != 2:
            raise ValueError(f"start must be (A, d), got shape {tuple(start.shape)}")
        v = _per_agent(speed_limit, start.shape[0])
        if accel_limit is None:
            return cls(start, v * dt, substeps)
        if velocity is None:
            raise ValueError("velocity is needed with accel_limit (the step before the present)")
        a = _per_agent(accel_limit, start.shape[0])
        vel = torch.as_tensor(velocity, dtype=torch.float64)
        return cls(start, v * dt, substeps, vel * dt, a * dt * dt)

    def checked(self, A: int, d: int, dtype: torch.dtype, device: torch.device) -> Motion:
        """This motion validated for ``A`` agents in ``d`` dimensions, on ``dtype``/``device``."""
        start = _points(self.start, "start", A, d)
        step = _bounds(self.max_step, "max_step", A)
        k = self.substeps
        if isinstance(k, bool) or not isinstance(k, int) or k < 0:
            raise ValueError(f"motion.substeps must be a non-negative int, got {k!r}")
        last, turn = self.last_step, self.max_turn
        if (last is None) != (turn is None):
            raise ValueError("motion.last_step and motion.max_turn go together (both or neither)")
        if turn is not None:
            last = _points(last, "last_step", A, d).to(dtype=dtype, device=device)
            turn = _bounds(turn, "max_turn", A).to(dtype=dtype, device=device)
        spread = self.max_spread_step
        if spread is not None:
            spread = _bounds(spread, "max_spread_step", A).to(dtype=dtype, device=device)
        anchor = self.spread_anchor
        if anchor is not None:
            anchor = torch.as_tensor(anchor)
            if anchor.shape != (A, d, d) or not bool(torch.isfinite(anchor).all()):
                raise ValueError(f"motion.spread_anchor must be finite (A, d, d) = {(A, d, d)}, "
                                 f"got {tuple(anchor.shape)}")
            anchor = anchor.to(dtype=dtype, device=device)
        return Motion(
            start.to(dtype=dtype, device=device), step.to(dtype=dtype, device=device), k,
            last, turn, spread, anchor,
        )

    def with_spread_step(self, max_spread_step: float | Sequence[float] | Tensor | None
                         ) -> Motion:
        """This motion with ``max_spread_step`` (m per step; a scalar is every agent's)."""
        spread = None if max_spread_step is None else _per_agent(max_spread_step,
                                                                 self.start.shape[0])
        return replace(self, max_spread_step=spread)


def _points(value, name: str, A: int, d: int) -> Tensor:
    """``motion.<name>`` as an ``(A, d)`` tensor of finite values, or a ``ValueError``."""
    x = torch.as_tensor(value)
    if x.shape != (A, d):
        raise ValueError(f"motion.{name} must be (A, d) = {(A, d)}, got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"motion.{name} must be finite")
    return x


def _bounds(value, name: str, A: int) -> Tensor:
    """``motion.<name>`` as ``(A,)`` positive float64 bounds (a scalar is every agent's; ``inf``
    leaves an agent unbounded), or a ``ValueError``."""
    x = _per_agent(value, A)
    if x.shape != (A,) or bool(torch.isnan(x).any()) or bool((x <= 0).any()):
        raise ValueError(
            f"motion.{name} must be positive (inf: unbounded), one per agent ({A}), "
            f"got {x.tolist()}"
        )
    return x


def _per_agent(value, A: int) -> Tensor:
    """``value`` as float64, a scalar repeated for the ``A`` agents."""
    x = torch.as_tensor(value, dtype=torch.float64)
    return x.expand(A) if x.dim() == 0 else x


def _fractions(k: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    return torch.arange(1, k + 1, dtype=dtype, device=device) / (k + 1)


def interpolate(p: Preference, start: Tensor, k: int) -> Preference:
    """The preference at ``k`` interpolated instants of every interval, ``T' = k T`` steps.

    Step ``j T + t`` of the result lies at fraction ``s_j = (j + 1) / (k + 1)`` of the way
    from step ``t - 1`` to step ``t`` of ``p`` (step ``-1`` is the point ``start``), so that
    its values reshape to ``(k, T)`` rows like the per-step constraints.

    Parameters
    ----------
    p : GaussianPreference or ParticlePreference with ``T`` steps in ``d`` dimensions
    start : Tensor (d,), the agent's current position
    k : int >= 1

    Returns
    -------
    Preference of the same kind with ``k T`` steps: Gaussian ``N(mu_s, L_s L_s^T)``,
    ``mu_s = (1 - s) mu^{t-1} + s mu^t``, ``L_s = (1 - s) L^{t-1} + s L^t``; particles at
    ``(1 - s) x^{t-1} + s x^t`` with width ``(1 - s) h^{t-1} + s h^t`` and step ``t``'s
    weights.
    """
    s = _fractions(k, p.dtype, p.device)
    start = start.to(dtype=p.dtype, device=p.device)
    if isinstance(p, GaussianPreference):
        mu = p.mean()
        L = p.cholesky
        mu_prev = torch.cat([start.unsqueeze(0), mu[:-1]])
        L_prev = torch.cat([torch.zeros_like(L[:1]), L[:-1]])
        a = s[:, None, None]
        mean = ((1 - a) * mu_prev + a * mu).reshape(-1, p.d)
        chol = ((1 - a[..., None]) * L_prev + a[..., None] * L).reshape(-1, p.d, p.d)
        return GaussianPreference.from_cholesky(mean, chol)
    if isinstance(p, ParticlePreference):
        x, h, lw = p.particles, p.bandwidth, p.log_weights
        x_prev = torch.cat([start.expand(1, x.shape[1], -1), x[:-1]])
        h_prev = torch.cat([torch.zeros_like(h[:1]), h[:-1]])
        a = s[:, None, None, None]
        xs = ((1 - a) * x_prev + a * x).reshape(-1, x.shape[1], x.shape[2])
        hs = ((1 - s[:, None]) * h_prev + s[:, None] * h).reshape(-1)
        lws = lw.expand(k, -1, -1).reshape(-1, lw.shape[-1])
        return ParticlePreference(xs, lws, hs, validate=False)
    raise ValueError(f"cannot interpolate a {type(p).__name__} (Gaussian or particles only)")


def spread_rows(chol: Tensor, anchor: Tensor, max_spread_step: Tensor) -> Tensor:
    """``||L^t - L^{t-1}||_F^2 / c^2 - 1`` for Cholesky factors ``chol (F, T, d, d)``,
    ``L^{-1}`` = ``anchor (F, d, d)`` (:meth:`~ergodic_dso.CouplingProblem.spread_anchor`),
    ``max_spread_step (F,)``; returns ``(F, T)``."""
    prev = torch.cat([anchor.unsqueeze(1), chol[:, :-1]], 1)
    diff = chol - prev
    return (diff * diff).sum((-2, -1)) / (max_spread_step * max_spread_step)[:, None] - 1.0


def speed_rows(means: Tensor, start: Tensor, max_step: Tensor) -> Tensor:
    """``|mu^t - mu^{t-1}|^2 / l^2 - 1`` for intents ``means (F, T, d)``, ``start (F, d)``,
    ``max_step (F,)``; returns ``(F, T)``."""
    step = _steps(means, start)
    return (step * step).sum(-1) / (max_step * max_step)[:, None] - 1.0


def _steps(means: Tensor, start: Tensor) -> Tensor:
    """``mu^t - mu^{t-1}`` of intents ``means (F, T, d)`` from ``start (F, d)``."""
    return means - torch.cat([start.unsqueeze(1), means[:, :-1]], 1)


def accel_rows(means: Tensor, start: Tensor, last_step: Tensor, max_turn: Tensor) -> Tensor:
    """``|delta^t - delta^{t-1}|^2 / (a dt^2)^2 - 1`` (``delta^t = mu^t - mu^{t-1}``,
    ``mu^{-1}`` = ``start``, ``delta^{-1}`` = ``last_step``) for intents ``means (F, T, d)``,
    ``start (F, d)``, ``last_step (F, d)``, ``max_turn (F,)``; returns ``(F, T)``."""
    turn = _steps(_steps(means, start), last_step)
    return (turn * turn).sum(-1) / (max_turn * max_turn)[:, None] - 1.0


def project_trajectories(
    paths: Tensor,
    start: Tensor,
    max_step: float,
    last_step: Tensor | None = None,
    max_turn: float = math.inf,
) -> Tensor:
    """Trajectories made speed-feasible (and, with ``last_step``, acceleration-feasible).

    Speed alone: ``y^t = y^{t-1} + clip(x^t - y^{t-1}, max_step)``. With an acceleration
    bound the step ``delta^t = y^t - y^{t-1}`` is first clipped to the disc of radius
    ``max_turn`` around the previous step ``delta^{t-1}`` (``delta^{-1}`` = ``last_step``),
    then, if it is longer than ``max_step``, pulled back along the segment from
    ``delta^{t-1}`` to the point where it leaves the speed disc (``delta^{t-1}`` lies in that
    disc once the previous step is feasible, so the result lies in both discs; a
    ``last_step`` longer than ``max_step`` is first shortened to it, and then the first
    acceleration row of such a path may stay unmet). Every step of the result is at most
    ``max_step`` long, the first from ``start``; a path that is already feasible is
    returned unchanged. With one weight per trajectory the weighted mean of feasible
    trajectories is feasible (both sets are convex in the path), whatever the weights.

    Parameters
    ----------
    paths : Tensor (T, N, d), trajectory samples (step-major, as ``ParticlePreference``)
    start : Tensor (d,)
    max_step : float > 0
    last_step : Tensor (d,), optional, the step before the present
    max_turn : float > 0, the largest change of the step (``inf``: no acceleration bound)
    """
    if not max_step > 0:
        raise ValueError(f"max_step must be positive, got {max_step}")
    if not max_turn > 0:
        raise ValueError(f"max_turn must be positive, got {max_turn}")
    out = torch.empty_like(paths)
    prev = start.to(paths).expand(paths.shape[1], -1)
    turns = last_step is not None and math.isfinite(max_turn)
    if turns:
        lead = float(torch.linalg.vector_norm(last_step))
        scale = max_step / lead if lead > max_step else 1.0  # (shortened to max_step)
        d_prev = last_step.to(paths).expand(paths.shape[1], -1) * scale
    for t in range(paths.shape[0]):
        step = paths[t] - prev
        if turns:
            change = step - d_prev
            n = torch.linalg.vector_norm(change, dim=-1, keepdim=True)
            change = change * torch.clamp(max_turn / n.clamp_min(1e-300), max=1.0)
            # the largest s in [0, 1] with |d_prev + s change| <= max_step
            a = (change * change).sum(-1, keepdim=True)
            b = (d_prev * change).sum(-1, keepdim=True)
            c = (d_prev * d_prev).sum(-1, keepdim=True) - max_step * max_step
            root = (-b + torch.sqrt((b * b - a * c).clamp_min(0.0))) / a.clamp_min(1e-300)
            s = torch.where(a + 2.0 * b + c <= 0, torch.ones_like(a), root.clamp(0.0, 1.0))
            step = d_prev + s * change
            d_prev = step
        else:
            n = torch.linalg.vector_norm(step, dim=-1, keepdim=True)
            step = step * torch.clamp(max_step / n.clamp_min(1e-300), max=1.0)
        prev = prev + step
        out[t] = prev
    return out


def max_planned_speed(means: Tensor, start: Tensor, dt: float) -> float:
    """The largest speed (m/s) of an intent ``means (T, d)`` from ``start (d,)``."""
    prev = torch.cat([start.reshape(1, -1).to(means), means[:-1]])
    return float(torch.linalg.vector_norm(means - prev, dim=-1).max()) / dt


# ---------------------------------------------------------------- 2-D written-out kernels
# The motion constraints of an all-Gaussian 2-D problem on the entries of the stacked means
# ``M (A, T, 2)`` and Cholesky factors ``L = [[l0, 0], [l1, l2]] (A, T)``, in an array
# namespace ``ops`` (NumPy or torch, see ergodic_dso.measures._ops), with their vector-Jacobian
# products: the fast path of CouplingProblem.evaluate_vjp, tested against autograd.


def _shift_in(ops, x, first):
    """``x`` one step later along axis 1, ``first`` in front: ``out[:, 0] = first``."""
    out = ops.zeros(x.shape, x)
    out[:, 1:] = x[:, :-1]
    if first is not None:
        out[:, 0] = first
    return out


def interpolate2(ops, M, l0, l1, l2, start, s):
    """Interpolated means ``(A, k T, 2)`` and factor entries ``(A, k T)`` at the fractions
    ``s (k,)`` (index ``j T + t`` between steps ``t - 1`` and ``t``, step ``-1`` the point
    ``start (A, 2)``)."""
    A, T = l0.shape
    k = s.shape[0]
    a = s.reshape((1, k, 1))
    Mp = _shift_in(ops, M, start)
    Ms = ((1 - a)[..., None] * Mp[:, None] + a[..., None] * M[:, None]).reshape((A, k * T, 2))
    out = [Ms]
    for e in (l0, l1, l2):
        ep = _shift_in(ops, e, None)
        out.append(((1 - a) * ep[:, None] + a * e[:, None]).reshape((A, k * T)))
    return out


def deinterpolate2(ops, gMs, g0s, g1s, g2s, s, T):
    """The transpose of :func:`interpolate2`: gradients at the sub-steps to the steps."""
    A = gMs.shape[0]
    k = s.shape[0]
    a = s.reshape((1, k, 1))
    out = []
    for g, extra in ((gMs, (2,)), (g0s, ()), (g1s, ()), (g2s, ())):
        gk = g.reshape((A, k, T, *extra))
        w_now = a.reshape((1, k, 1, *([1] * len(extra))))
        now = (w_now * gk).sum(1)
        prev = ((1 - w_now) * gk).sum(1)
        res = now.copy() if hasattr(now, "copy") else now.clone()
        res[:, :-1] = res[:, :-1] + prev[:, 1:]
        out.append(res)
    return out


def pair_log_overlaps2(ops, M, l0, l1, l2, I, J, w2):
    """``log N(m_i - m_j; 0, S_i + S_j + w2 I)`` for the pairs ``(I, J)``, ``(P, T')``, and
    the intermediates of :func:`pair_log_overlaps2_vjp`."""
    c00, c01, c11 = l0 * l0, l0 * l1, l1 * l1 + l2 * l2
    s0, s1, s2 = c00[I] + c00[J], c01[I] + c01[J], c11[I] + c11[J]
    if w2 is not None:
        s0, s2 = s0 + w2, s2 + w2
    D = M[I] - M[J]
    dx, dy = D[..., 0], D[..., 1]
    det = s0 * s2 - s1 * s1
    idet = 1.0 / det
    v0, v1 = (s2 * dx - s1 * dy) * idet, (s0 * dy - s1 * dx) * idet
    lo = -0.5 * (2.0 * math.log(2.0 * math.pi) + ops.log(det) + (dx * v0 + dy * v1))
    return lo, (s0, s1, s2, idet, v0, v1)


def pair_log_overlaps2_vjp(ops, saved, g_lo, l0, l1, l2, I, J):
    """Gradients ``(g_M (A, T', 2), g_l0, g_l1, g_l2 (A, T'))`` of ``sum g_lo * lo``."""
    s0, s1, s2, idet, v0, v1 = saved
    shape = l0.shape
    hs = ops.stack(
        [
            -0.5 * g_lo * (s2 * idet - v0 * v0),
            g_lo * (s1 * idet + v0 * v1),
            -0.5 * g_lo * (s0 * idet - v1 * v1),
        ],
        -1,
    )
    gv = ops.stack([-g_lo * v0, -g_lo * v1], -1)
    gM = ops.index_add(ops.index_add(ops.zeros((*shape, 2), l0), I, gv), J, -gv)
    Gc = ops.index_add(ops.index_add(ops.zeros((*shape, 3), l0), I, hs), J, hs)
    gc00, gc01, gc11 = Gc[..., 0], Gc[..., 1], Gc[..., 2]
    return gM, 2.0 * l0 * gc00 + l1 * gc01, l0 * gc01 + 2.0 * l1 * gc11, 2.0 * l2 * gc11


def speed_rows2(ops, M, start, step2):
    """:func:`speed_rows` on arrays: ``(F, T)`` values and the steps ``D (F, T, 2)``."""
    D = M - _shift_in(ops, M, start)
    return (D * D).sum(-1) / step2.reshape((-1, 1)) - 1.0, D


def accel_rows2(ops, M, start, last, turn2):
    """:func:`accel_rows` on arrays: ``(F, T)`` values and the step changes ``E (F, T, 2)``."""
    D = M - _shift_in(ops, M, start)
    E = D - _shift_in(ops, D, last)
    return (E * E).sum(-1) / turn2.reshape((-1, 1)) - 1.0, E


def accel_rows2_vjp(ops, E, turn2, g):
    """Gradient ``(F, T, 2)`` in the means of ``sum g * accel_rows2``."""
    gE = 2.0 * g[..., None] * E / turn2.reshape((-1, 1, 1))
    return _steps_transpose(_steps_transpose(gE))


def _steps_transpose(g):
    """The transpose of ``x -> x - _shift_in(x, .)`` (the steps along axis 1) applied to
    ``g``: ``out[:, t] = g[:, t] - g[:, t + 1]``, the last step kept."""
    out = g.copy() if hasattr(g, "copy") else g.clone()
    out[:, :-1] = out[:, :-1] - g[:, 1:]
    return out


def spread_rows2(ops, l0, l1, l2, anchor, spread2):
    """:func:`spread_rows` on the factor entries ``l0, l1, l2 (F, T)`` of the spread agents,
    ``anchor (F, 3)`` the anchor's entries: ``(F, T)`` values and the entry
    changes ``(d0, d1, d2)``, each ``(F, T)``."""
    diffs = [e - _shift_in(ops, e, anchor[:, n]) for n, e in enumerate((l0, l1, l2))]
    sq = diffs[0] * diffs[0] + diffs[1] * diffs[1] + diffs[2] * diffs[2]
    return sq / spread2.reshape((-1, 1)) - 1.0, diffs


def spread_rows2_vjp(diffs, spread2, g):
    """Gradients ``(g_l0, g_l1, g_l2)``, each ``(F, T)``, of ``sum g * spread_rows2``."""
    c = 2.0 * g / spread2.reshape((-1, 1))
    return [_steps_transpose(c * d) for d in diffs]


def speed_rows2_vjp(ops, D, step2, g):
    """Gradient ``(F, T, 2)`` in the means of ``sum g * speed_rows2``."""
    return _steps_transpose(2.0 * g[..., None] * D / step2.reshape((-1, 1, 1)))
