"""The off-policy integral RL learner (Algorithm 1) against the game ARE on LQ systems.

Acceptance (float64, CPU): least squares and the gradient learner (Adam, whitened, from the
same behaviour policy) match P and K of the game ARE to 1e-7 relative (Frobenius) within 8
policy iterations on (i) position and (iii) F-16, to 1e-5 within 30 on (ii) attitude.
"""

import dataclasses
import math
import warnings

import numpy as np
import pytest
import torch

from torchcontain.control.game import solve_game_are
from torchcontain.control.linear import (
    f16_short_period,
    feedback_plus_signal,
    position_channel,
    record,
    simulate_linear,
)
from torchcontain.experiments.learner_bench import bench_learner
from torchcontain.experiments.lq import learn_lq, lq_setups, record_buffer
from torchcontain.irl import (
    BatchedMLP,
    CallableFeatures,
    Gradient,
    IntervalBuffer,
    LeastSquares,
    LinearApproximator,
    PolicyIteration,
    PolicyIterationWarning,
    PolynomialFeatures,
    RankDeficientError,
    simpson_discount_weights,
    value_gradient,
)
from torchcontain.irl.initial import identify_linear, initial_gain_from_data
from torchcontain.sim.integrators import rk4_step
from torchcontain.sim.signals import SumOfSinusoids

F64 = torch.float64


pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.xdist_group("irl")]


SETUPS = lq_setups()


@pytest.fixture(scope="module")
def buffers():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return {name: record_buffer(setup, 1, seed=0)[0] for name, setup in SETUPS.items()}
    finally:
        torch.set_num_threads(n)


def star(name):
    S = SETUPS[name].system
    return solve_game_are(S.A, S.B, S.D, S.Q, S.R, S.gamma2, S.alpha)


def rel(a, b):
    return float((a - b).detach().norm() / b.detach().norm())


def approximators(n, m, q, B=1, dtype=F64):
    return (
        LinearApproximator(PolynomialFeatures(n), 1, B, dtype=dtype),
        LinearApproximator(PolynomialFeatures(n, quadratic=False, linear=True), m, B, dtype=dtype),
        LinearApproximator(PolynomialFeatures(n, quadratic=False, linear=True), q, B, dtype=dtype),
    )


def make_pi(buf, S, **kw):
    n, m, q = S.dims
    value, actor, dist = approximators(n, m, q, buf.batch_size, buf.data().Z.dtype)
    kw.setdefault("initial_policy", S.behaviour_gain.to(buf.data().Z.dtype))
    return PolicyIteration(
        buf, value, actor, dist, Q=S.Q, R=S.R, gamma2=S.gamma2, alpha=S.alpha, **kw
    )


# ---------------------------------------------------------------------------------------- acceptanc
@pytest.mark.parametrize(
    "name, solver, tol, max_iter",
    [
        # Measured (python -m train.lq): worst of P and K 2.7e-11, 9.7e-12, 1.9e-7, 1.9e-7 (least
        # squares); 2.8e-9, 2.1e-9, 1.9e-7 (Adam, whitened, stopped at a 1e-8 weight bound).
        ("position", "lstsq", 3e-10, 8),
        ("f16", "lstsq", 1e-10, 8),
        ("attitude", "lstsq", 2e-6, 30),
        ("attitude", "lstsq_identified_start", 2e-6, 30),
        ("position", "adam", 3e-8, 8),
        ("f16", "adam", 3e-8, 8),
        ("attitude", "adam", 2e-6, 30),
    ],
)
def test_learned_kernel_and_gain_match_game_are(buffers, name, solver, tol, max_iter):
    setup = SETUPS[name]
    assert setup.solvers[solver].max_iter <= max_iter
    with warnings.catch_warnings():
        warnings.simplefilter("error", PolicyIterationWarning)  # no cap hit, no inadmissibility
        pi, res, _ = learn_lq(setup, solver, buffers[name])
    sol = star(name)
    s = pi.solution()
    assert res.converged and not res.hit_iteration_cap and res.iterations <= max_iter
    assert rel(s["P"][0], sol.P) <= tol
    assert rel(s["K"][0], sol.K) <= tol
    if solver == "adam":
        # Whitening: every iteration's columns become orthonormal, whatever their conditioning
        # (the attitude channel's overshoot phase passes condition numbers ~1e11), and the
        # per-step curves are recorded.
        assert max(r.condition_number_whitened for r in res.reports) < 1.0 + 1e-9
        if name == "attitude":
            assert max(r.condition_number for r in res.reports) > 1e10
        h = res.reports[-1].history
        assert len(h.loss) == len(h.lr) == len(h.grad_norm) > 0 and h.lr[0] > h.lr[-1] > 0


def test_attitude_channel_from_the_behaviour_policy_needs_the_overshoot_phase(buffers):
    """Model-free start 3e-4 x the optimal gain: ~log2(overshoot) extra iterations.

    Measured here (seed 0): 24 iterations, against <= 3 from the identified start. From a
    weak start Kleinman's iteration first overshoots by ~1e5, then halves per step:
    ~log2(1e5) ~ 17 extra iterations (docs/paper-deviations.md, D19, "Initial policy of the
    attitude channel").
    """
    _, res, _ = learn_lq(SETUPS["attitude"], "lstsq", buffers["attitude"])
    first = res.reports[0]
    assert res.iterations > 15
    assert (
        max(r.condition_number for r in res.reports) > 1e9
    )  # the overshoot iterates are ill-posed
    _, res_id, _ = learn_lq(SETUPS["attitude"], "lstsq_identified_start", buffers["attitude"])
    assert res_id.iterations <= 3
    assert first.policy_change_u == pytest.approx(1.0, abs=1e-3)  # the first improvement dwarfs u^0


