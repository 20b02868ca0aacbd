"""The gradient learner (irl.gradient): autograd on the Bellman residual, torch.optim, whitening."""

import dataclasses
import math
import warnings

import pytest
import torch
from test_irl import rel, star  # the LQ systems' game ARE and the relative error

from torchcontain.experiments.lq import lq_setups, record_buffer
from torchcontain.experiments.trainer import value_hessians
from torchcontain.irl import (
    BatchedMLP,
    Gradient,
    IntervalBuffer,
    LinearApproximator,
    NonFiniteLossError,
    PolicyIteration,
    PolicyIterationWarning,
    PolynomialFeatures,
    ResidualValue,
)
from torchcontain.irl.gradient import hidden_layer_solve

F64 = torch.float64
SETUPS = lq_setups()

pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.xdist_group("gradient")]


@pytest.fixture(scope="module")
def position_buffer():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return record_buffer(SETUPS["position"], 1, seed=0)[0]
    finally:
        torch.set_num_threads(n)


def make_pi(buf, value=None, **kw):
    S = SETUPS["position"].system
    n, m, q = S.dims
    lin = lambda: PolynomialFeatures(n, quadratic=False, linear=True)  # noqa: E731
    value = LinearApproximator(PolynomialFeatures(n), 1, 1, dtype=F64) if value is None else value
    return PolicyIteration(
        buf,
        value,
        LinearApproximator(lin(), m, 1, dtype=F64),
        LinearApproximator(lin(), q, 1, dtype=F64),
        Q=S.Q,
        R=S.R,
        gamma2=S.gamma2,
        alpha=S.alpha,
        initial_policy=S.behaviour_gain,
        **kw,
    )


def test_residual_from_forward_passes_equals_the_row_form_with_its_autograd_gradient(
    position_buffer,
):
    """The loss the learner minimises is defined by the modules' forward passes at every sample
    (BellmanRegression.residual); the learner evaluates it as rows Theta w - y of the moment
    form. Same residual and same autograd gradient to 1e-10 (measured ~1e-13), at random
    weights, both before the first step (u^0, Delta^0 = 0) and after one."""
    gen = torch.Generator().manual_seed(1)
    for started in (False, True):
        pi = make_pi(position_buffer)
        if started:
            pi.step()
        u_n, D_n = pi.current_u(), pi.current_delta()
        vcols, pcols, y = pi.regression()
        mods = (pi.value, pi.actor, pi.disturbance)
        with torch.no_grad():
            for mod in mods:
                mod.weight.copy_(torch.randn(mod.weight.shape, generator=gen, dtype=F64))
        idx = torch.arange(0, pi.N, 3)
        res = pi.residual(idx, u_n=u_n, D_n=D_n)
        w = torch.cat([mod.weight.reshape(1, -1) for mod in mods], -1)
        Theta = torch.cat([vcols, pcols], -1)[:, idx]
        rows = (Theta @ w.unsqueeze(-1)).squeeze(-1) - y[:, idx]
        assert rel(res, rows) <= 3e-15  # measured 2.2e-16
        g_res = torch.autograd.grad(res.pow(2).mean(), [mod.weight for mod in mods])
        w_leaf = w.detach().requires_grad_(True)
        loss = ((Theta @ w_leaf.unsqueeze(-1)).squeeze(-1) - y[:, idx]).pow(2).mean()
        (g_rows,) = torch.autograd.grad(loss, w_leaf)
        assert rel(torch.cat([g.reshape(1, -1) for g in g_res], -1), g_rows) <= 3e-14  # 3.1e-15


def test_full_batch_closed_form_equals_autograd_of_the_rows():
    """The full-batch loop uses the whitened loss in closed form (diagonal Hessian, gradient
    ``2 (h phi + b)``, no autograd graph). On columns with a condition number of ~1e6 (the
    position channel's size), floored or not: the same loss and the same gradient as autograd
    of the rows loss (measured 6.5e-15 and 2.3e-14 relative)."""
    from torchcontain.irl.gradient import _gram_loss_and_grad, _rows_loss, _whitening

    gen = torch.Generator().manual_seed(0)
    scale = torch.logspace(0, -6, 12, dtype=F64)
    Tn = torch.randn(3, 200, 12, generator=gen, dtype=F64) * scale
    r0 = torch.randn(3, 200, generator=gen, dtype=F64)
    for floor in (1e-13, 1e-4):  # no direction floored / the weakest ones floored
        T, X, *_, h = _whitening(Tn, Gradient(whiten_floor=floor))
        assert rel(X, Tn @ T) <= 2e-13  # the stable form of the same product (measured 1.6e-14)
        floored = bool((h < 1.0 - 1e-12).any())
        assert floored == (floor > 1e-6)  # the floor acts on the ~1e-6 columns only
        phi = torch.randn(3, 12, generator=gen, dtype=F64, requires_grad=True)
        rows = _rows_loss(phi, X, r0)
        (g_auto,) = torch.autograd.grad(rows.sum(), phi)
        b = (X.transpose(1, 2) @ r0.unsqueeze(-1)).squeeze(-1) / 200
        loss, g = _gram_loss_and_grad(phi.detach(), h, b, r0.pow(2).mean(1))
        assert rel(loss, rows) <= 4e-15  # measured 3.7e-16
        assert rel(g, g_auto) <= 8e-15  # measured 8.0e-16


