"""The team simulator against scipy, batching, equilibria, diagnostics and bad input (float64)."""

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from torchcontain.sim import integrators
from torchcontain.sim.disturbances import PaperDisturbance
from torchcontain.sim.dynamics import commands_to_rotor_speeds_sq, follower_rhs
from torchcontain.sim.leaders import paper_leader_dynamics
from torchcontain.sim.observer import observer_rhs
from torchcontain.sim.params import GRAVITY, QuadrotorParams
from torchcontain.sim.simulator import NonFiniteStateError, TeamSimulator, TeamState, Trajectory

D64 = torch.float64
LEADERS0 = [
    [-0.5, -0.4, -8.7],
    [-7.7, -4.8, -0.2],
    [-0.1, 0.2, 0.0],
    [-0.5, 9.0, -0.5],
    [-7.3, 5.0, 1.0],
]
FOLLOWERS0 = [[8.0, 5.0, 0.0], [-2.0, 3.0, -4.0], [1.0, 6.0, 2.0], [0.2, 8.4, 0.1]]


def ring_graph(n_f=4, n_l=5):
    A = torch.zeros(n_f, n_f, dtype=D64)
    for i in range(n_f):
        A[i, (i + 1) % n_f] = 1.0
    pin = torch.zeros(n_f, n_l, dtype=D64)
    for v in range(n_l):
        pin[v % n_f, v] = 1.0
    return A, pin


def paper_sim(**kw):
    A, pin = ring_graph()
    kw.setdefault("disturbance", PaperDisturbance(torque_scale=1e-5))
    return TeamSimulator(QuadrotorParams.paper(), A, pin, **kw)


def paper_state(sim, W=None):
    lead = torch.zeros(5, 6, dtype=D64)
    lead[:, :3] = torch.tensor(LEADERS0, dtype=D64)
    fol = torch.zeros(4, 12, dtype=D64)
    fol[:, :3] = torch.tensor(FOLLOWERS0, dtype=D64)
    return sim.initial_state(lead, fol, n_worlds=W)


class HoverPD:
    """Model-based cascade used as a test controller: position PD on the observer reference
    with its acceleration as feed-forward -> thrust vector -> attitude reference (psi_r = 0)
    -> attitude PD through the inverse rotational model. Smooth, never saturates here."""

    def __init__(self, sim, kp=1.0, kd=2.0, ka=100.0, kad=20.0):
        self.sim, self.kp, self.kd, self.ka, self.kad = sim, kp, kd, ka, kad
        P = sim.params
        self.b_p, self.J, self.b_th = P.b_p.unsqueeze(-1), P.J, P.b_theta

    def __call__(self, t, s: TeamState):
        f, ref = s.followers, s.observers
        a_ff = self.sim.observer_rate(s)[..., 3:6]
        a = self.kp * (ref[..., :3] - f[..., :3]) + self.kd * (ref[..., 3:] - f[..., 3:6]) + a_ff
        a = a + torch.tensor([0.0, 0.0, GRAVITY], dtype=f.dtype)
        n = a.norm(dim=-1, keepdim=True)
        z = a / n
        phi_r = torch.asin(-z[..., 1])
        theta_r = torch.atan2(z[..., 0], z[..., 2])
        Th_r = torch.stack([phi_r, theta_r, torch.zeros_like(phi_r)], -1)
        alpha = self.ka * (Th_r - f[..., 6:9]) - self.kad * f[..., 9:12]
        u_att = self.J * alpha / self.b_th
        return torch.cat([n / self.b_p, u_att], -1), None, {"Theta_r": Th_r}


def scipy_reference(sim, state0, controller, t_eval, method="DOP853"):
    W = state0.followers.shape[0]
    rhs = lambda t, y: (
        sim.rhs(t, torch.from_numpy(y).reshape(W, -1), controller).reshape(-1).numpy()
    )
    sol = solve_ivp(
        rhs,
        (float(t_eval[0]), float(t_eval[-1])),
        state0.pack().reshape(-1).numpy(),
        method=method,
        rtol=1e-10,
        atol=1e-12,
        t_eval=t_eval,
    )
    assert sol.success, sol.message
    return torch.from_numpy(sol.y.T.copy()).reshape(len(t_eval), W, -1)


def block_relative_error(traj: Trajectory, ref_flat, n_c=0):
    """Largest error of each part (leaders, observers, followers) relative to that part's scale."""
    T, W = ref_flat.shape[:2]
    ref = TeamState.unpack(ref_flat.reshape(T * W, -1), 5, 4, n_c)
    out = {}
    for name in ("leaders", "observers", "followers"):
        r = getattr(ref, name).reshape(T, W, -1)
        x = getattr(traj, name).reshape(T, W, -1)
        out[name] = ((x - r).abs().max() / r.abs().max()).item()
    return out


