"""Model-based reference gains (comparison only) and the gains of learned policies.

The learner never reads the plant (``scenario.params``); this module, the comparison, is one
of the readers on the world's and the comparison's side that D1 lists.
"""

from __future__ import annotations

import torch

from torchcontain.control.game import solve_game_are
from torchcontain.control.linear import double_integrator
from torchcontain.control.policies import LinearPolicy
from torchcontain.experiments.scenarios import Scenario
from torchcontain.workflow.config import ChannelLearnerConfig, LearnerConfig


def channel_matrices(
    scenario: Scenario, channel: str, integral: bool = False
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """True ``(A, B, D)`` of a channel's error dynamics per follower, shapes (n_f, 6, 6), (n_f, 6, 3), (n_f, 6, 3)
    (9 states with ``integral``: ``[e; e_dot; eta]``, D38).

    ``delta_dot = A delta + B u + D Delta`` with ``A = [[0, I], [0, 0]]`` and, for ``Delta`` in
    the physical units the learner records it in (D1), ``B = [0; b_p I]``, ``D = [0; I / m]``
    (position, ``Delta = d_p`` [N]) or ``B = [0; diag(b_Theta / J)]``, ``D = [0; diag(1 / J)]``
    (attitude, ``Delta = d_Theta`` [N m]). Used only by the model-based comparison and the
    tests, never by the learner.
    """
    p = scenario.params
    if channel == "position":
        gain = p.b_p.unsqueeze(-1).expand(p.n_followers, 3)
        dist = (1.0 / p.m).unsqueeze(-1).expand(p.n_followers, 3)
    elif channel == "attitude":
        gain, dist = p.b_theta / p.J, 1.0 / p.J
    else:
        raise ValueError(f"channel: expected 'position' or 'attitude', got {channel!r}")
    return double_integrator(gain, dist, integral)


def model_based_solutions(
    scenario: Scenario, learner: LearnerConfig
) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Game-ARE ``(P (n_f, n, n), K (n_f, 3, n))`` of both channels from the true model
    (eq. (14)); ``n = 6``, or 9 with integral action."""
    out = {}
    for channel in ("position", "attitude"):
        cfg: ChannelLearnerConfig = getattr(learner, channel)
        A, B, D = channel_matrices(scenario, channel, cfg.integral_weight is not None)
        sols = [
            solve_game_are(A[i], B[i], D[i], cfg.Q_matrix(), cfg.R_matrix(), cfg.gamma2, cfg.alpha)
            for i in range(A.shape[0])
        ]
        out[channel] = tuple(
            torch.stack(
                [torch.as_tensor(getattr(s, name), dtype=A.dtype, device=A.device) for s in sols]
            )
            for name in ("P", "K")
        )
    return out


def model_based_gains(scenario: Scenario, learner: LearnerConfig) -> dict[str, torch.Tensor]:
    """Game-ARE gains ``K`` (n_f, 3, n) of both channels from the true model (eq. (14))."""
    return {c: K for c, (_, K) in model_based_solutions(scenario, learner).items()}


def learned_gains(policies: dict[str, LinearPolicy]) -> dict[str, torch.Tensor]:
    """``K`` (n_f, 3, n) of each learned actor, ``u = K delta`` (n = 6, or 9 with integral action)."""
    bad = [c for c, p in policies.items() if not isinstance(getattr(p, "K", None), torch.Tensor)]
    if bad:
        raise TypeError(
            f"policies: expected linear policies with a gain K (LinearPolicy) for each channel, "
            f"got {', '.join(f'{c}: {type(policies[c]).__name__}' for c in bad)}"
        )
    return {c: p.K.detach() for c, p in policies.items()}
