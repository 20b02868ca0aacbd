"""The Gymnasium environment: the checker, batching, resets, termination, the action's ramp."""

import math
import warnings
import weakref
from pathlib import Path

import numpy as np
import pytest
import torch

gymnasium = pytest.importorskip("gymnasium")

from torchcontain.envs import ENV_ID, ContainmentEnv, ContainmentVectorEnv  # noqa: E402
from torchcontain.experiments.gains import model_based_gains  # noqa: E402
from torchcontain.sim.links import LinkLoss  # noqa: E402
from torchcontain.sim.sensors import Sensors  # noqa: E402

PAPER = str(Path(__file__).resolve().parents[1] / "checkpoints" / "paper.pt")
#: The paper's channels (no integral action): its position gain acts on delta_p alone.
PAPER_FAITHFUL = str(Path(__file__).resolve().parents[1] / "checkpoints" / "paper_faithful.pt")


_GAINS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _feedback(env, obs):
    """The model-based position gain as the agent: ``nu = K delta_p`` in action units (the
    paper's channel: ``env`` flies checkpoints/paper_faithful.pt). The gain is solved once per
    env: the game ARE every step was a quarter of the test's time."""
    K = _GAINS.get(env)
    if K is None:
        K = _GAINS[env] = model_based_gains(env.scenario, env.cfg.learner)["position"].numpy()
    nu = np.einsum("fij,wfj->wfi", K, np.asarray(obs, dtype=np.float64)[..., :6])
    return np.clip(nu * env._b_hat.numpy() / env.accel_scale, -1.0, 1.0)


def test_passes_gymnasium_env_checker():
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make(ENV_ID, episode_s=0.1)
    assert isinstance(env.unwrapped, ContainmentEnv)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # The observation is physical (positions, rates): unbounded on purpose.
        warnings.filterwarnings("ignore", message=".*Box observation space (minimum|maximum)")
        check_env(env.unwrapped)


def test_make_vec_gives_the_batched_env_with_its_documented_spaces():
    env = gymnasium.make_vec(ENV_ID, num_envs=3, episode_s=0.1)
    assert isinstance(env, ContainmentVectorEnv)
    n_f, n_l = 4, 5  # the paper's team
    assert env.single_observation_space.shape == (n_f, 18 + 6 * n_f + 6 * n_l)
    assert env.action_space.shape == (3, n_f, 3)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert r.shape == term.shape == trunc.shape == (3,) and np.isfinite(r).all()
    np.testing.assert_allclose(info["episode_time"], 0.02)
    # Follower 0 of the paper hears follower 3 only and is pinned to leader 0 (Fig. 1):
    # the other slots of its row are zeros; its observer state is its own slot 12:18.
    row = obs[0, 0]
    heard, pinned = row[18 : 18 + 24].reshape(4, 6), row[42:].reshape(5, 6)
    A, P = env.sim.A.numpy(), env.sim.pinning.numpy()
    assert (np.abs(heard[A[0] == 0]).sum() == 0) and (np.abs(heard[A[0] > 0]).sum() > 0)
    assert (np.abs(pinned[P[0] == 0]).sum() == 0) and (np.abs(pinned[P[0] > 0]).sum() > 0)
    np.testing.assert_array_equal(heard[A[0] > 0], obs[0, A[0] > 0, 12:18])


def test_a_world_flies_alike_alone_and_in_a_batch():
    kw = dict(randomize=True, config=None, start_jitter_m=0.0, episode_s=1.0)
    batch = ContainmentVectorEnv(3, overrides=["scenario.ranges.mass_scale=[0.8,1.2]"], **kw)
    alone = ContainmentVectorEnv(1, overrides=["scenario.ranges.mass_scale=[0.8,1.2]"], **kw)
    ob, _ = batch.reset(seed=0)
    oa, _ = alone.reset(seed=0)
    gen = np.random.default_rng(1)
    for _ in range(5):
        a = gen.uniform(-1, 1, size=(3, 4, 3)).astype(np.float32)
        ob, rb, *_ = batch.step(a)
        oa, ra, *_ = alone.step(a[:1])
    # Worlds never mix (own Jacobian blocks, own Newton verdicts); only the batched linear
    # algebra's rounding differs, and the stiff attitude loop amplifies it: measured 8.1e-9
    # relative in the reward.
    np.testing.assert_allclose(oa[0], ob[0], rtol=1e-5, atol=1e-6)  # float32 observations
    np.testing.assert_allclose(ra[0], rb[0], rtol=5e-8)