def test_open_loop_matches_dop853():
    sim = paper_sim()
    s0 = paper_state(sim)
    u = QuadrotorParams.paper().hover_command() * 1.02 + torch.tensor(
        [0.0, 2e-6, -1e-6, 1e-6], dtype=D64
    )
    ctrl = lambda t, s: u.expand(s.followers.shape[0], 4, 4)
    traj = sim.rollout(s0, ctrl, 2.0, record_every=100)
    ref = scipy_reference(sim, s0, ctrl, traj.t.numpy())
    err = block_relative_error(traj, ref)
    assert max(err.values()) <= 1e-8, err
    assert traj.followers[-1, 0, :, 6:9].abs().max() > 0.05  # the vehicles really rotated


def test_closed_loop_matches_dop853():
    sim = paper_sim()
    s0 = paper_state(sim)
    # Observers start at the leaders' centroid, so the followers have somewhere to go.
    s0 = s0._replace(
        observers=torch.cat(
            [
                s0.leaders[..., :3].mean(1, keepdim=True).expand(1, 4, 3),
                torch.zeros(1, 4, 3, dtype=D64),
            ],
            -1,
        )
    )
    ctrl = HoverPD(sim)
    traj = sim.rollout(s0, ctrl, 2.0, record_every=100)
    assert not traj.saturated.any()
    ref = scipy_reference(sim, s0, ctrl, traj.t.numpy())
    err = block_relative_error(traj, ref)
    assert max(err.values()) <= 1e-8, err
    # The diagnostics are the ones of the recorded states.
    k = 7
    rate, info = sim.evaluate(traj.t[k], traj.state(k), ctrl)
    torch.testing.assert_close(traj.u_cmd[k], info.u_cmd, rtol=0, atol=0)
    torch.testing.assert_close(
        traj.accel[k],
        torch.cat([rate.followers[..., 3:6], rate.followers[..., 9:]], -1),
        rtol=0,
        atol=0,
    )
    torch.testing.assert_close(traj.signals["Theta_r"][k], info.signals["Theta_r"], rtol=0, atol=0)
    torch.testing.assert_close(traj.xi_dot[k], rate.observers, rtol=0, atol=0)
    # The followers are pulled towards their references.
    d0 = (traj.followers[0, ..., :3] - traj.observers[0, ..., :3]).norm(dim=-1).max()
    d1 = (traj.followers[-1, ..., :3] - traj.observers[-1, ..., :3]).norm(dim=-1).max()
    assert d1 < 0.5 * d0


def random_team_states(sim, W, seed):
    g = torch.Generator().manual_seed(seed)
    s = paper_state(sim, W)
    return TeamState(
        s.leaders + torch.randn(W, 5, 6, generator=g, dtype=D64),
        s.observers + torch.randn(W, 4, 6, generator=g, dtype=D64),
        s.followers + 0.1 * torch.randn(W, 4, 12, generator=g, dtype=D64),
        s.ctrl,
    )


def test_world_in_a_batch_of_1000_equals_world_alone():
    sim = paper_sim()
    ctrl = HoverPD(sim)
    s0 = random_team_states(sim, 1000, seed=1)
    batch = sim.rollout(s0, ctrl, 0.02, record_every=10)
    for w in (0, 417, 999):
        alone = sim.rollout(TeamState(*(v[w : w + 1] for v in s0)), ctrl, 0.02, record_every=10)
        for name in ("leaders", "observers", "followers", "u_applied", "accel", "xi_dot"):
            a, b = getattr(batch, name)[:, w : w + 1], getattr(alone, name)
            # Measured exactly equal; a few ulps allowed for batched kernels elsewhere.
            assert (a - b).abs().max() <= 1e-15 * b.abs().max(), name


def test_heterogeneous_worlds_with_per_world_params_rk4_and_ros2():
    W = 3
    g = torch.Generator().manual_seed(2)
    base = QuadrotorParams.paper()
    P = QuadrotorParams(
        m=1.0 + 0.3 * torch.rand(W, 4, generator=g, dtype=D64),
        J=base.J,
        k_omega=base.k_omega,
        l_t=base.l_t,
        k_tau=base.k_tau,
    )
    A, pin = ring_graph()
    for integrator in ("rk4", "ros2"):
        sim = TeamSimulator(P, A, pin, integrator=integrator)
        ctrl = HoverPD(sim)
        s0 = random_team_states(sim, W, seed=3)
        batch = sim.rollout(s0, ctrl, 0.02, record_every=20)
        for w in range(W):
            Pw = QuadrotorParams(
                m=P.m[w], J=P.J[w], k_omega=P.k_omega[w], l_t=P.l_t[w], k_tau=P.k_tau[w]
            )
            sim_w = TeamSimulator(Pw, A, pin, integrator=integrator)
            alone = sim_w.rollout(
                TeamState(*(v[w : w + 1] for v in s0)), HoverPD(sim_w), 0.02, record_every=20
            )
            d = (
                batch.followers[:, w : w + 1] - alone.followers
            ).abs().max() / alone.followers.abs().max()
            assert d <= 1e-15, (integrator, w, d)  # measured exactly equal