@pytest.mark.parametrize(
    "solver, tol",  # tol: 10x the measured 2.1e-11, 2.6e-15 and 1.4e-9
    [
        (Gradient(optimizer="sgd", lr=0.5, schedule="constant", steps=400), 2e-10),
        (Gradient(optimizer="lbfgs", lr=1.0, schedule="constant", steps=5), 3e-14),
        (Gradient(batch_size=64, steps=3000, lr=0.05), 1.5e-8),
    ],
    ids=["sgd", "lbfgs", "adam-minibatch"],
)
def test_other_optimizers_and_minibatches_reach_the_least_squares_solution(
    position_buffer, solver, tol
):
    ls = make_pi(position_buffer)
    gd = make_pi(position_buffer, solver=solver)
    for _ in range(3):
        ls.step()
        gd.step()
    assert rel(gd.actor.gain()[0], ls.actor.gain()[0]) <= tol


def test_mlp_value_learns_the_position_channel(position_buffer):
    """An MLP value (``output="square"``) with linear actor and disturbance, Adam with autograd
    through the network: the greedy gain and the value's Hessian at 0 against the game ARE."""
    setup = dataclasses.replace(SETUPS["position"], episodes=600)
    buf, _ = record_buffer(setup, 1, seed=2)
    value = BatchedMLP(6, (32,), output="square", generator=torch.Generator().manual_seed(0))
    pi = make_pi(buf, value=value, solver=Gradient(steps=1500, lr=0.02, lr_final=1e-6))
    for _ in range(5):
        pi.step()
    sol = star("position")
    H = torch.func.hessian(lambda z: pi.value(z.reshape(1, 6))[0, 0])(torch.zeros(6, dtype=F64))
    err_K, err_P = rel(pi.actor.gain()[0], sol.K), rel(0.5 * H, sol.P)
    # Measured: gain 3.2e-2, Hessian 8.2e-2 (the fit is worst near 0, where data are sparse).
    assert err_K <= 5e-2 and err_P <= 0.2, (err_K, err_P)


def residual_value(n, width=8, batch=1):
    quad = LinearApproximator(PolynomialFeatures(n), 1, batch, dtype=F64)
    gen = torch.Generator().manual_seed(0)
    return ResidualValue(quad, BatchedMLP(n, (width,), 1, batch, output="linear", generator=gen))


def test_residual_value_learns_the_lq_position_system_as_least_squares(position_buffer):
    """The quadratic plus a tanh network (D45), the hidden layer stepped by Adam after each
    whitened solve of the linear weights: on the LQ position system (the buffer the quadratic
    learns from) it converges like least squares to the game ARE's gain and the network's
    Hessian at 0 stays small. Measured: gain 1.2e-9 from the ARE's and from least squares',
    the value's Hessian/2 1.1e-9 from P, both in 5 iterations. (The quadratic fits these data
    to rounding, so the hidden layer has nothing to learn here: the next test shows it
    learning.)"""
    n = SETUPS["position"].system.dims[0]
    value = residual_value(n)
    pi = make_pi(position_buffer, value=value, solver=Gradient(hidden_steps=10))
    ls = make_pi(position_buffer)
    ls.run(12)
    while not pi.converged and pi.iteration < 12:
        pi.step()
    assert pi.converged and pi.iteration == ls.iteration
    sol = star("position")
    H = torch.func.hessian(lambda z: pi.value(z.reshape(1, n))[0, 0])(torch.zeros(n, dtype=F64))
    err_K, err_ls, err_P = (
        rel(pi.actor.gain()[0], sol.K),
        rel(pi.actor.gain()[0], ls.actor.gain()[0]),
        rel(0.5 * H, sol.P),
    )
    assert err_ls <= 1e-8 and err_K <= 1e-8 and err_P <= 1e-8, (err_K, err_ls, err_P)