# ---------------------------------------------------------------------------------------- eq (14) c
def test_actor_and_disturbance_agree_with_value_gradient(buffers):
    """Eq. (14): u_hat = -1/2 R^-1 B^T grad J_hat and Delta_hat = D^T grad J_hat / (2 gamma2).

    ``grad J_hat`` by autograd.

    Eq. (18) encodes the improvement rule of eq. (14) for the *same* iteration, so the check
    holds after every step, not only at convergence.
    """
    S = SETUPS["position"].system
    pi = make_pi(buffers["position"], S, eps_u=1e-8, eps_delta=1e-8)
    Z = buffers["position"].data().Z[:, :50]  # (1, 50, S, 6)
    for _ in range(3):
        pi.step()
        gJ = value_gradient(pi.value, Z)
        u_model = -0.5 * gJ @ (torch.linalg.solve(S.R, S.B.T)).T
        d_model = gJ @ S.D / (2 * S.gamma2)
        # Measured at most 1.6e-11 and 2.8e-11 over the three steps.
        assert rel(pi.actor(Z), u_model) <= 3e-10
        assert rel(pi.disturbance(Z), d_model) <= 3e-10


def test_mlp_critic_with_adam_learns_f16(buffers):
    """An MLP value (nonlinear in its weights) trained by Adam through autograd; linear actor
    and disturbance (their columns whitened)."""
    setup = dataclasses.replace(SETUPS["f16"], episodes=1000)
    buf, _ = record_buffer(setup, 1, seed=1)
    S = setup.system
    value = BatchedMLP(3, (16,), output="square", generator=torch.Generator().manual_seed(0))
    _, actor, dist = approximators(3, 1, 1)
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
        solver=Gradient(steps=500, lr=0.02, lr_final=1e-6),
        eps_u=1e-3,
        eps_delta=1e-3,
    )
    for _ in range(4):
        rep = pi.step()
    sol = star("f16")
    # Measured: gain 4.1e-3, disturbance gain 3.8e-3, greedy actor 9.4e-3.
    assert rep.condition_number_whitened < 1.0 + 1e-9 and rep.rank == rep.n_unknowns == 6
    assert rel(pi.actor.gain()[0], sol.K) <= 2e-2
    assert rel(pi.disturbance.gain()[0], sol.L) <= 3e-2
    Z = buf.data().Z[:, :200, 0]
    gJ = value_gradient(pi.value, Z)
    assert rel(pi.actor(Z), -0.5 * gJ @ (torch.linalg.solve(S.R, S.B.T)).T) <= 5e-2


# ---------------------------------------------------------------------------------------- data and
def test_paper_disturbance_alone_is_rank_deficient():
    """With the printed d_p alone, Delta_x and Delta_z are one signal: a clear error.

    Both are ``0.3 (-1)^i cos t`` (docs/paper-deviations.md, D22).
    """
    S = position_channel()
    g = torch.Generator().manual_seed(0)
    eu = SumOfSinusoids.random((1, 300, 3), 8, 2.0, 0.5, 10.0, generator=g)
    x0 = torch.randn(1, 300, 6, generator=g, dtype=F64)
    t_phase = 20 * torch.rand(1, 300, 1, generator=g, dtype=F64)  # episodes at different times

    def d_p(t, x):
        c, s = torch.cos(t + t_phase), torch.sin(t + t_phase)
        return torch.cat([0.3 * c, 0.2 * s, 0.3 * c], -1) * -1.0

    tr = simulate_linear(
        S.A, S.B, S.D, x0, S.dt, 60, feedback_plus_signal(S.behaviour_gain, eu), d_p
    )
    buf = IntervalBuffer(S.dt, 0.06)
    buf.append(tr.x, tr.u, tr.Delta)
    pi = make_pi(buf, S)
    with pytest.raises(
        RankDeficientError, match=r"rank-deficient.*exploration on u AND on Delta.*more intervals"
    ) as e:
        pi.step()
    assert "Delta[0]" in str(e.value) and "Delta[2]" in str(e.value)
    assert isinstance(e.value, ValueError)


def test_moment_form_equals_sample_by_sample_quadrature(buffers):
    S = SETUPS["f16"].system
    buf = buffers["f16"]
    K0 = torch.tensor([[0.3, -0.2, -0.5]], dtype=F64)
    a = make_pi(buf, S, initial_policy=K0)  # gain -> moment form
    b = make_pi(buf, S, initial_policy=lambda Z: Z @ K0.T)  # callable -> raw samples
    assert a._u_is_linear and not b._u_is_linear
    va, pa, ya = a.regression()
    vb, pb, yb = b.regression()
    torch.testing.assert_close(va, vb, rtol=1e-13, atol=0)
    # The same sums in another order: measured 2.1e-16 of the largest entry, the step's
    # policy change 3.5e-16 relative, the gain 5.6e-17 on entries ~0.4.
    torch.testing.assert_close(pa, pb, rtol=0, atol=3e-15 * float(pa.abs().max()))
    torch.testing.assert_close(ya, yb, rtol=0, atol=3e-15 * float(ya.abs().max()))
    ra, rb = a.step(), b.step()
    assert ra.policy_change_u == pytest.approx(rb.policy_change_u, rel=4e-15)
    torch.testing.assert_close(a.actor.gain(), b.actor.gain(), rtol=0, atol=6e-16)
    # and after one step the sample form of the now-linear policy agrees as well
    p1, y1 = a._policy_regression_moments()
    p2, y2 = a._policy_regression_samples(a.current_u(), a.current_delta())
    torch.testing.assert_close(p1, p2, rtol=0, atol=3e-15 * float(p1.abs().max()))
    torch.testing.assert_close(y1, y2, rtol=0, atol=3e-15 * float(y1.abs().max()))