def test_hover_is_an_equilibrium_of_the_team():
    sim = paper_sim(disturbance=None)
    s0 = paper_state(sim, 2)
    hover = sim.params.hover_command()
    traj = sim.rollout(s0, lambda t, s: hover.expand(2, 4, 4), 0.5, record_every=100)
    assert torch.equal(traj.followers[-1], s0.followers)  # exactly: every rate is 0
    assert not traj.accel.any() and not traj.saturated.any()
    assert (traj.leaders[-1] - s0.leaders).abs().max() > 0.1  # while the leaders fly


def test_step_is_rk4_on_rhs_and_observer_rate_is_eq7():
    sim = paper_sim()
    ctrl = HoverPD(sim)
    s0 = random_team_states(sim, 4, seed=4)
    t = torch.tensor(0.37, dtype=D64)
    ref = integrators.rk4_step(lambda tt, x: sim.rhs(tt, x, ctrl), t, s0.pack(), sim.dt)
    torch.testing.assert_close(sim.step(t, s0, ctrl).pack(), ref, rtol=0, atol=0)
    A, pin = ring_graph()
    torch.testing.assert_close(
        sim.observer_rate(s0),
        observer_rhs(s0.observers, s0.leaders, A, pin, paper_leader_dynamics, 10.0),
        rtol=1e-15,
        atol=1e-14,
    )
    rate, info = sim.evaluate(t, s0, ctrl)
    d_p, d_t = PaperDisturbance(torque_scale=1e-5)(t, 4, 4, D64, "cpu")
    torch.testing.assert_close(
        rate.followers,
        follower_rhs(s0.followers, info.u_applied, d_p, d_t, sim.params),
        rtol=0,
        atol=0,
    )
    torch.testing.assert_close(rate.leaders, paper_leader_dynamics(s0.leaders), rtol=0, atol=0)
    torch.testing.assert_close(info.d_theta, d_t, rtol=0, atol=0)
    adv = sim.advance(t, s0, ctrl, 3)
    x = s0
    for k in range(3):
        x = sim.step(t + k * sim.dt, x, ctrl)
    torch.testing.assert_close(adv.pack(), x.pack(), rtol=0, atol=1e-15)


def test_saturation_is_reported_and_applied_commands_are_feasible():
    sim = paper_sim(w2_max=4.0)
    s0 = paper_state(sim)
    u = torch.tensor(
        [[9.81, 0, 0, 0], [9.81, 5.0, 0, 0], [20.0, 0, 0, 0], [1.0, 0, 0, 0.5]], dtype=D64
    )
    traj = sim.rollout(s0, lambda t, s: u.expand(1, 4, 4), 0.002)
    assert traj.saturated[0, 0].tolist() == [False, True, True, False]
    torch.testing.assert_close(traj.u_cmd[0, 0], u, rtol=0, atol=0)
    w2 = commands_to_rotor_speeds_sq(traj.u_applied[0, 0])
    assert torch.all(w2 >= 0) and torch.all(w2 <= 4.0 + 1e-14)
    torch.testing.assert_close(traj.u_applied[0, 0, [0, 3]], u[[0, 3]], rtol=0, atol=0)


def test_trajectory_records_and_npz(tmp_path):
    sim = paper_sim()
    ctrl = HoverPD(sim)
    traj = sim.rollout(paper_state(sim, 2), ctrl, 0.013, record_every=5, t0=1.0)
    np.testing.assert_allclose(traj.t.numpy(), [1.0, 1.005, 1.010, 1.013], rtol=0, atol=1e-12)
    assert traj.followers.shape == (4, 2, 4, 12) and traj.ctrl.shape == (4, 2, 4, 0)
    assert traj.saturated.dtype == torch.bool and traj.signals["Theta_r"].shape == (4, 2, 4, 3)
    path = tmp_path / "traj.npz"
    traj.save_npz(path)
    data = np.load(path)
    for key in (
        "t",
        "leaders",
        "observers",
        "followers",
        "u_cmd",
        "u_applied",
        "saturated",
        "d_p",
        "d_theta",
        "accel",
        "xi_dot",
        "signals/Theta_r",
    ):
        assert key in data.files
    np.testing.assert_array_equal(data["followers"], traj.followers.numpy())
    seen = []
    sim.rollout(paper_state(sim), ctrl, 0.01, record_every=4, progress=seen.append)
    assert seen == [0.4, 0.8, 1.0]