def test_seeded_resets_repeat_and_seeds_differ():
    env = ContainmentVectorEnv(2, episode_s=0.1)
    o1, _ = env.reset(seed=7)
    o2, _ = env.reset(seed=7)
    o3, _ = env.reset(seed=8)
    np.testing.assert_array_equal(o1, o2)
    assert not np.array_equal(o1, o3)  # the start offsets
    # The offsets are within start_jitter_m of the scenario's starts.
    d = env._state.followers[..., :3] - env._base.followers[..., :3]
    assert 0 < float(d.abs().max()) <= env.start_jitter_m


def test_next_step_autoreset_restarts_the_whole_world():
    # On a plant with packet loss (held values outside the state); the restarted world's
    # observation equals the first one. The paper's attitude loop tracking the exact reference
    # survives neither lost packets (they make the reference jump: measured, it diverges in
    # the third control period) nor a sensor delay (D36); the env's default prefilter
    # reference survives the packets. The delay line's restart is tested below.
    env = ContainmentVectorEnv(
        2,
        overrides=["plant.packet_loss=0.3"],
        start_jitter_m=0.0,
        episode_s=0.06,
    )
    first, _ = env.reset(seed=0)
    a = np.full((2, 4, 3), 0.5, np.float32)
    flags = []
    for _ in range(3):
        obs, r, term, trunc, info = env.step(a)
        flags.append(bool(trunc.all()))
    assert flags == [False, False, True] and not term.any()
    obs, r, term, trunc, info = env.step(a)
    np.testing.assert_array_equal(r, 0.0)
    assert not term.any() and not trunc.any()
    np.testing.assert_array_equal(info["episode_time"], 0.0)
    np.testing.assert_allclose(obs, first, rtol=0, atol=1e-6)
    obs, *_ = env.step(a)
    np.testing.assert_allclose(env._t - env._start.view(-1).numpy(), 0.02)


def test_restart_hooks_of_the_plant_memories():
    s = Sensors(delay=0.02)
    x = torch.zeros(2, 1, 12)
    for k in range(4):
        s.begin_step(k, x + k, dt=0.01)
    s.restart_worlds(torch.tensor([True, False]), x - 1)
    s.begin_step(4, x - 1, dt=0.01)
    m = s.measure(x)
    assert float(m[0].max()) == -1.0 and float(m[1].max()) == 2.0  # world 1: 2 steps old
    links = LinkLoss(1.0)  # every link down: the held values are what the followers use
    A, P = torch.ones(1, 1), torch.ones(1, 1)
    xi, zeta = torch.zeros(2, 1, 6), torch.zeros(2, 1, 6)
    links.begin_step(0, 0.01, A, P, xi, zeta)
    links.restart_worlds(torch.tensor([False, True]), xi + 5, zeta + 5)
    held = links.begin_step(1, 0.01, A, P, xi, zeta)[3]
    assert float(held[0].max()) == 0.0 and float(held[1].min()) == 10.0


def test_a_flip_terminates_its_world_only():
    env = ContainmentVectorEnv(
        2,
        overrides=["control.tilt_max_deg=null", "control.min_thrust_fraction=null"],
        accel_scale=30.0,
        episode_s=2.0,
    )
    env.reset(seed=0)
    a = np.zeros((2, 4, 3), np.float32)
    a[0, 0, 2] = -1.0  # 30 m/s^2 down: the thrust direction turns past the horizon
    term, steps = np.zeros(2, dtype=bool), 0
    while steps < 60 and not term.any():
        obs, r, term, trunc, info = env.step(a)
        steps += 1
    assert term.tolist() == [True, False], f"no flip in {steps} steps"
    assert bool(torch.isfinite(env._state.followers).all())  # what the next step restarts
    obs, r, term, trunc, info = env.step(a)
    assert r[0] == 0.0 and info["episode_time"][0] == 0.0 and info["episode_time"][1] > 0.4