def test_iteration_cap_is_reported(buffers):
    S = SETUPS["attitude"].system
    pi = make_pi(buffers["attitude"], S, eps_u=1e-8, eps_delta=1e-6)
    with pytest.warns(
        PolicyIterationWarning, match=r"iteration cap max_iter = 3 without converging; last policy"
    ):
        res = pi.run(3)
    assert (
        res.hit_iteration_cap
        and not res.converged
        and res.iterations == 3
        and len(res.reports) == 3
    )
    res = pi.run(30)  # resumes: the cap counts all iterations
    assert res.converged and res.iterations == 24 and len(res.reports) == 21


def test_gamma_below_minimum_does_not_converge_silently(buffers):
    S = SETUPS["f16"].system  # gamma2_min ~= 12.004
    pi = make_pi(buffers["f16"], dataclasses.replace(S, gamma2=6.0))
    with pytest.warns(PolicyIterationWarning, match="below the achievable attenuation level"):
        res = pi.run(15)
    assert res.hit_iteration_cap


def test_inadmissible_initial_policy_warns(buffers):
    S = SETUPS["f16"].system
    pi = make_pi(
        buffers["f16"], S, initial_policy=torch.tensor([[0.0, 0.0, 3.0]], dtype=F64)
    )  # A_33 + 3 > 0
    with pytest.warns(PolicyIterationWarning, match="not admissible"):
        pi.step()


def test_state_dict_resume_is_exact(buffers, tmp_path):
    S = SETUPS["position"].system
    buf = buffers["position"]
    for solver in (LeastSquares(), Gradient(batch_size=64, steps=300)):
        ref = make_pi(buf, S, solver=solver)
        for _ in range(4):
            ref.step()
        a = make_pi(buf, S, solver=solver)
        a.step(), a.step()
        path = tmp_path / "pi.pt"
        torch.save(a.state_dict(), path)
        b = make_pi(buf, S, solver=solver)
        b.load_state_dict(torch.load(path, weights_only=True))
        assert b.iteration == 2 and b.started
        b.step(), b.step()
        for mod in ("value", "actor", "disturbance"):
            torch.testing.assert_close(
                getattr(b, mod).weight, getattr(ref, mod).weight, rtol=0, atol=0
            )


def test_deterministic_given_seed(buffers):
    S = SETUPS["f16"].system
    runs = []
    for _ in range(2):
        pi = make_pi(buffers["f16"], S, solver=Gradient(batch_size=64, steps=300), seed=3)
        for _ in range(3):
            pi.step()
        runs.append(pi.actor.weight.detach().clone())
    torch.testing.assert_close(runs[0], runs[1], rtol=0, atol=0)


def test_batched_learners_with_their_own_systems_and_weights():
    """Three learners, different input gains and weights, solved in one batch."""
    base = position_channel()
    gains = [0.5, 1.0, 2.0]
    Qs = torch.stack(
        [17 * torch.eye(6, dtype=F64), 5 * torch.eye(6, dtype=F64), 30 * torch.eye(6, dtype=F64)]
    )
    g2 = torch.tensor([10.0, 6.0, 3.0], dtype=F64)  # gain 0.5 needs gamma2 > 8
    trajs = []
    for k, b in enumerate(gains):
        S = dataclasses.replace(base, B=base.B * b)
        trajs.append(record(S, 1, 200, 1, generator=torch.Generator().manual_seed(k)))
    buf = IntervalBuffer(base.dt, 0.06)
    buf.append(*(torch.cat([getattr(t, f) for t in trajs]) for f in ("x", "u", "Delta")))
    value, actor, dist = approximators(6, 3, 3, B=3)
    pi = PolicyIteration(
        buf,
        value,
        actor,
        dist,
        Q=Qs,
        R=base.R,
        gamma2=g2,
        alpha=base.alpha,
        initial_policy=base.behaviour_gain,
        eps_u=1e-8,
        eps_delta=1e-8,
    )
    res = pi.run(10)
    assert res.converged
    assert res.last.per_learner["policy_change_u"].shape == (3,)
    s = pi.solution()
    for k, b in enumerate(gains):
        sol = solve_game_are(base.A, base.B * b, base.D, Qs[k], base.R, float(g2[k]), base.alpha)
        # Measured at most 7.1e-11 over the three learners.
        assert rel(s["P"][k], sol.P) <= 7e-10 and rel(s["K"][k], sol.K) <= 7e-10