class TwoSignals(HoverPD):
    def __call__(self, t, s):
        u, cdot, sig = super().__call__(t, s)
        return u, cdot, {**sig, "thrust": u[..., :1]}


def test_a_rollout_records_the_signals_asked_for_and_refuses_unknown_ones():
    sim = paper_sim()
    ctrl = TwoSignals(sim)
    full = sim.rollout(paper_state(sim, 2), ctrl, 0.02, record_every=2)
    part = sim.rollout(paper_state(sim, 2), ctrl, 0.02, record_every=2, signals=["thrust"])
    assert set(full.signals) == {"Theta_r", "thrust"} and set(part.signals) == {"thrust"}
    assert torch.equal(part.signals["thrust"], full.signals["thrust"])
    assert torch.equal(part.followers, full.followers) and torch.equal(part.accel, full.accel)
    with pytest.raises(
        ValueError,
        match=r"signals \['theta'\] are not the controller's; it emits \['Theta_r', 'thrust'\]",
    ):
        sim.rollout(paper_state(sim), ctrl, 0.01, signals=["thrust", "theta"])
    with pytest.raises(TypeError, match=r"signals must be a collection of names, got the str"):
        sim.rollout(paper_state(sim), ctrl, 0.01, signals="thrust")


class LateSignal(HoverPD):
    """Emits one more signal from t = 5 ms on."""

    def __call__(self, t, s):
        u, cdot, sig = super().__call__(t, s)
        return u, cdot, {**sig, "late": u[..., :1]} if float(t.max()) >= 0.005 else sig


def test_a_signal_that_appears_mid_run_is_an_error_listed_or_not():
    sim = paper_sim()
    for signals in (None, ["Theta_r"]):
        with pytest.raises(ValueError, match=r"the signal names changed during the run"):
            sim.rollout(paper_state(sim), LateSignal(sim), 0.02, signals=signals)


class Integrating:
    """A controller with its own state: a per-follower integrator of the height error."""

    n_states = 1

    def __init__(self, sim):
        self.pd = HoverPD(sim)

    def __call__(self, t, s):
        u, _, sig = self.pd(t, s)
        return u, (s.observers[..., 2:3] - s.followers[..., 2:3]), sig


def test_controller_state_is_integrated():
    sim = paper_sim(disturbance=None)
    c = Integrating(sim)
    s0 = sim.initial_state(paper_state(sim).leaders, paper_state(sim).followers, n_c=1)
    traj = sim.rollout(s0, c, 0.5, record_every=50)
    assert traj.ctrl.shape == (11, 1, 4, 1)
    ref = scipy_reference(sim, s0, c, traj.t.numpy())
    torch.testing.assert_close(traj.ctrl[:, :, :, 0], ref[:, :, -4:], rtol=1e-8, atol=1e-10)


def test_float32_runs_and_tracks_float64():
    sim64 = paper_sim()
    s64 = paper_state(sim64)
    A, pin = ring_graph()
    sim32 = TeamSimulator(
        QuadrotorParams.paper(dtype=torch.float32),
        A.float(),
        pin.float(),
        disturbance=PaperDisturbance(torque_scale=1e-5),
    )
    s32 = TeamState(*(v.float() for v in s64))
    a = sim64.rollout(s64, HoverPD(sim64), 0.2, record_every=100)
    b = sim32.rollout(s32, HoverPD(sim32), 0.2, record_every=100)
    assert b.followers.dtype == torch.float32
    # float32's rounding over 0.2 s: measured 1.1e-6 of the largest state.
    assert (b.followers.double() - a.followers).abs().max() <= 1e-5 * a.followers.abs().max()


def test_accepts_a_graph_object():
    from torchcontain.sim.graph import CommunicationGraph

    A, pin = ring_graph()
    graph = CommunicationGraph(A, pin)
    sim = TeamSimulator(QuadrotorParams.paper(), graph)
    torch.testing.assert_close(sim.A, A)
    torch.testing.assert_close(sim.pinning, pin)


# ---------------------------------------------------------------------- non-finite states
class NaNAfter:
    """HoverPD, but world 2, follower 1 gets NaN commands from t >= 0.0105 s."""

    def __init__(self, sim):
        self.pd = HoverPD(sim)

    def __call__(self, t, s):
        u, c, sig = self.pd(t, s)
        mask = torch.zeros_like(u, dtype=torch.bool)
        mask[2, 1] = True
        return torch.where(mask & (t >= 0.0105), torch.full_like(u, float("nan")), u), c, sig