@pytest.mark.slow
def test_feedback_through_the_env_contains_the_team():
    # The model-based position gain sampled every 20 ms as the agent, the released learned
    # attitude loop inside (tracking the prefiltered reference, the env's default): measured
    # 0.056 m of position error at 8 s, attitude error 1.2e-3 rad (0.07 deg) against the
    # tracked reference, no rotor saturation.
    env = ContainmentVectorEnv(1, checkpoint=PAPER_FAITHFUL, start_jitter_m=0.0, episode_s=8.0)
    assert env.inner == "learned"
    obs, _ = env.reset(seed=0)
    for _ in range(400):
        obs, r, term, trunc, info = env.step(_feedback(env, obs))
        assert not term.any() and info["rotor_saturated"][0] == 0.0
    assert trunc.all()
    assert float(np.abs(obs[0, :, :3]).max()) < 0.1
    assert float(np.abs(obs[0, :, 6:9]).max()) < 5e-3


def test_the_action_ramp_keeps_the_attitude_loop_tracking():
    # D39: tracking the exact reference, with the default C2 ramp over the control period the
    # attitude loop follows it (measured max |Theta - Theta_ref| 0.092 deg over 2 s of flight); a ramp of
    # 1 us, nearly a zero-order hold, makes Theta_r jump and the stiff attitude loop lose it
    # (measured 1e18 deg).
    errs = {}
    for ramp in (None, 1e-6):
        env = ContainmentVectorEnv(
            1,
            checkpoint=PAPER_FAITHFUL,
            start_jitter_m=0.0,
            action_ramp=ramp,
            attitude_reference="exact",
        )
        obs, _ = env.reset(seed=0)
        worst = 0.0
        for _ in range(15):
            obs, r, term, trunc, info = env.step(_feedback(env, obs))
            worst = max(worst, float(np.nan_to_num(np.abs(obs[0, :, 6:9]), nan=np.inf).max()))
            if term.any():
                worst = math.inf
                break
        errs[ramp] = math.degrees(worst)
    assert errs[None] < 0.5
    assert errs[1e-6] > 10.0


def test_torch_arrays_in_and_out():
    env = ContainmentVectorEnv(2, array="torch", episode_s=0.1)
    obs, _ = env.reset(seed=0)
    assert torch.is_tensor(obs) and obs.dtype == torch.float32
    obs, r, term, trunc, _ = env.step(torch.zeros(2, 4, 3))
    assert torch.is_tensor(r) and term.dtype == torch.bool


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_runs_on_cuda():
    env = ContainmentVectorEnv(2, device="cuda", array="torch", episode_s=0.1)
    obs, _ = env.reset(seed=0)
    obs, r, *_ = env.step(torch.zeros(2, 4, 3, device="cuda"))
    assert obs.device.type == "cuda" and bool(torch.isfinite(r).all())


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="num_envs"):
        ContainmentVectorEnv(0)
    with pytest.raises(ValueError, match="whole number of simulator steps"):
        ContainmentVectorEnv(1, control_period=0.012)
    with pytest.raises(ValueError, match="episode_s"):
        ContainmentVectorEnv(1, episode_s=0.01)
    with pytest.raises(ValueError, match="action_ramp"):
        ContainmentVectorEnv(1, action_ramp=0.05)
    with pytest.raises(ValueError, match="array"):
        ContainmentVectorEnv(1, array="jax")
    env = ContainmentVectorEnv(2, episode_s=0.1)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((2, 4, 3)))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(W, n_f, 3\) = \(2, 4, 3\), got \(4, 3\)"):
        env.step(np.zeros((4, 3)))
    bad = np.zeros((2, 4, 3))
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="world 1, follower 2"):
        env.step(bad)
    one = ContainmentEnv(episode_s=0.02)
    one.reset(seed=0)
    # The single-world env names its own shape (it once passed the vector env's message on).
    for bad in (np.zeros((1, 4, 3)), 0.5):
        with pytest.raises(
            ValueError, match=r"ContainmentEnv.step: action must have shape \(4, 3\)"
        ):
            one.step(bad)
    one.step(np.zeros((4, 3), np.float32))
    with pytest.raises(RuntimeError, match="ended"):
        one.step(np.zeros((4, 3), np.float32))