def test_known_drift_term_is_accounted_for():
    """Z' = A Z + B u + D Delta + w with a recorded known w (the paper's T_p eps_o).

    The value's HJI is
    that of (A, B, D); with ``drift`` the learner recovers it, without it the answer is biased."""
    S = f16_short_period()
    g = torch.Generator().manual_seed(5)
    E = 300
    eu = SumOfSinusoids.random((1, E, 1), 8, 2.0, 0.5, 10.0, generator=g)
    ed = SumOfSinusoids.random((1, E, 1), 8, 1.0, 0.5, 10.0, generator=g)
    ew = SumOfSinusoids.random((1, E, 3), 8, 0.5, 0.5, 10.0, generator=g)
    x0 = torch.randn(1, E, 3, generator=g, dtype=F64)

    def f(t, x):
        return x @ S.A.T + eu(t) @ S.B.T + ed(t) @ S.D.T + ew(t)

    xs, ws = [x0], [ew(torch.tensor(0.0, dtype=F64))]
    for k in range(60):
        xs.append(rk4_step(f, torch.tensor(k * S.dt, dtype=F64), xs[-1], S.dt))
        ws.append(ew(torch.tensor((k + 1) * S.dt, dtype=F64)))
    t = S.dt * torch.arange(61, dtype=F64)
    X, W = torch.stack(xs, -2), torch.stack(ws, -2)
    U = torch.stack([eu(tt) for tt in t], -2)
    Dl = torch.stack([ed(tt) for tt in t], -2)
    sol = solve_game_are(S.A, S.B, S.D, S.Q, S.R, S.gamma2, S.alpha)
    errors = {}
    for with_drift in (True, False):
        buf = IntervalBuffer(S.dt, 0.06)
        buf.append(X, U, Dl, drift=W if with_drift else None)
        pi = make_pi(
            buf, S, initial_policy=torch.zeros(1, 3, dtype=F64), eps_u=1e-9, eps_delta=1e-9
        )
        with warnings.catch_warnings():
            warnings.simplefilter(
                "ignore", PolicyIterationWarning
            )  # the biased run need not settle
            res = pi.run(10)
        assert res.converged or not with_drift
        errors[with_drift] = rel(pi.solution()["K"][0], sol.K)
    assert errors[True] <= 7e-11  # measured 6.9e-12
    assert errors[False] >= 1e-3  # measured 0.51


def test_ridge_and_rcond_options(buffers):
    S = SETUPS["position"].system
    exact = make_pi(buffers["position"], S, eps_u=1e-8, eps_delta=1e-8)
    exact.run(8)
    ridged = make_pi(
        buffers["position"], S, solver=LeastSquares(ridge=1e-10), eps_u=1e-8, eps_delta=1e-8
    )
    ridged.run(8)
    assert rel(ridged.actor.gain(), exact.actor.gain()) <= 4e-7  # the ridge's bias: 4.4e-8
    strict = make_pi(buffers["position"], S, solver=LeastSquares(rcond=0.5))
    with pytest.raises(RankDeficientError):
        strict.step()


def test_float32_learns_position_channel():
    setup = SETUPS["position"]
    buf, _ = record_buffer(setup, 1, seed=0, dtype=torch.float32)
    pi = make_pi(buf, setup.system, eps_u=1e-4, eps_delta=1e-4)
    res = pi.run(8)
    assert res.converged and pi.actor.weight.dtype == torch.float32
    sol = star("position")
    assert rel(pi.solution()["K"][0].double(), sol.K) <= 1e-4


def test_identified_model_and_initial_gain(buffers):
    S = SETUPS["attitude"].system
    A, B, D, res = identify_linear(buffers["attitude"])
    # Measured: A 5.3e-7, B 8.1e-10, D 1.1e-7, residual 1.5e-9, K0 2.7e-9.
    assert rel(A[0], S.A) <= 5e-6 and rel(B[0], S.B) <= 8e-9 and rel(D[0], S.D) <= 1e-6
    assert float(res) < 2e-8
    K0 = initial_gain_from_data(buffers["attitude"], S.Q, S.R, S.gamma2, S.alpha)
    assert K0.shape == (1, 3, 6) and rel(K0[0], star("attitude").K) <= 3e-8


# ---------------------------------------------------------------------------------------- input che
def test_learner_input_checks(buffers):
    S = SETUPS["f16"].system
    buf = buffers["f16"]
    v, a, d = approximators(3, 1, 1)
    kw = dict(Q=S.Q, R=S.R, gamma2=S.gamma2, alpha=S.alpha)
    with pytest.raises(
        ValueError, match=r"Q: expected a symmetric positive-semidefinite matrix of shape \(3, 3\)"
    ):
        PolicyIteration(buf, v, a, d, **{**kw, "Q": torch.eye(2)})
    with pytest.raises(
        ValueError,
        match=r"R: expected a symmetric positive-definite matrix, got smallest eigenvalue -1",
    ):
        PolicyIteration(buf, v, a, d, **{**kw, "R": -torch.eye(1)})
    with pytest.raises(ValueError, match=r"gamma2: expected finite values > 0"):
        PolicyIteration(buf, v, a, d, **{**kw, "gamma2": 0.0})
    with pytest.raises(ValueError, match=r"actor: expected in_dim 3, n_out 1"):
        PolicyIteration(buf, v, approximators(3, 2, 1)[1], d, **kw)
    # A gain of the wrong shape once failed inside the first iteration, named by LinearPolicy.
    for K0 in (torch.zeros(1, 5, dtype=torch.float64), torch.zeros(2, 1, 3, dtype=torch.float64)):
        with pytest.raises(ValueError, match=r"initial_policy: expected a gain of shape \(1, 3\)"):
            PolicyIteration(buf, v, a, d, initial_policy=K0, **kw)
    with pytest.raises(TypeError, match=r"BatchedMLP critic is nonlinear"):
        PolicyIteration(buf, BatchedMLP(3), a, d, **kw)
    with pytest.raises(ValueError, match=r"solver: expected 'lstsq', 'adam'"):
        PolicyIteration(buf, v, a, d, solver="rmsprop", **kw)