@pytest.mark.parametrize("record_every", [1, 4])
def test_nonfinite_state_error_names_world_vehicle_and_time(record_every):
    sim = paper_sim()
    with pytest.raises(NonFiniteStateError) as info:
        sim.rollout(paper_state(sim, 3), NaNAfter(sim), 0.05, record_every=record_every)
    e = info.value
    assert (e.world, e.kind, e.vehicle) == (2, "follower", 1)
    assert e.time == pytest.approx(0.011, abs=1e-12)
    assert "world 2, follower 1" in str(e) and "t = 0.011 s" in str(e)


@pytest.mark.parametrize("record_every", [1, 4])
def test_a_nonfinite_world_does_not_stop_the_others(record_every):
    sim = paper_sim()
    s0 = paper_state(sim, 3)
    traj = sim.rollout(s0, NaNAfter(sim), 0.05, record_every=record_every, strict=False)
    (e,) = traj.nonfinite
    assert (e.world, e.kind, e.vehicle) == (2, "follower", 1)
    assert e.time == pytest.approx(0.011, abs=1e-12)
    assert torch.isnan(traj.followers[-1, 2]).all()  # the lost world is NaN from then on
    # The other worlds fly exactly as without the lost one.
    alone = sim.rollout(
        TeamState(*(v[:2] for v in s0)), HoverPD(sim), 0.05, record_every=record_every
    )
    torch.testing.assert_close(traj.followers[:, :2], alone.followers, rtol=0, atol=0)
    assert alone.nonfinite == []


def test_nonfinite_initial_state_is_rejected_with_its_location():
    sim = paper_sim()
    s = paper_state(sim, 2)
    s.observers[1, 3, 4] = float("inf")
    with pytest.raises(
        NonFiniteStateError, match=r"world 1, observer 3 \(component v_y\).*initial state"
    ):
        sim.rollout(s, HoverPD(sim), 0.01)


# ---------------------------------------------------------------------- bad input
def test_bad_inputs_raise_clear_errors():
    P = QuadrotorParams.paper()
    A, pin = ring_graph()
    with pytest.raises(ValueError, match=r"pinning must have shape \(n_f, n_l\) with n_f = 4"):
        TeamSimulator(P, A, pin[:3])
    with pytest.raises(ValueError, match=r"A must be \(4, 4\) for 4 followers"):
        TeamSimulator(P, A[:3, :3], pin[:3])
    with pytest.raises(ValueError, match=r"A must be non-negative, got A\[0, 1\] = -1"):
        TeamSimulator(P, -A, pin)
    with pytest.raises(ValueError, match="pinning contains NaN"):
        TeamSimulator(P, A, pin * float("nan"))
    with pytest.raises(ValueError, match=r"^TeamSimulator: dt: expected a finite number > 0 \[s\]"):
        TeamSimulator(P, A, pin, dt=0.0)
    with pytest.raises(ValueError, match="integrator must be one of"):
        TeamSimulator(P, A, pin, integrator="euler")
    with pytest.raises(ValueError, match="observer_gain"):
        TeamSimulator(P, A, pin, observer_gain=float("inf"))
    with pytest.raises(ValueError, match="w2_max must be finite and positive"):
        TeamSimulator(P, A, pin, w2_max=-1.0)
    with pytest.raises(TypeError, match="QuadrotorParams"):
        TeamSimulator({"m": 1}, A, pin)
    sim = TeamSimulator(P, A, pin)
    s = paper_state(sim)
    ctrl = HoverPD(sim)
    with pytest.raises(
        ValueError, match=r"state\.followers must have shape \(W, 4, 12\) with W = 1.*\(1, 4, 11\)"
    ):
        sim.rollout(s._replace(followers=s.followers[..., :11]), ctrl, 0.01)
    with pytest.raises(ValueError, match=r"state\.leaders must have shape \(W, 5, 6\)"):
        sim.step(0.0, s._replace(leaders=s.leaders[:, :4]), ctrl)
    with pytest.raises(TypeError, match=r"state\.observers must be torch\.float64"):
        sim.rollout(s._replace(observers=s.observers.float()), ctrl, 0.01)
    with pytest.raises(ValueError, match="not a whole number of steps"):
        sim.rollout(s, ctrl, 0.0105)
    with pytest.raises(ValueError, match="rollout: record_every: expected an integer >= 1"):
        sim.rollout(s, ctrl, 0.01, record_every=0)
    with pytest.raises(
        ValueError, match=r"controller: u must have shape \(W, n_f, 4\) = \(1, 4, 4\), got \(4, 4\)"
    ):
        sim.rollout(s, lambda t, st: P.hover_command(), 0.01)
    with pytest.raises(ValueError, match=r"ctrl_dot must have shape"):
        sim.rollout(
            s,
            lambda t, st: (P.hover_command().expand(1, 4, 4), torch.zeros(1, 4, 2, dtype=D64), {}),
            0.01,
        )
    with pytest.raises(
        ValueError, match=r"controller: u is not finite at t = 0 s for world 0, follower 2"
    ):
        bad = P.hover_command().clone()
        bad[2, 1] = float("nan")
        sim.rollout(s, lambda t, st: bad.expand(1, 4, 4), 0.01)
    with pytest.raises(ValueError, match=r"flat_x must have shape \(W, 102\)"):
        sim.rhs(0.0, s.pack()[:, :-1], ctrl)
    with pytest.raises(
        ValueError, match="parameters/graph are given for 2 worlds, the state has 1"
    ):
        P2 = QuadrotorParams(
            m=torch.ones(2, 4, dtype=D64), J=P.J, k_omega=P.k_omega, l_t=P.l_t, k_tau=P.k_tau
        )
        TeamSimulator(P2, A, pin).rollout(s, ctrl, 0.01)
    with pytest.raises(TypeError, match="TeamState"):
        sim.step(0.0, s.followers, ctrl)


