"""Learning one channel from a replay buffer with off-policy integral RL (Algorithm 1).

A linear double integrator per axis (the paper's position error channel) is excited by a
behaviour policy plus exploration; its samples fill an IntervalBuffer; policy iteration
learns the game's value and gains from the data alone. The game ARE of the model is solved
only to compare.

    python examples/02_learn_one_channel.py
"""

import argparse

import torch

from torchcontain import IntervalBuffer, PolicyIteration, solve_game_are
from torchcontain.control.linear import position_channel, record
from torchcontain.irl import LinearApproximator, PolynomialFeatures


def main(argv=None):
    argparse.ArgumentParser(description=__doc__.split("\n\n")[0]).parse_args(argv)  # --help
    S = position_channel()  # A, B, D, Q, R, gamma2, alpha and a behaviour gain
    n, m, q = S.dims
    gen = torch.Generator().manual_seed(0)
    data = record(
        S, n_learners=1, episodes=300, intervals_per_episode=1, delta_T=0.06, generator=gen
    )
    buf = IntervalBuffer(S.dt, delta_T=0.06)
    buf.append(data.x, data.u, data.Delta)  # recorded state, input, disturbance: nothing else

    value = LinearApproximator(PolynomialFeatures(n), 1)  # J = x^T P x
    actor = LinearApproximator(PolynomialFeatures(n, quadratic=False, linear=True), m)  # u = K x
    dist = LinearApproximator(PolynomialFeatures(n, quadratic=False, linear=True), q)  # Delta = L x
    pi = PolicyIteration(
        buf,
        value,
        actor,
        dist,
        Q=S.Q,
        R=S.R,
        gamma2=S.gamma2,
        alpha=S.alpha,
        initial_policy=S.behaviour_gain,
        eps_u=1e-9,
        eps_delta=1e-9,
    )
    result = pi.run(20)

    K_learned = actor.gain()[0]
    K_model = torch.as_tensor(solve_game_are(S.A, S.B, S.D, S.Q, S.R, S.gamma2, S.alpha).K)
    err = float((K_learned - K_model).abs().max() / K_model.abs().max())
    print(f"policy iterations: {result.iterations}, converged: {result.converged}")
    print(f"learned K (first row): {K_learned[0].tolist()}")
    print(f"game-ARE K (first row): {K_model[0].tolist()}")
    print(f"largest entry error, relative: {err:.2e}")
    return {"gain_error": err, "converged": result.converged}


if __name__ == "__main__":
    main()