def test_counts_refuse_bools_and_floats(buffers):
    # These once checked `int(x) == x`: True passed as 1, 2.0 as a float count.
    S = SETUPS["f16"].system
    v, a, d = approximators(3, 1, 1)
    pi = PolicyIteration(buffers["f16"], v, a, d, Q=S.Q, R=S.R, gamma2=S.gamma2, alpha=S.alpha)
    for bad in (True, 2.0, 0):
        with pytest.raises(ValueError, match=rf"^capacity: expected an integer >= 1, got {bad!r}$"):
            IntervalBuffer(0.01, 0.02, capacity=bad)
        with pytest.raises(ValueError, match=rf"^max_iter: expected an integer >= 1, got {bad!r}$"):
            pi.run(max_iter=bad)
        with pytest.raises(ValueError, match=rf"^in_dim: expected an integer >= 1, got {bad!r}$"):
            PolynomialFeatures(bad)
        with pytest.raises(ValueError, match=rf"^n_out: expected an integer >= 1, got {bad!r}$"):
            LinearApproximator(PolynomialFeatures(3), n_out=bad)
        with pytest.raises(ValueError, match=r"^n: expected an integer in \[1, \d+\]"):
            buffers["f16"].sample(bad)
    x0 = torch.zeros(3, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"^n_steps: expected an integer >= 1, got 10\.0$"):
        simulate_linear(S.A, S.B, S.D, x0, 0.01, 10.0, lambda t, x: x[..., :1] * 0)
    # Any integer type still passes.
    assert IntervalBuffer(0.01, 0.02, capacity=np.int64(5)).capacity == 5


@pytest.mark.parametrize("bad", ["5", True])
def test_a_string_or_bool_weight_is_refused_by_name(buffers, bad):
    # torch.as_tensor failed on "5" with "invalid data type 'str'" and read True as 1.0.
    S = SETUPS["f16"].system
    v, a, d = approximators(3, 1, 1)
    kw = dict(Q=S.Q, R=S.R, gamma2=S.gamma2, alpha=S.alpha)
    for name in ("gamma2", "alpha"):
        with pytest.raises(TypeError, match=rf"^{name}: expected real numbers, got"):
            PolicyIteration(buffers["f16"], v, a, d, **{**kw, name: bad})
        with pytest.raises(TypeError, match=r"^gamma2, alpha: expected real scalars"):
            g = {"gamma2": S.gamma2, "alpha": S.alpha, name: bad}
            solve_game_are(S.A, S.B, S.D, S.Q, S.R, **g)
    # numpy's scalars and a per-learner tensor still pass.
    pi = PolicyIteration(buffers["f16"], v, a, d, **{**kw, "gamma2": np.float32(S.gamma2)})
    assert float(pi.gamma2[0]) == float(np.float32(S.gamma2))


# ---------------------------------------------------------------------------------------- buffer
def test_buffer_splits_shares_end_samples_and_checks_grid():
    buf = IntervalBuffer(0.01, 0.06)
    assert buf.n_samples == 7
    T = 3 * 6 + 1
    Z = torch.arange(2 * T * 2, dtype=F64).reshape(2, T, 2)
    assert buf.append(Z, Z[..., :1], Z[..., :1]) == 3
    d = buf.data()
    assert d.Z.shape == (2, 3, 7, 2) and d.delta_T == pytest.approx(0.06)
    torch.testing.assert_close(d.Z[:, 1, 0], d.Z[:, 0, -1])  # consecutive intervals share an end
    torch.testing.assert_close(d.Z[:, 2], Z[:, 12:19])
    buf.append(
        Z.reshape(2, 1, T, 2).expand(2, 2, T, 2).contiguous(),
        Z[..., :1].unsqueeze(1).expand(2, 2, T, 1),
        Z[..., :1].unsqueeze(1).expand(2, 2, T, 1),
    )  # episodes axis
    assert buf.n_intervals == 9
    with pytest.raises(
        ValueError, match=r"T must be k \* \(delta_T / dt\) \+ 1 = k \* 6 \+ 1.*got T = 18"
    ):
        buf.append(Z[:, :18], Z[:, :18, :1], Z[:, :18, :1])
    with pytest.raises(ValueError, match=r"delta_T: expected an integer multiple"):
        IntervalBuffer(0.01, 0.065)
    with pytest.raises(ValueError, match=r"even number of sample steps.*delta_T / dt = 5"):
        IntervalBuffer(0.01, 0.05)
    with pytest.raises(ValueError, match=r"u: expected shape \(2, 1, 19, dim\) like Z's leading"):
        buf.append(Z, Z[:, :13, :1], Z[..., :1])
    # Both documented layouts of one episode mix: (B, T, d) beside (B, 1, T, d).
    assert buf.append(Z, Z[..., :1].unsqueeze(1), Z[..., :1]) == 3
    # One episode of u beside two of Z once went in and broadcast over Z's intervals.
    episodes = Z.reshape(2, 1, T, 2).expand(2, 2, T, 2).contiguous()
    with pytest.raises(
        ValueError, match=r"u: expected shape \(2, 2, 19, dim\) .* got \(2, 19, 1\)"
    ):
        buf.append(episodes, Z[..., :1], episodes[..., :1])
    with pytest.raises(ValueError, match=r"Z: expected shape \(B=2, T, 2\)"):
        buf.append(Z[..., :1], Z[..., :1], Z[..., :1])
    with pytest.raises(ValueError, match=r"delta: the buffer does not hold this field"):
        buf.append(Z, Z[..., :1], Z[..., :1], delta=Z)