# ---------------------------------------------------------------------- compiled path
@pytest.mark.slow
def test_compiled_rollout_equals_eager():
    """torch.compile (C++ wrapper; the unrecorded steps inside one while_loop) gives the
    eager trajectory and diagnostics."""
    eager = paper_sim()
    comp = paper_sim(compile=True)
    s0 = random_team_states(eager, 2, seed=5)
    a = eager.rollout(s0, HoverPD(eager), 0.03, record_every=10)
    b = comp.rollout(s0, HoverPD(comp), 0.03, record_every=10)
    for name in ("followers", "observers", "leaders", "u_applied", "accel", "xi_dot"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x - y).abs().max() <= 1e-12 * x.abs().max(), name
    assert torch.equal(a.saturated, b.saturated)
    torch.testing.assert_close(a.signals["Theta_r"], b.signals["Theta_r"], rtol=1e-12, atol=1e-14)


# ---------------------------------------------------------------------- ROS2-W's exogenous part
def test_ros2w_integrates_leaders_and_observers_to_rk4_accuracy():
    """ROS2-W advances the leaders and observers (no follower feeds back into them) by RK4:
    against Radau (rtol 1e-10) they carry RK4's fourth-order error only, while the followers
    carry the Rosenbrock method's second-order error."""
    sim = paper_sim(integrator="ros2w", dt=5e-3)
    ctrl = HoverPD(sim)
    s0 = paper_state(sim, 1)
    traj = sim.rollout(s0, ctrl, 0.3, record_every=10)
    err = block_relative_error(traj, scipy_reference(sim, s0, ctrl, traj.t.numpy(), "Radau"))
    # Measured (relative to each part's scale): leaders 1.1e-12, observers 2.0e-6, followers 3.3e-3.
    assert err["leaders"] < 1e-11 and err["observers"] < 2e-5
    assert err["followers"] < 3e-2


def test_radau5_integrates_the_paper_team_to_high_order():
    """Radau IIA (order 5, stiffly accurate) at the same 5 ms: followers ~1e5 closer to
    Radau than ROS2-W's above; the leaders and observers go by RK4 to the three nodes.
    Measured: leaders 2.2e-14, observers 6.4e-8, followers 4.3e-8."""
    sim = paper_sim(integrator="radau5", dt=5e-3)
    ctrl = HoverPD(sim)
    s0 = paper_state(sim, 1)
    traj = sim.rollout(s0, ctrl, 0.3, record_every=10)
    err = block_relative_error(traj, scipy_reference(sim, s0, ctrl, traj.t.numpy(), "Radau"))
    assert err["leaders"] < 2e-13 and err["observers"] < 6e-7 and err["followers"] < 4e-7


def test_follower_only_evaluation_leaves_exogenous_rates_zero_and_the_rest_unchanged():
    """Radau's stages and Jacobian blocks read only the followers' own rates, so they skip the
    leaders' and observers' (``exogenous=False``); every other entry is the full evaluation's."""
    sim = paper_sim(integrator="radau5", dt=5e-3)
    ctrl = HoverPD(sim)
    x = random_team_states(sim, 3, seed=4).pack()
    t = torch.tensor(0.3, dtype=D64)
    full = sim._derivative(t, x, ctrl, 0)[0]
    part = sim._derivative(t, x, ctrl, 0, exogenous=False)[0]
    o2 = 6 * (sim.n_l + sim.n_f)
    assert full[:, :o2].abs().max() > 1.0 and (part[:, :o2] == 0).all()
    assert torch.equal(part[:, o2:], full[:, o2:])