def test_output_layer_columns_equal_the_networks_forward_pass_with_a_recorded_drift():
    """The regression columns of the network's output layer (the drift term by a JVP) times its
    weights equal the network's part of (18) from its forward pass and autograd gradient.
    Measured 5.8e-16 relative."""
    S = SETUPS["position"].system
    n, m, q = S.dims
    g = torch.Generator().manual_seed(0)
    buf = IntervalBuffer(0.01, 0.1)
    t = torch.linspace(0, 2, 201, dtype=F64)[:, None]
    rand = lambda k: torch.randn(1, 201, k, generator=g, dtype=F64)  # noqa: E731
    buf.append(torch.sin(t * torch.arange(1, n + 1, dtype=F64))[None], rand(m), rand(q),
               drift=rand(n))  # fmt: skip
    value = residual_value(n)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PolicyIterationWarning)  # 20 intervals: underdetermined
        pi = make_pi(buf, value=value, solver="adam")
    with torch.no_grad():
        value.mlp.weights[-1].normal_(generator=g)
        net = pi.value_net
        cols = (pi._hidden_columns() @ net.weights[-1].transpose(-1, -2)).squeeze(-1)
        forward = pi._value_part(None, net)
    assert pi.data.drift is not None
    assert float((cols - forward).abs().max() / forward.abs().max()) <= 5e-15


@pytest.mark.parametrize(("optimizer", "lr", "ratio"), [("adam", 1e-2, 0.5), ("lbfgs", 0.5, 0.1)])
def test_hidden_layer_solve_learns_what_its_frozen_features_cannot_fit(optimizer, lr, ratio):
    """A target that is not quadratic, ``|Z|^2 + tanh(4 Z_1 - 2) + tanh 2``, on the quadratic's
    columns and a width-8 tanh layer's: 50 hidden-layer steps, each after the linear solve,
    lower the loss below the least-squares optimum of the frozen initial features (computed
    apart, by ``torch.linalg.lstsq``). Measured relative losses: frozen 1.17e-2 / 1.15e-2 (two
    learners), Adam 3.0e-3 / 2.8e-3 (0.26 of it), L-BFGS at rate 0.5 3.0e-4 / 3.5e-4 (0.03);
    the curves hold one entry a step."""
    B, N, n = 2, 200, 2
    Z = torch.randn(B, N, n, generator=torch.Generator().manual_seed(1), dtype=F64)
    Fq = PolynomialFeatures(n)(Z)
    y = Z.pow(2).sum(-1) + torch.tanh(4 * Z[..., 0] - 2) + math.tanh(2)
    gen = torch.Generator().manual_seed(0)
    mlp = BatchedMLP(n, (8,), 1, B, output="linear", generator=gen, dtype=F64)
    mlp.fit_normalization(Z)
    hidden = [mlp.weights[0], mlp.biases[0]]
    columns = lambda: torch.cat([Fq, mlp.hidden_features(Z)], -1)  # noqa: E731

    def loss(w):
        with torch.no_grad():
            r = (columns() @ w.unsqueeze(-1)).squeeze(-1) - y
            return r.pow(2).mean(1) / y.pow(2).mean(1)

    with torch.no_grad():
        frozen = torch.linalg.lstsq(columns(), y.unsqueeze(-1)).solution.squeeze(-1)
    solver = Gradient(optimizer=optimizer, steps=200, hidden_steps=50, hidden_lr=lr,
                      output_ridge=0.0)  # fmt: skip
    w0 = torch.zeros_like(frozen)
    w, hist = hidden_layer_solve(columns, y, w0, hidden, solver, gen, slice(Fq.shape[-1], None))
    assert (loss(w) <= ratio * loss(frozen)).all(), (loss(w), loss(frozen))
    assert len(hist.loss) == len(hist.grad_norm) == len(hist.lr) > 50