def test_buffer_sample_capacity_and_persistence(tmp_path):
    buf = IntervalBuffer(0.01, 0.02, capacity=5)
    Z = torch.randn(3, 2 * 8 + 1, 2, dtype=F64)
    buf.append(Z, Z[..., :1], Z[..., 1:])
    assert buf.n_intervals == 5  # FIFO: 8 appended, oldest 3 dropped
    torch.testing.assert_close(buf.data().Z[:, -1, -1], Z[:, -1])
    s1 = buf.sample(3, torch.Generator().manual_seed(1))
    s2 = buf.sample(3, torch.Generator().manual_seed(1))
    torch.testing.assert_close(s1.Z, s2.Z, rtol=0, atol=0)
    assert s1.Z.shape == (3, 3, 3, 2)
    with pytest.raises(ValueError, match=r"n: expected an integer in \[1, 5\]"):
        buf.sample(6)
    path = tmp_path / "buf.pt"
    torch.save(buf.state_dict(), path)
    sd = torch.load(path, weights_only=True)
    assert all(isinstance(v, torch.Tensor) for v in sd.values())
    other = IntervalBuffer(0.01, 0.02)
    other.load_state_dict(sd)
    assert other.capacity == 5
    torch.testing.assert_close(other.data().Z, buf.data().Z, rtol=0, atol=0)
    torch.testing.assert_close(other.rms("u"), buf.data().u.pow(2).mean(dim=(1, 2)).sqrt())
    with pytest.raises(ValueError, match=r"recorded with dt = 0.01 s and 2 steps per interval"):
        IntervalBuffer(0.005, 0.02).load_state_dict(sd)


def test_simpson_discount_weights_order_four():
    """int_0^T exp(-a t) sin(w t) dt by the weights: error falls 16x per halving of h."""
    a, w, T = 0.7, 9.0, 0.06
    exact = (w - math.exp(-a * T) * (a * math.sin(w * T) + w * math.cos(w * T))) / (a * a + w * w)
    errs = []
    for S in (7, 13, 25):
        h = T / (S - 1)
        c = simpson_discount_weights(S, h, a)
        t = h * torch.arange(S, dtype=F64)
        errs.append(abs(float((c * torch.sin(w * t)).sum()) - exact))
    assert errs[0] / errs[1] == pytest.approx(16, rel=0.05) and errs[1] / errs[2] == pytest.approx(
        16, rel=0.05
    )
    cb = simpson_discount_weights(5, 0.1, torch.tensor([0.0, 1.0], dtype=F64))
    assert cb.shape == (2, 5) and float(cb[0].sum()) == pytest.approx(0.4)


