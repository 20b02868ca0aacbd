"""Data-based initial admissible policies for Algorithm 1.

Policy iteration (Kleinman's Newton iteration in disguise) converges from any admissible
``u^0``, but from a weak one it first overshoots to a gain far above the optimum and then
roughly halves it per iteration: ~``log2(overshoot)`` extra iterations, each solved from
badly conditioned equations (the attitude channel from a behaviour loop 3e-4 times the optimal
gain: 24 iterations, condition numbers up to 3.1e11, ``train.lq``'s ``condition_number_max``;
2.8e6 from the identified start, in 2). A good ``u^0`` removes that phase.

:func:`initial_gain_from_data` builds one from the *recorded data only* (never from the true
model): it identifies a linear model ``dZ/dt ~= A Z + B u + D Delta`` from the same intervals
by least squares on their integral form

    Z(t + delta_T) - Z(t) - int w = A int Z + B int u + D int Delta      (Simpson)

and returns the game-ARE gain of that identified model. The learner then refines it without
any model. On a nonlinear channel the identified model is only an approximation, and the gain
need not be admissible: the learner warns when ``J^0`` is negative on the data.
"""

from __future__ import annotations

import numpy as np
import torch

from torchcontain.control.game import GammaTooSmallError, solve_game_are
from torchcontain.irl.buffer import IntervalBuffer, IntervalData, simpson_discount_weights

__all__ = ["identify_linear", "initial_gain_from_data"]


@torch.no_grad()
def identify_linear(
    data: IntervalBuffer | IntervalData,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Least-squares linear model of the recorded channel, per learner.

    Returns ``(A, B, D, rel_residual)`` with shapes ``(B, n, n)``, ``(B, n, m)``, ``(B, n, q)`` and
    ``(B,)`` (the relative residual of the fit: ~0 for linear data, larger for nonlinear channels).
    Columns are scaled to unit RMS before solving (the attitude channel's ``B`` is ~3.4e6).
    """
    if isinstance(data, IntervalBuffer):
        data = data.data()  # append checked it
    elif isinstance(data, IntervalData):
        data.check()
    else:
        raise TypeError(
            f"data: expected an IntervalBuffer or IntervalData, got {type(data).__name__}"
        )
    Z, u, Dl = data.Z, data.u, data.Delta
    _, N, S, n = Z.shape
    m, q = u.shape[-1], Dl.shape[-1]
    if N < n + m + q:
        raise ValueError(
            f"data: identifying a linear model needs at least n + m + q = {n + m + q} intervals, "
            f"got {N}"
        )
    w = simpson_discount_weights(S, data.dt, 0.0, Z.dtype, Z.device)
    X = torch.cat([Z, u, Dl], -1)  # (B, N, S, n + m + q)
    Phi = (X * w[:, None]).sum(2)  # (B, N, n + m + q)
    Y = Z[:, :, -1] - Z[:, :, 0]  # (B, N, n)
    if data.drift is not None:
        Y = Y - (data.drift * w[:, None]).sum(2)
    col = Phi.pow(2).mean(1, keepdim=True).sqrt()
    col = torch.where(col > 0, col, torch.ones_like(col))
    # gelsd (SVD) on CPU: the default gelsy returns different bits for identical inputs from
    # call to call, which broke same-seed determinism of training. On CUDA only gels exists.
    driver = "gelsd" if Phi.device.type == "cpu" else None
    sol = torch.linalg.lstsq(Phi / col, Y, driver=driver).solution / col.transpose(
        1, 2
    )  # (B, n + m + q, n)
    res = (Phi @ sol - Y).norm(dim=(1, 2)) / Y.norm(dim=(1, 2)).clamp_min(torch.finfo(Z.dtype).tiny)
    M = sol.transpose(1, 2)  # (B, n, n + m + q)
    return M[..., :n], M[..., n : n + m], M[..., n + m :], res


def initial_gain_from_data(
    data: IntervalBuffer | IntervalData, Q, R, gamma2, alpha=0.0
) -> torch.Tensor:
    """Game-ARE gain ``K0`` (B, m, n) of the linear model identified from ``data`` (see module doc).

    Requires ``delta = Z`` (the cost on the state itself; LQ channels). ``Q``, ``R``, ``gamma2``,
    ``alpha`` as for :class:`~torchcontain.irl.PolicyIteration` (shared by all learners). If the
    identified model admits no game solution at this ``gamma2`` the LQR gain (``gamma2 -> inf``)
    of the identified model is used for that learner.

    Raises
    ------
    ValueError
        If the data record a separate tracking error ``delta`` or no stabilizing gain exists for
        the identified model.
    """
    if isinstance(data, IntervalBuffer):
        data = data.data()
    if data.delta is not None:
        raise ValueError(
            "data: initial_gain_from_data needs delta = Z (no separately recorded tracking error)"
        )
    A, B, D, _ = identify_linear(data)
    out = []
    for b in range(A.shape[0]):  # a few scipy ARE solves, once per learning run (not a hot path)
        try:
            sol = solve_game_are(A[b], B[b], D[b], Q, R, gamma2, alpha)
        except GammaTooSmallError:
            try:
                sol = solve_game_are(A[b], B[b], np.zeros((A.shape[-1], 1)), Q, R, 1.0, alpha)
            except GammaTooSmallError as exc:
                raise ValueError(
                    f"data: the linear model identified for learner {b} has no stabilizing gain "
                    f"({exc}); "
                    f"start from an admissible behaviour gain instead"
                ) from None
        out.append(sol.K)
    return torch.stack(out).to(dtype=data.Z.dtype, device=data.Z.device)
