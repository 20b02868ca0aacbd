"""Wind, sensors and packet loss of the plant (plant.*; D35-D37)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal
import torch

from torchcontain.experiments import builders
from torchcontain.experiments.randomize import draw_worlds
from torchcontain.experiments.scenarios import scenario_from_config
from torchcontain.sim.disturbances import PaperDisturbance, SumDisturbance
from torchcontain.sim.links import LinkLoss
from torchcontain.sim.noise import BlockStream, bind_worlds
from torchcontain.sim.observer import observer_error
from torchcontain.sim.sensors import Sensors
from torchcontain.sim.wind import WindDisturbance, dryden_filters, dryden_scales
from torchcontain.workflow.config import ConfigError, ExperimentConfig, load_config
from torchcontain.workflow.experiment import RangesConfig

F64 = dict(dtype=torch.float64, device="cpu")


def _setup(*overrides):
    cfg = load_config(ExperimentConfig, None, list(overrides))
    return cfg, scenario_from_config(cfg.scenario, plant=cfg.plant)


class _Hover:
    """Every follower commands its hover collective; no torque, no controller state."""

    n_states = 0

    def __init__(self, u_z):
        self.u_z = u_z

    def __call__(self, t, state):
        u = torch.zeros(*state.followers.shape[:-1], 4, dtype=state.followers.dtype)
        u[..., 0] = self.u_z
        return u, None, {}


# ----------------------------------------------------------------------------------- wind
def test_dryden_turbulence_has_the_variance_and_spectrum_of_its_forming_filters():
    V, h = 8.0, 5.0
    wind = WindDisturbance("dryden", V, altitude=h, seed=0)
    x = wind.samples(2**19, 1, 1)[0, :, 0].numpy()  # 2.9 h of turbulence at 20 ms
    sigma, _ = dryden_scales(V, h)
    # Variance: measured within 1.8 % of sigma^2 (long-correlated u: L_u / V = 4.6 s).
    np.testing.assert_allclose(x.std(0), sigma, rtol=0.05)
    fs = 1 / wind.sample_period
    for c, (num, den) in enumerate(dryden_filters(V, h)):
        f, S = scipy.signal.welch(x[:, c], fs=fs, nperseg=2**13)
        # One-sided PSD per Hz of a process whose one-sided PSD per rad/s is |H(j w)|^2.
        H = np.polyval(num, 2j * np.pi * f) / np.polyval(den, 2j * np.pi * f)
        S_true = 2 * np.pi * np.abs(H) ** 2
        for lo, hi in ((0.05, 0.2), (0.2, 0.8), (0.8, 2.5)):  # below fs / 20: hold error < 1 %
            band = (f >= lo) & (f < hi)
            ratio = S[band].mean() / S_true[band].mean()
            assert abs(ratio - 1) < 0.1, (c, lo, hi, ratio)  # measured within 5.5 % (3 seeds)


def test_steady_wind_and_gust_push_with_the_drag_force_along_the_wind():
    t = lambda s: torch.tensor(s, **F64)  # noqa: E731
    steady = WindDisturbance("steady", 4.0, direction=math.pi / 2, drag=0.25)
    d_p, d_t = steady(t(3.0), 2, 3, **F64)
    torch.testing.assert_close(d_p, torch.tensor([0.0, 1.0, 0.0], **F64).expand(2, 3, 3))
    assert torch.equal(d_t, torch.zeros(2, 3, 3, **F64))
    gust = WindDisturbance("gust", 6.0, drag=0.5, gust_start=1.0, gust_duration=2.0)
    peak = gust(t(2.0), 1, 1, **F64)[0]  # mid-pulse: the full speed, 0.5 x 6 N along +x
    torch.testing.assert_close(peak, torch.tensor([[[3.0, 0.0, 0.0]]], **F64))
    quarter = gust(t(1.5), 1, 1, **F64)[0][0, 0, 0]  # (1 - cos(pi / 2)) / 2 = 1/2 of the peak
    assert abs(float(quarter) - 1.5) < 1e-12
    for s in (0.5, 3.5):
        assert torch.equal(gust(t(s), 1, 1, **F64)[0], torch.zeros(1, 1, 3, **F64))


def test_wind_adds_to_the_paper_disturbance_and_follows_the_world_index():
    cfg, sc = _setup("plant.wind=dryden", "plant.wind_speed=6", "plant.seed=4")
    assert isinstance(sc.disturbance, SumDisturbance)
    paper, wind = sc.disturbance.terms
    assert isinstance(paper, PaperDisturbance) and isinstance(wind, WindDisturbance)
    tt = torch.tensor(1.234, **F64)
    total = sc.disturbance(tt, 1, 4, **F64)[0]
    torch.testing.assert_close(total, paper(tt, 1, 4, **F64)[0] + wind(tt, 1, 4, **F64)[0])
    # World 5 of a randomised batch sees the turbulence world 5 sees alone.
    ranges = RangesConfig()
    batch = draw_worlds(sc, ranges, 8, seed=1).disturbance.terms[1]
    alone = draw_worlds(sc, ranges, 1, seed=1, start=5).disturbance.terms[1]
    assert torch.equal(batch(tt, 8, 4, **F64)[0][5], alone(tt, 1, 4, **F64)[0][0])
    assert not torch.equal(batch(tt, 8, 4, **F64)[0][4], alone(tt, 1, 4, **F64)[0][0])


def test_a_world_stream_is_the_same_alone_or_in_a_batch_of_1000():
    worlds = list(range(1000))
    batch = BlockStream(3, worlds, "links", (2, 2), block=8, kind="uniform")
    alone = BlockStream(3, [617], "links", (2, 2), block=8, kind="uniform")
    for n in (0, 13, 30):  # across blocks
        assert torch.equal(batch.sample(n)[617], alone.sample(n)[0])
    assert torch.equal(alone.sample(5)[0], alone.sample(5)[0])  # a replay restarts exactly


# ------------------------------------------------------------------------------ packet loss
def _observer_flight(links, steps=60):
    _, sc = _setup("scenario.disturbance=zero")
    sim = builders.make_simulator(sc, 1e-3, "rk4", links=links)
    ctrl = _Hover(builders.hover_w2(sc)[0] * 4)
    traj = sim.rollout(builders.initial_state(sim, sc, ctrl), ctrl, steps * 1e-3)
    return sim, traj


def test_packet_loss_zero_flies_the_loss_free_observer_exactly():
    _, free = _observer_flight(None)
    _, lossless = _observer_flight(LinkLoss(0.0, period=2e-3, seed=9))
    assert torch.equal(free.observers, lossless.observers)
    assert torch.equal(free.followers, lossless.followers)


def test_a_link_that_is_down_delivers_the_value_held_at_the_start_of_the_outage():
    # p = 1: every link is down from the first period on, so each follower hears the
    # neighbours' and leaders' states of t = 0 for the whole flight.
    sim, traj = _observer_flight(LinkLoss(1.0, period=2e-3), steps=20)
    A, P = sim.A, sim.pinning
    held0 = A @ traj.observers[0, 0] + P @ traj.leaders[0, 0]  # sum_j a_ij x_j(0)
    degree, held = sim.link_terms(1)
    torch.testing.assert_close(held[0], held0, rtol=1e-15, atol=1e-12)
    torch.testing.assert_close(degree[0, :, 0], A.sum(-1) + P.sum(-1))
    assert torch.equal(sim.graph_for(1)[0], torch.zeros(1, 4, 4, **F64))


def test_exogenous_rates_under_packet_loss_are_eq7_with_the_held_values():
    # Half the links down at t = 0.01 s: the leaders' and observers' rates f_l(z) + L z + c
    # are f_l and eq. (7) over the links that are up, with the full in-degree and the values
    # held from the lost packets.
    sim, traj = _observer_flight(LinkLoss(0.5, period=2e-3, seed=4), steps=10)
    lead, obs = traj.leaders[-1], traj.observers[-1]
    sim._begin_step(0.01, torch.cat((lead, obs), 1).reshape(1, -1))
    (A, P), (degree, held) = sim.graph_for(1), sim.link_terms(1)
    assert (
        0
        < A.count_nonzero() + P.count_nonzero()
        < sim.A.count_nonzero() + sim.pinning.count_nonzero()
    )
    z = torch.cat((lead, obs), 1)
    rates = sim.exogenous_rates(z)
    assert torch.equal(rates[:, : sim.n_l], sim.leader_dynamics(lead))
    z[:, sim.n_l, 0] = math.inf  # an observer that overflows leaves the leaders' rates finite
    assert torch.equal(sim.exogenous_rates(z)[:, : sim.n_l], rates[:, : sim.n_l])
    eps = observer_error(obs, lead, A, P, degree) + held
    torch.testing.assert_close(
        rates[:, sim.n_l :],
        sim.leader_dynamics(obs) + sim.observer_gain * eps,
        rtol=1e-14,
        atol=1e-12,
    )


def test_links_go_down_with_the_given_probability_per_period():
    loss = LinkLoss(0.1, period=0.01, seed=2)
    A, P = torch.ones(4, 4, **F64), torch.ones(4, 5, **F64)
    xi, zeta = torch.zeros(3, 4, 6, **F64), torch.zeros(3, 5, 6, **F64)
    up = []
    for k in range(0, 4000, 2):  # 2000 periods of 2 steps of 5 ms
        A_up, P_up, _, _ = loss.begin_step(k, 5e-3, A, P, xi, zeta)
        if k % 4 == 0:
            up.append(torch.cat([A_up, P_up], -1))
    frac = 1 - torch.stack(up).mean().item()
    n = 1000 * 3 * 4 * 9  # link-periods sampled
    assert abs(frac - 0.1) < 4 * math.sqrt(0.1 * 0.9 / n), frac  # 4 sigma = 0.0039


# ---------------------------------------------------------------------------------- sensors
def test_sensors_add_held_noise_to_position_and_attitude_only():
    s = Sensors(position_std=0.05, attitude_std=0.01, seed=1)
    x = torch.zeros(2, 3, 12, **F64)
    got = []
    for k in range(2000):
        s.begin_step(k, x, 1e-3)
        m = s.measure(x)
        assert torch.equal(s.measure(x + 1.0)[..., 3:6], (x + 1.0)[..., 3:6])  # rates: live
        assert torch.equal(s.measure(x.repeat(3, 1, 1)), m.repeat(3, 1, 1))  # copies: same
        got.append(m)
    g = torch.stack(got)
    std = g.std(dim=(0, 1, 2))
    torch.testing.assert_close(std[0:3], torch.full((3,), 0.05, **F64), rtol=0.05, atol=0)
    torch.testing.assert_close(std[6:9], torch.full((3,), 0.01, **F64), rtol=0.05, atol=0)
    assert float(g[..., 3:6].abs().max()) == 0.0 and float(g[..., 9:].abs().max()) == 0.0


def test_a_delay_of_d_steps_measures_the_state_of_d_steps_before():
    s = Sensors(delay=0.003)
    for k in range(10):
        x = torch.full((1, 2, 12), float(k), **F64)
        s.begin_step(k, x, 1e-3)
        assert torch.equal(s.measure(x), torch.full_like(x, float(max(k - 3, 0))))
    with pytest.raises(ValueError, match="delay: 0.003 s is not a whole number of steps"):
        s.delay_steps(2e-3)


def test_fly_gives_both_cascades_the_same_realisation_with_plant_worlds():
    _, sc = _setup("plant.position_noise_std=0.01", "plant.packet_loss=0.2")
    sims = [builders.make_simulator(sc, 5e-3, "radau5") for _ in range(2)]
    x = torch.zeros(2, 4, 12, **F64)
    a, b = (bind_worlds(s.sensors, w) for s, w in zip(sims, ([0, 0], None), strict=True))
    a.begin_step(3, x, 5e-3)
    b.begin_step(3, x, 5e-3)
    same, different = a.measure(x), b.measure(x)
    assert torch.equal(same[0], same[1]) and not torch.equal(different[0], different[1])


# ------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "override, match",
    [
        ("plant.packet_loss=1.5", r"plant\.packet_loss"),
        ("plant.packet_loss=-0.1", r"plant\.packet_loss"),
        ("plant.delay=0.0123", r"plant\.delay: expected an integer multiple"),
        ("plant.position_noise_std=-1", r"plant\.position_noise_std"),
        ("plant.wind_altitude=400", r"plant\.wind_altitude"),
        ("plant.wind=hurricane", r"plant\.wind"),
    ],
)
def test_bad_plant_settings_name_the_field(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config(ExperimentConfig, None, [override])


def test_dryden_without_mean_wind_and_an_odd_packet_period_are_refused():
    with pytest.raises(ConfigError, match=r"plant\.wind_speed: Dryden"):
        load_config(ExperimentConfig, None, ["plant.wind=dryden", "plant.wind_speed=0"])
    with pytest.raises(ConfigError, match=r"plant\.packet_period"):
        load_config(ExperimentConfig, None, ["plant.packet_loss=0.1", "plant.packet_period=0.003"])
    with pytest.raises(ValueError, match=r"^packet_loss: expected a finite number >= 0 and <= 1"):
        LinkLoss(2.0)


def test_the_wind_and_its_filters_name_a_bad_number():
    # Before: "5" failed inside math.isfinite unnamed, True flew as 1 m/s, a seed of 1.7 as 1,
    # a negative sample period was kept, and dryden_filters(0, 10) returned inf/NaN filters.
    for kw, err, match in [
        (
            dict(speed="5"),
            TypeError,
            r"^wind_speed: expected a finite number >= 0 \[m/s\], got str",
        ),
        (dict(speed=True), TypeError, r"^wind_speed: expected a finite number >= 0 .* got bool"),
        (dict(speed=-1.0), ValueError, r"^wind_speed: expected a finite number >= 0 .* got -1"),
        (dict(altitude="10"), TypeError, r"^wind_altitude: expected a finite number > 0 \[m\]"),
        (dict(gust_duration=0.0), ValueError, r"^gust_duration: expected a finite number > 0"),
        (dict(seed=1.7), ValueError, r"^wind seed: expected an integer in \[0, 2\*\*64 - 1\]"),
        (dict(sample_period=-1), ValueError, r"^wind sample_period: expected a finite sample"),
        (dict(direction="north"), TypeError, r"^wind_direction: expected a finite number"),
    ]:
        with pytest.raises(err, match=match):
            WindDisturbance("steady", **{"speed": 5.0, **kw})
    with pytest.raises(ValueError, match=r"^wind_speed: expected a finite number > 0 \[m/s\]"):
        dryden_filters(0.0, 10.0)
    with pytest.raises(TypeError, match=r"^wind_speed: expected a finite number > 0 \[m/s\]"):
        dryden_scales("5", 10.0)
    assert WindDisturbance("steady", np.float32(4.0), seed=np.int64(3)).speed == 4.0


# ---------------------------------------------------------------------------- accelerometer
def test_the_accelerometer_reads_the_plants_translational_acceleration():
    """The exact attitude reference's accelerometer (``p_ddot``: the response to the commanded
    collective, the disturbance included) is the translational acceleration the plant's rates
    give, wherever the rotors deliver that collective: two Monte Carlo worlds (their own mass,
    disturbance amplitude and phase) under the released cascade for 0.1 s, in which no rotor
    saturates. Bit for bit: both read one evaluation of the attitude's sines and cosines and
    the same formulas, and an unsaturated collective passes the rotor limits unchanged."""
    from pathlib import Path

    from torchcontain.experiments import load_trained
    from torchcontain.experiments.montecarlo import MONTE_CARLO_RANGES
    from torchcontain.workflow.config import apply_overrides

    ckpt = Path(__file__).resolve().parents[1] / "checkpoints" / "paper.pt"
    cfg, pol, b_hat, _ = load_trained(ckpt)
    cfg = apply_overrides(cfg, [], path=MONTE_CARLO_RANGES)
    nominal = scenario_from_config(cfg.scenario, plant=cfg.plant)
    worlds = draw_worlds(nominal, cfg.scenario.ranges, 2, seed=0)
    sim = builders.make_simulator(worlds, cfg.sim.dt, cfg.sim.integrator)
    cascade = builders.make_cascade(sim, pol["position"], pol["attitude"], cfg.control, b_hat)
    assert cascade.uses_accelerometer
    ctrl = builders.plant_controller(worlds, cascade)
    with torch.no_grad():
        traj = sim.rollout(builders.initial_state(sim, worlds, ctrl, n_worlds=2), ctrl, 0.1)
    read, plant = traj.signals["p_ddot"], traj.accel[..., :3]
    assert not bool(traj.saturated.any())
    assert plant.abs().max() > 1.0 and not bool((plant[..., 0] == 0).all())
    assert torch.equal(read, plant)


def test_accelerometer_noise_is_its_own_held_stream_added_to_the_reading():
    """``plant.accelerometer_noise_std``: the reading (``p_ddot``) is the noise-free one plus
    the sensors' accelerometer draw of that step, exactly (the flight is the same up to the
    first controller call that reads it, here the only one: one 5 ms RK4 step, whose four
    stages share the step's held draw); the position and attitude noise are drawn from their
    own stream, unchanged by it."""
    from pathlib import Path

    from torchcontain.experiments import load_trained

    ckpt = Path(__file__).resolve().parents[1] / "checkpoints" / "paper.pt"
    cfg, pol, b_hat, _ = load_trained(ckpt)
    reads, measured = {}, {}
    for std in (0.0, 0.3):
        _, sc = _setup("plant.attitude_noise_std=1e-3", f"plant.accelerometer_noise_std={std}")
        sim = builders.make_simulator(sc, 5e-3, "rk4")
        cascade = builders.make_cascade(sim, pol["position"], pol["attitude"], cfg.control, b_hat)
        ctrl = builders.plant_controller(sc, cascade)
        with torch.no_grad():
            traj = sim.rollout(builders.initial_state(sim, sc, ctrl), ctrl, 5e-3)
        reads[std], measured[std] = traj.signals["p_ddot"][0], traj.signals["measured"][0]
    draw = BlockStream(0, [0], "accelerometer", (4, 3)).sample(0)[0]
    assert torch.equal(measured[0.3], measured[0.0])
    torch.testing.assert_close(
        reads[0.3][0] - reads[0.0][0], 0.3 * draw, rtol=0, atol=1e-15
    )  # one addition: 1.1e-16 measured
    assert float(draw.std()) > 0.3  # a draw, not zeros (12 standard normals)
    with pytest.raises(ConfigError, match=r"plant\.accelerometer_noise_std"):
        load_config(ExperimentConfig, None, ["plant.accelerometer_noise_std=-1"])