def test_observer_reference_of_shared_leaders_and_observers_is_computed_once():
    """Inside ``shared_exogenous(repeats=k)`` (a Jacobian's finite-difference copies) the
    observer reference is computed on the first of k equal blocks and repeated; with a memo
    (the Newton iterations of one step) it is reused for equal leaders and observers, and for a
    batch that is the first rows of the one kept. The same
    numbers as the whole batch's either way, per-world graphs included. A declaration the
    batch does not meet (blocks that differ, changed observers) is checked and computed in
    full, so it costs time, never a result."""
    from torchcontain.control.reference import ObserverReference
    from torchcontain.sim.state import exogenous_sharing, shared_exogenous

    W, k = 3, 3  # k = W: a strided read (rows 0, k, 2k) would see world 0 three times
    g = torch.Generator().manual_seed(5)
    A = torch.rand(W, 4, 4, generator=g, dtype=D64) * (1 - torch.eye(4, dtype=D64))
    _, pin = ring_graph()
    sim = TeamSimulator(QuadrotorParams.paper(), A, pin.expand(W, 4, 5).clone())
    s = random_team_states(sim, W, seed=6)
    rep = TeamState(*(v.repeat(k, 1, 1) for v in s))
    ref = ObserverReference(sim)
    whole = ref(rep)
    assert not torch.equal(whole[2][:W], whole[2][:1].expand(W, 4, 3))  # the worlds differ
    calls = []
    rates = ref._rates
    ref._rates = lambda xi, zeta: calls.append(xi.shape[0]) or rates(xi, zeta)
    with shared_exogenous(repeats=k):
        assert exogenous_sharing(k * W) == (k, None) and exogenous_sharing(k * W + 1) == (1, None)
        copied = ref(rep)
        wrong = rep._replace(
            observers=rep.observers + torch.arange(k * W, dtype=D64)[:, None, None]
        )
        assert torch.equal(ref(wrong)[2], ObserverReference(sim)(wrong)[2])
    assert calls == [W, k * W] and exogenous_sharing(k * W) == (1, None)
    for a, b in zip(copied, whole, strict=True):
        assert torch.equal(a, b)
    calls.clear()
    with shared_exogenous(memo={}):
        first = ref(s)
        assert ref(s._replace(followers=s.followers + 1.0)) is first  # followers: not read
        moved = s._replace(observers=s.observers + 1e-9)
        assert torch.equal(ref(moved)[1], ObserverReference(sim)(moved)[1])
    assert calls == [W, W]
    for a, b in zip(first, ref(s), strict=True):
        assert torch.equal(a, b)
    # A batch that is the first rows of the one kept (a Radau step's first Newton call stacks
    # the step's start after its three stages, the later calls not) is served from those rows;
    # rows from elsewhere are computed.
    calls.clear()
    rows = lambda v, a, b: TeamState(*(x[a:b] for x in v))  # noqa: E731
    stacked = rep._replace(observers=rep.observers + torch.arange(k * W, dtype=D64)[:, None, None])
    with shared_exogenous(memo={}):
        ref(stacked)
        head = ref(rows(stacked, 0, 2 * W))
        tail = ref(rows(stacked, W, k * W))
    assert calls == [k * W, 2 * W]
    fresh = ObserverReference(sim)
    for got, want in (
        (head, fresh(rows(stacked, 0, 2 * W))),
        (tail, fresh(rows(stacked, W, k * W))),
    ):
        for a, b in zip(got, want, strict=True):
            assert torch.equal(a, b)
    with pytest.raises(ValueError, match="shared_exogenous: repeats: expected an integer >= 1"):
        with shared_exogenous(repeats=0):
            pass


def test_shared_exogenous_traces_into_one_graph():
    """``torch.compile`` (fullgraph) traces a cascade evaluation with the observer reference
    inside a sharing block: the hint is a no-op while tracing (a context variable would break
    the graph and, in a compiled Radau step, bring back its eager-only halving check)."""
    from torchcontain.control import CascadeController, LinearPolicy, ObserverReference
    from torchcontain.sim.state import shared_exogenous

    sim = paper_sim(integrator="radau5", dt=5e-3)
    ctl = CascadeController(
        LinearPolicy(torch.full((3, 6), -0.5, dtype=D64)),
        LinearPolicy(torch.full((3, 6), -0.1, dtype=D64)),
        ObserverReference(sim),
        sim.params.b_p,
    )
    x = random_team_states(sim, 2, seed=7).pack()
    t = torch.tensor(0.1, dtype=D64)

    def f(x):
        with shared_exogenous(repeats=2, memo={}):
            return sim._derivative(t, x.repeat(2, 1), ctl, 0, exogenous=False)[0]

    compiled = torch.compile(f, backend="eager", fullgraph=True)
    torch.testing.assert_close(compiled(x), f(x), rtol=0, atol=0)


