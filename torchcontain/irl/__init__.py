"""Off-policy integral reinforcement learning for one channel of the discounted H-infinity game.

* :mod:`~torchcontain.irl.buffer` -- replay buffer of integration intervals (raw samples kept).
* :mod:`~torchcontain.irl.bases`, :mod:`~torchcontain.irl.approximators` -- bases and the
  approximators ``J_hat, u_hat, Delta_hat`` of eq. (19).
* :mod:`~torchcontain.irl.bellman` -- the integral Bellman equation (18) as a regression.
* :mod:`~torchcontain.irl.solvers` -- its closed-form least-squares solver.
* :mod:`~torchcontain.irl.gradient` -- its gradient learner (autograd, ``torch.optim``).
* :mod:`~torchcontain.irl.policy_iteration` -- Algorithm 1 (:class:`PolicyIteration`).
* :mod:`~torchcontain.irl.initial` -- data-based initial admissible policies.

The LQ verification (``train.lq``) and the learner benchmark are experiments:
:mod:`torchcontain.experiments.lq`, :mod:`torchcontain.experiments.learner_bench`.

Plugging a channel in (``B`` learners = followers x worlds, flattened; the model is never used)::

    buf = IntervalBuffer(dt, delta_T=0.06)
    buf.append(Z, u, Delta, delta=delta)       # (B, T, .) or (B, episodes, T, .) on the grid dt
    lin = lambda: PolynomialFeatures(n_Z, quadratic=False, linear=True)
    value = LinearApproximator(PolynomialFeatures(n_Z), 1, B)      # J = Z^T P Z
    actor = LinearApproximator(lin(), m, B)                        # u = K Z
    dist = LinearApproximator(lin(), q, B)                         # Delta = L Z
    pi = PolicyIteration(buf, value, actor, dist, Q=Q, R=R, gamma2=g2, alpha=alpha,
                         initial_policy=K0, solver="lstsq", eps_u=1e-8, eps_delta=1e-6)
    result = pi.run(30, callback=lambda pi, rep: save_and_log(pi.state_dict(), rep.scalars()))
    P, K = pi.value.kernel(), pi.actor.gain()  # (B, n_Z, n_Z), (B, m, n_Z), coordinates of Z

``Q`` weighs ``delta`` (defaults to ``Z`` when not recorded). Other bases: ``coords=`` for a
subset/linear map of ``Z``, :class:`CallableFeatures` for user features, :class:`BatchedMLP`
for an MLP critic (with a gradient solver, ``solver="adam"`` or ``Gradient(...)``).
"""

from torchcontain.irl.approximators import (
    BatchedMLP,
    LinearApproximator,
    ResidualValue,
    value_gradient,
)
from torchcontain.irl.bases import CallableFeatures, Features, PolynomialFeatures
from torchcontain.irl.buffer import IntervalBuffer, IntervalData, simpson_discount_weights
from torchcontain.irl.gradient import Gradient, GradientHistory, NonFiniteLossError
from torchcontain.irl.initial import identify_linear, initial_gain_from_data
from torchcontain.irl.policy_iteration import (
    IterationReport,
    PIResult,
    PolicyIteration,
    PolicyIterationWarning,
)
from torchcontain.irl.solvers import LeastSquares, RankDeficientError

__all__ = [
    "BatchedMLP",
    "ResidualValue",
    "CallableFeatures",
    "Features",
    "Gradient",
    "GradientHistory",
    "IntervalBuffer",
    "IntervalData",
    "IterationReport",
    "LeastSquares",
    "LinearApproximator",
    "NonFiniteLossError",
    "PIResult",
    "PolicyIteration",
    "PolicyIterationWarning",
    "PolynomialFeatures",
    "RankDeficientError",
    "identify_linear",
    "initial_gain_from_data",
    "simpson_discount_weights",
    "value_gradient",
]