def test_residual_value_starts_as_its_quadratic_and_checks_its_parts(position_buffer):
    value = residual_value(3, batch=2)
    with torch.no_grad():
        value.quadratic.weight.normal_()
    Z = torch.randn(2, 5, 3, dtype=F64)
    torch.testing.assert_close(value(Z), value.quadratic(Z), rtol=0, atol=0)
    # Its kernel and value_hessians (Hessian-vector products) agree with the full Hessian.
    with torch.no_grad():
        value.mlp.weights[-1].normal_()
    full = torch.func.hessian(lambda z: value(z.reshape(2, 1, 3)).sum())(
        torch.zeros(2, 3, dtype=F64)
    )
    blocks = torch.stack([full[i, :, i] for i in range(2)])
    torch.testing.assert_close(value_hessians(value, 2, 3), blocks, rtol=1e-12, atol=0)
    net = torch.func.hessian(lambda z: value.mlp(z.reshape(2, 1, 3)).sum())(
        torch.zeros(2, 3, dtype=F64)
    )
    torch.testing.assert_close(
        2 * value.kernel(), blocks - torch.stack([net[i, :, i] for i in range(2)])
    )
    # network_fraction: the RMS of what the network adds to the value over the quadratic's.
    with torch.no_grad():
        added, quad = (value(Z) - value.quadratic(Z)).squeeze(-1), value.quadratic(Z).squeeze(-1)
    expected = added.pow(2).mean(1).sqrt() / quad.pow(2).mean(1).sqrt()
    assert (expected > 0).all()
    torch.testing.assert_close(value.network_fraction(Z), expected, rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="at least one hidden layer"):
        ResidualValue(
            LinearApproximator(PolynomialFeatures(3), 1, 2, dtype=F64), BatchedMLP(3, (), 1, 2)
        )
    lin = LinearApproximator(PolynomialFeatures(3), 1, 2, dtype=F64)
    with pytest.raises(TypeError, match="output='linear'"):
        ResidualValue(lin, BatchedMLP(3, (4,), 1, 2, output="square"))
    with pytest.raises(
        ValueError, match=r"the same in_dim and batch_size, got \(3, 2\) and \(3, 1\)"
    ):
        ResidualValue(lin, BatchedMLP(3, (4,), 1, 1))
    with pytest.raises(TypeError, match="a ResidualValue critic is nonlinear in its weights"):
        make_pi(position_buffer, value=residual_value(6), solver="lstsq")