def test_world_subset_tiles_are_cached_per_block_and_never_shared():
    """A world subset's per-world values (vehicles, graphs) are tiled once per block and batch
    size, and a block (nested or not) never sees another block's."""
    from torchcontain.sim.state import world_subset

    W = 4
    base = QuadrotorParams.paper()
    m = torch.tensor([[1.0 + 0.1 * w] * 4 for w in range(W)], dtype=D64)
    P = QuadrotorParams(m=m, J=base.J, k_omega=base.k_omega, l_t=base.l_t, k_tau=base.k_tau)
    A, pin = ring_graph()
    sim = TeamSimulator(P, A, pin)
    inv_m = lambda got, worlds: torch.equal(got[0].inv_m[:, 0], 1.0 / m[worlds, 0])  # noqa: E731
    with world_subset(torch.tensor([1, 3]), W):
        first = sim._per_world(2)
        assert sim._per_world(2) is first  # cached
        assert inv_m(first, [1, 3]) and inv_m(sim._tiled_per_world(2), [1, 3])
        with world_subset(torch.tensor([1]), 2):  # world 3 alone, a Jacobian's 13 copies
            assert inv_m(sim._per_world(13), [3])
        assert sim._per_world(2) is first  # the outer block again, after the inner one
    with world_subset(torch.tensor([0, 2]), W):  # another block: its own worlds
        assert inv_m(sim._per_world(2), [0, 2])


def test_initial_state_refuses_a_world_count_below_one():
    # n_worlds=0 once read as "not given" (one world) and -1 as expand's "keep that size".
    sim = paper_sim()
    leaders, followers = torch.zeros(sim.n_l, 6), torch.zeros(sim.n_f, 12)
    for bad in (0, -1, 2.0, True):
        with pytest.raises(
            ValueError, match=f"initial_state: n_worlds: expected an integer >= 1, got {bad!r}"
        ):
            sim.initial_state(leaders, followers, n_worlds=bad)
    assert sim.initial_state(leaders, followers, n_worlds=3).followers.shape == (3, sim.n_f, 12)


def test_a_callers_time_is_one_finite_number():
    """A batch of times went nine frames deep before a broadcast error; a NaN time flew a NaN
    state without a word; a negative controller-state width failed inside torch.zeros."""
    sim = paper_sim()
    s0 = sim.initial_state(torch.zeros(sim.n_l, 6), torch.zeros(sim.n_f, 12))
    ctrl = HoverPD(sim)
    for call, name in [
        (lambda t: sim.step(t, s0, ctrl), "TeamSimulator.step: t"),
        (lambda t: sim.advance(t, s0, ctrl, 1), "TeamSimulator.advance: t"),
        (lambda t: sim.rollout(s0, ctrl, 2 * sim.dt, t0=t), "rollout: t0"),
    ]:
        with pytest.raises(ValueError, match=rf"^{name}: expected one time \[s\], got a tensor"):
            call(torch.tensor([0.0, 1.0, 2.0]))
        for bad in (float("nan"), float("inf"), "0"):
            with pytest.raises(ValueError, match=rf"^{name}: expected a finite time \[s\]"):
                call(bad)
    # One-element tensors and numbers, numpy's too, are times.
    assert torch.equal(
        sim.step(np.float32(0.0), s0, ctrl).followers, sim.step(0, s0, ctrl).followers
    )
    assert torch.equal(
        sim.step(torch.tensor([0.0]), s0, ctrl).followers, sim.step(0, s0, ctrl).followers
    )
    # float() once flew duration=True as 1 s and the string "0.01" as 10 ms.
    for bad in (True, "0.01", -sim.dt, float("nan")):
        with pytest.raises(ValueError, match=r"^rollout: duration must be a finite non-negative"):
            sim.rollout(s0, ctrl, bad)
    assert sim.rollout(s0, ctrl, np.float32(0.125), record_every=25).t.shape == (6,)
    # The message once showed the state with a world axis the caller never passed.
    with pytest.raises(ValueError, match=r"^initial_state: followers must have .* got \(3, 12\)$"):
        sim.initial_state(torch.zeros(sim.n_l, 6), torch.zeros(3, 12))
    with pytest.raises(ValueError, match=r"^initial_state: n_c: expected an integer >= 0, got -1"):
        sim.initial_state(torch.zeros(sim.n_l, 6), torch.zeros(sim.n_f, 12), n_c=-1)