# ---------------------------------------------------------------------------------------- bases
def test_polynomial_kernel_gain_and_normalisation_roundtrip():
    g = torch.Generator().manual_seed(0)
    T = torch.tensor([[1.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, -1.0]], dtype=F64)  # y = e = z - xi
    feats = PolynomialFeatures(4, quadratic=True, linear=True, constant=True, coords=T)
    assert feats.n_features == 3 + 2 + 1
    J = LinearApproximator(feats, 1, batch_size=2)
    with torch.no_grad():
        J.weight.normal_(generator=g)
    Z = torch.randn(2, 50, 4, generator=g, dtype=F64)
    before = J(Z)
    J.fit_normalization(
        Z * torch.tensor([1.0, 1e-3, 5.0, 1e3], dtype=F64)
    )  # refit keeps the function
    torch.testing.assert_close(J(Z), before, rtol=1e-12, atol=1e-12)
    parts = J.decompose()
    e = Z @ T.T
    manual = (
        torch.einsum("bni,bij,bnj->bn", Z, parts["quadratic"][:, 0], Z)
        + (Z * parts["linear"][:, 0, None]).sum(-1)
        + parts["constant"][:, 0, None]
    )
    torch.testing.assert_close(manual, before[..., 0], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(
        value_gradient(J, Z),
        2 * Z @ parts["quadratic"][:, 0] + parts["linear"][:, 0, None],
        rtol=1e-12,
        atol=1e-12,
    )
    for bad, what in ((Z.numpy(), "ndarray"), (Z.long(), "torch.int64 tensor")):
        with pytest.raises(
            TypeError, match=rf"^value_gradient: Z must be a floating-point tensor, got a {what}$"
        ):
            value_gradient(J, bad)  # numpy once failed inside .detach() with an AttributeError
    assert e.shape == (2, 50, 2)
    actor = LinearApproximator(PolynomialFeatures(4, quadratic=False, linear=True), 3, batch_size=2)
    K = torch.randn(2, 3, 4, generator=g, dtype=F64)
    actor.fit_normalization(Z * 100)
    actor.set_gain(K)
    torch.testing.assert_close(actor.gain(), K, rtol=0, atol=1e-15)  # measured 1.1e-16
    torch.testing.assert_close(actor(Z), Z @ K.transpose(1, 2), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="gain: defined for purely linear features"):
        J.gain()
    with pytest.raises(ValueError, match="not representable"):
        LinearApproximator(
            PolynomialFeatures(4, quadratic=False, linear=True, coords=[0, 1]), 1
        ).set_gain(torch.ones(1, 4, dtype=F64))


def test_callable_features_and_mlp():
    feats = CallableFeatures(
        lambda Z: torch.stack([torch.sin(Z[..., 0]), Z[..., 0] * Z[..., 1]], -1),
        2,
        2,
        names=["sin z0", "z0 z1"],
    )
    Z = torch.randn(1, 30, 2, dtype=F64)
    approx = LinearApproximator(feats, 1)
    with torch.no_grad():
        approx.weight.fill_(1.0)
    before = approx(Z)
    approx.fit_normalization(Z * 7)
    torch.testing.assert_close(approx(Z), before)
    assert feats.feature_names() == ["sin z0", "z0 z1"]
    with pytest.raises(ValueError, match=r"fn: expected output shape"):
        CallableFeatures(lambda Z: Z, 2, 3)(Z)
    for output in ("linear", "square"):
        mlp = BatchedMLP(
            2, (8,), batch_size=1, output=output, generator=torch.Generator().manual_seed(0)
        )
        torch.testing.assert_close(
            mlp(torch.zeros(1, 3, 2, dtype=F64)), torch.zeros(1, 3, 1, dtype=F64)
        )
        before = mlp(Z)
        mlp.fit_normalization(Z * 3)
        mlp.set_output_scale(torch.tensor([25.0]))
        torch.testing.assert_close(mlp(Z), before, rtol=1e-12, atol=1e-12)
        g = value_gradient(mlp, Z)
        eps = 1e-6
        fd = (mlp(Z + torch.tensor([eps, 0.0])) - mlp(Z - torch.tensor([eps, 0.0])))[..., 0] / (
            2 * eps
        )
        torch.testing.assert_close(g[..., 0], fd, rtol=1e-6, atol=1e-8)


# ---------------------------------------------------------------------------------------- benchmark
def test_bench_learner_smoke():
    out = bench_learner(n_followers=(2,), n_intervals=100)
    assert {r["solver"] for r in out["results"]} == {"lstsq", "adam"}
    for r in out["results"]:
        assert r["n_followers"] == 2 and r["to_convergence_s"] > 0 and r["iterations"] >= 1
    lst = next(r for r in out["results"] if r["solver"] == "lstsq")
    assert lst["converged"] and lst["rel_error_K"] <= 1e-8  # measured 9.3e-10
    ad = next(r for r in out["results"] if r["solver"] == "adam")
    assert ad["converged"] and ad["rel_error_K"] <= 2e-8  # measured 2.0e-9


def test_augmented_channel_with_tracking_error_and_reference_state():
    """Z = [x; xi] with an autonomous reference xi' = F xi (the paper's observer state), cost on
    delta = x - xi (recorded separately): the learned 6x6 kernel and the gain on Z match the ARE of
    the
    augmented system with Q_aug = [I, -I]^T Q [I, -I]."""
    S = f16_short_period()
    F = torch.tensor([[-0.5, 1.0, 0.0], [-1.0, -0.5, 0.0], [0.0, 0.0, -0.8]], dtype=F64)
    Z3 = torch.zeros(3, 3, dtype=F64)
    A = torch.cat([torch.cat([S.A, Z3], 1), torch.cat([Z3, F], 1)])
    B = torch.cat([S.B, torch.zeros(3, 1, dtype=F64)])
    D = torch.cat([S.D, torch.zeros(3, 1, dtype=F64)])
    T = torch.cat([torch.eye(3, dtype=F64), -torch.eye(3, dtype=F64)], 1)
    g = torch.Generator().manual_seed(2)
    E = 400
    eu = SumOfSinusoids.random((1, E, 1), 8, 2.0, 0.5, 10.0, generator=g)
    ed = SumOfSinusoids.random((1, E, 1), 8, 1.0, 0.5, 10.0, generator=g)
    x0 = torch.randn(1, E, 6, generator=g, dtype=F64)
    tr = simulate_linear(A, B, D, x0, 1e-3, 60, feedback_plus_signal(None, eu), lambda t, x: ed(t))
    buf = IntervalBuffer(1e-3, 0.06)
    buf.append(tr.x, tr.u, tr.Delta, delta=tr.x @ T.T)
    value, actor, dist = approximators(6, 1, 1)
    pi = PolicyIteration(
        buf,
        value,
        actor,
        dist,
        Q=S.Q,
        R=S.R,
        gamma2=S.gamma2,
        alpha=S.alpha,
        initial_policy=torch.zeros(1, 6, dtype=F64),
        eps_u=1e-9,
        eps_delta=1e-9,
    )
    res = pi.run(10)
    sol = solve_game_are(A, B, D, T.T @ S.Q @ T, S.R, S.gamma2, S.alpha)
    assert res.converged
    # Measured 3.2e-12 (P) and 5.1e-12 (K).
    assert rel(pi.solution()["P"][0], sol.P) <= 5e-11 and rel(pi.solution()["K"][0], sol.K) <= 5e-11


def test_hand_made_learner_inputs_are_checked(buffers):
    """What a user builds by hand is checked where it once learned silently wrong (a u of one
    episode broadcast over 300, a negative ridge read as none, negative Simpson weights)."""
    from dataclasses import replace

    from torchcontain.experiments.collection import error_from_rate
    from torchcontain.experiments.trainer import estimates_b_p_hat
    from torchcontain.workflow.checkpoint import CheckpointError

    S = SETUPS["f16"].system
    d = buffers["f16"].data()
    v, a, dist = approximators(3, 1, 1)
    kw = dict(Q=S.Q, R=S.R, gamma2=S.gamma2, alpha=S.alpha)
    for bad, match in [
        (replace(d, u=d.u[:, :10]), r"^u: expected shape \(1, \d+, \d+, dim\) like Z"),
        (replace(d, dt=-d.dt), r"^dt: expected a finite sample step > 0"),
        (replace(d, Z=d.Z.clone().index_fill_(1, torch.tensor([0]), float("nan"))),
         r"^Z: expected finite values"),
        (replace(d, Delta=d.Delta.float()), r"^Delta: expected dtype/device torch.float64"),
    ]:  # fmt: skip
        with pytest.raises(ValueError, match=match):
            PolicyIteration(bad, v, a, dist, **kw)
    for bad in (dict(ridge=-1.0), dict(ridge=float("nan")), dict(rcond=-1.0), dict(rcond=1.0)):
        with pytest.raises(ValueError, match=r"^LeastSquares\.(ridge|rcond): expected"):
            LeastSquares(**bad)
    for args, match in [
        ((5, -0.1, 0.0), r"^dt: expected a finite sample step > 0"),
        ((5, 0.1, -10.0), r"^alpha: expected finite discount rates >= 0"),
        ((5, 0.1, float("nan")), r"^alpha: expected finite discount rates >= 0"),
        ((5, 0.1, torch.ones(2, 3)), r"^alpha: .* got \(2, 3\)"),
        ((5.0, 0.1, 0.0), r"^n_samples: expected an integer >= 3"),
    ]:
        with pytest.raises(ValueError, match=match):
            simpson_discount_weights(*args)
    for bad in ("0.1", True):  # torch.as_tensor: "invalid data type 'str'", True as 1
        with pytest.raises(TypeError, match=r"^alpha: expected real numbers, got"):
            simpson_discount_weights(5, 0.1, bad)
    delta = torch.zeros(5, 1, 4, 6, dtype=F64)
    for dt in (-0.01, float("nan")):
        with pytest.raises(ValueError, match=r"^error_from_rate: dt: expected a finite sample"):
            error_from_rate(delta, dt)
    for b in ([-1.0, 0.5], [float("nan")], [[1.0]]):
        with pytest.raises(CheckpointError, match=r"estimates\.b_p_hat: expected one finite gain"):
            estimates_b_p_hat({"b_p_hat": b})


def test_batched_mlp_refuses_float_widths():
    # int() once truncated them: BatchedMLP(2.7, [True]) built in_dim 2 and a width-1 layer.
    for kwargs, match in [
        (dict(in_dim=2.7), r"^in_dim: expected an integer >= 1, got 2.7"),
        (dict(in_dim=2, hidden=[True]), r"^hidden\[0\]: expected an integer >= 1, got True"),
        (dict(in_dim=2, batch_size=2.5), r"^batch_size: expected an integer >= 1, got 2.5"),
    ]:
        with pytest.raises(ValueError, match=match):
            BatchedMLP(**kwargs)


def test_identify_linear_names_what_it_was_given(buffers):
    with pytest.raises(
        TypeError, match=r"^data: expected an IntervalBuffer or IntervalData, got int"
    ):
        identify_linear(1)
    d = buffers["f16"].data()
    with pytest.raises(ValueError, match=r"^dt: expected a finite sample step > 0"):
        identify_linear(dataclasses.replace(d, dt=float("nan")))


def test_the_remaining_learner_input_checks(buffers):
    from dataclasses import replace

    from torchcontain.experiments.collection import error_from_rate

    d = buffers["f16"].data()
    for bad, match in [
        (replace(d, Z=d.Z[:, :, :-1], u=d.u[:, :, :-1], Delta=d.Delta[:, :, :-1]),
         r"^Z: expected an odd number S >= 3 of samples an interval"),
        (replace(d, drift=d.Z[..., :1]), r"^drift: expected shape \(1, \d+, \d+, 3\) like Z"),
        (replace(d, dt=True), r"^dt: expected a finite sample step > 0"),
    ]:  # fmt: skip
        with pytest.raises(ValueError, match=match):
            bad.check()
    approx = LinearApproximator(PolynomialFeatures(3), 1)
    with pytest.raises(TypeError, match=r"^Z: expected dtype torch.float64 like the approx"):
        approx(d.Z.float())
    with pytest.raises(TypeError, match=r"^dtype: expected a floating-point torch dtype"):
        LinearApproximator(PolynomialFeatures(3), 1, dtype=torch.long)
    linear = LinearApproximator(PolynomialFeatures(3, quadratic=False, linear=True), 2)
    with pytest.raises(ValueError, match=r"^K: expected finite values"):
        linear.set_gain(torch.full((2, 3), float("nan"), dtype=F64))
    with pytest.raises(TypeError, match=r"^error_from_rate: delta: expected a torch.Tensor"):
        error_from_rate(np.zeros((5, 1, 4, 6)), 0.01)
    # numpy scalars are numbers (only bools are refused).
    assert simpson_discount_weights(5, np.float32(0.1), 0.0).shape == (5,)
    assert LeastSquares(ridge=np.float32(1e-6), rcond=np.float64(1e-9)).ridge > 0