def test_an_mlp_value_with_more_weights_than_equations_is_warned(position_buffer):
    """Eq. (18) with more unknowns than intervals does not identify the actor: the default
    MLP (32 wide: 488 weights, plus 36 of the actor and the disturbance) on a buffer of fewer
    intervals is warned with both counts; the 600-interval buffer of the MLP test is not."""
    N = position_buffer.data().Z.shape[1]
    assert N < 524
    value = BatchedMLP(6, (32,), output="square", generator=torch.Generator().manual_seed(0))
    with pytest.warns(PolicyIterationWarning, match=f"524 unknowns and the data {N} equations"):
        make_pi(position_buffer, value=value, solver=Gradient())
    setup = dataclasses.replace(SETUPS["position"], episodes=600)
    buf, _ = record_buffer(setup, 1, seed=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error", PolicyIterationWarning)
        make_pi(buf, value=value, solver=Gradient())


@pytest.mark.parametrize("n_state", [6, 9])
def test_the_trainers_mlp_value_can_have_a_full_rank_kernel(n_state):
    """``V = mean_k h_k^2`` has a Hessian at 0 of rank at most its number of squared outputs:
    with 8 of them the default design's 9-state channels (D38) could never have their positive
    definite game-ARE kernel. The trainer's MLP has ``max(8, n_state)``; the rank is measured
    on its initialisation."""
    from torchcontain.experiments.trainer import make_approximators

    value = make_approximators(1, F64, value="mlp", n_state=n_state, mlp_skip=False)["value"]
    H = torch.func.hessian(lambda z: value(z.reshape(1, -1))[0, 0])(torch.zeros(n_state, dtype=F64))
    assert int(torch.linalg.matrix_rank(H)) == n_state


def test_bad_input_is_named():
    for kw, match in (
        ({"lr": 0.0}, r"Gradient\.lr: expected a finite number > 0"),
        ({"lr": -1.0}, r"Gradient\.lr"),
        ({"optimizer": "rmsprop"}, r"Gradient\.optimizer: expected one of"),
        ({"batch_size": 0}, r"Gradient\.batch_size"),
        ({"steps": 0}, r"Gradient\.steps"),
    ):
        with pytest.raises(ValueError, match=match):
            Gradient(**kw)


def test_minibatch_larger_than_the_buffer_and_non_finite_loss(position_buffer):
    with pytest.raises(ValueError, match=r"batch_size: 100000 intervals per minibatch, the buffer"):
        make_pi(position_buffer, solver=Gradient(batch_size=100000))
    pi = make_pi(position_buffer, solver="adam")
    pi.step()
    good = pi.actor.weight.detach().clone()
    pi.solver = Gradient(optimizer="sgd", lr=1e6, schedule="constant")
    with pytest.raises(NonFiniteLossError, match=r"at gradient step \d+ of policy iteration 1"):
        pi.step()
    assert torch.equal(pi.actor.weight, good)  # the modules keep the last good iteration


def test_residual_value_non_finite_loss_names_the_iteration_and_keeps_the_last_good(
    position_buffer,
):
    """The hidden-layer learner (D45) reports a diverging linear solve like the others and
    leaves the value, actor and disturbance at the last good iteration."""
    n = SETUPS["position"].system.dims[0]
    pi = make_pi(position_buffer, value=residual_value(n), solver=Gradient(hidden_steps=2))
    pi.step()
    good = [p.detach().clone() for p in (*pi.value.parameters(), pi.actor.weight)]
    pi.solver = Gradient(optimizer="sgd", lr=1e6, schedule="constant", hidden_steps=2)
    with pytest.raises(NonFiniteLossError, match=r"at gradient step \d+ of policy iteration 1"):
        pi.step()
    now = [p.detach() for p in (*pi.value.parameters(), pi.actor.weight)]
    assert all(torch.equal(a, b) for a, b in zip(now, good, strict=True))


def test_trainer_names_the_channel_and_keeps_the_last_good_checkpoint():
    from torchcontain import experiments as tr
    from torchcontain.experiments.scenarios import paper_scenario
    from torchcontain.workflow.config import ExperimentConfig, load_config

    cfg = load_config(
        ExperimentConfig,
        None,
        [
            "learner.attitude.integral_weight=null",  # the paper's channel: 57 unknowns
            "learner.attitude.n_intervals=64",
            "learner.attitude.solver=sgd",
            "learner.attitude.gd_lr=1e6",
            "learner.attitude.gd_schedule=constant",
        ],
    )
    saved = []
    trainer = tr.CascadeTrainer(cfg, paper_scenario(), save=lambda pl, step: saved.append(pl))
    with pytest.raises(NonFiniteLossError, match=r"attitude channel, follower\(s\) \[0, 1, 2, 3\]"):
        trainer.run()
    assert saved and saved[-1]["counters"]["stage"] == "attitude"
    assert saved[-1]["replay"]["attitude"] is not None  # the collected data are kept


def test_the_trainers_mlp_value_and_its_hidden_layer_settings_come_from_the_config():
    """``value=mlp`` builds the quadratic-skip value (D45) whose solver carries the
    ``gd_hidden_*`` and ``gd_output_ridge`` settings; ``mlp_skip=false`` the network alone;
    bad settings are named."""
    from torchcontain import experiments as tr
    from torchcontain.experiments.scenarios import paper_scenario
    from torchcontain.workflow.config import ConfigError, ExperimentConfig, load_config

    over = ["learner.attitude.n_intervals=64", "learner.attitude.solver=adam",
            "learner.attitude.value=mlp", "learner.attitude.mlp_width=4",
            "learner.attitude.gd_hidden_steps=3", "learner.attitude.gd_hidden_lr=0.5",
            "learner.attitude.gd_hidden_lr_decay=0.25", "learner.attitude.gd_output_ridge=1e-3"]  # fmt: skip
    cfg = load_config(ExperimentConfig, None, over)
    trainer = tr.CascadeTrainer(cfg, paper_scenario())
    buf = trainer._collect("attitude")
    # 64 intervals against 103 (then 139) unknowns: said, not silent (the settings are the test's)
    with pytest.warns(PolicyIterationWarning, match=r"has 103 unknowns and the data 64 equat"):
        pi = tr.make_learner(buf, cfg.learner.attitude, 0)
    assert isinstance(pi.value, ResidualValue) and pi.value.mlp.weights[0].shape[1] == 4
    s = pi.solver
    assert (s.hidden_steps, s.hidden_lr, s.hidden_lr_decay, s.output_ridge) == (3, 0.5, 0.25, 1e-3)
    h = pi.step().history  # the per-step curves: the hidden steps, then the last linear solve
    assert len(h.loss) == len(h.grad_norm) == len(h.lr) > 3
    with pytest.warns(PolicyIterationWarning, match=r"has 139 unknowns and the data 64 equat"):
        plain = tr.make_learner(buf, dataclasses.replace(cfg.learner.attitude, mlp_skip=False), 0)
    assert isinstance(plain.value, BatchedMLP) and plain.value.output == "square"
    for key, match in (
        ("gd_hidden_lr_decay=0", "gd_hidden_lr_decay: expected a number in"),
        ("gd_hidden_lr=-1", "gd_hidden_lr"),
        ("gd_hidden_steps=0", "gd_hidden_steps"),
        ("gd_output_ridge=-1", "gd_output_ridge"),
    ):
        with pytest.raises(ConfigError, match=match):
            load_config(ExperimentConfig, None, [f"learner.attitude.{key}"])
