"""The concrete configurations of this project: :class:`ExperimentConfig` gathers
:class:`ScenarioConfig` (with :class:`VehicleConfig`), :class:`SimConfig`,
:class:`ControlConfig`, :class:`LearnerConfig` (one :class:`ChannelLearnerConfig` per learned
channel) and :class:`LogConfig`.

Defaults are the paper's numbers where the paper gives them (:mod:`torchcontain.paper`) and
documented choices elsewhere (``docs/paper-deviations.md``); the controller's defaults come
from :mod:`torchcontain.control`. ``ExperimentConfig.validate()`` checks every single-field and
cross-field rule; errors name the dotted field.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass
from typing import Literal

import torch

from torchcontain import paper
from torchcontain.control.cascade import (
    ATTITUDE_REFERENCES,
    DEFAULT_SOFT_START_S,
    POSITION_REFERENCES,
)
from torchcontain.control.prefilter import (
    DEFAULT_POSITION_FILTER_OMEGA,
    DEFAULT_POSITION_FILTER_START_OMEGA,
    DEFAULT_PREFILTER_OMEGA,
    DEFAULT_PREFILTER_ZETA,
)
from torchcontain.control.reference import (
    DEFAULT_LIMIT_KNEE,
    DEFAULT_MAX_THRUST_FRACTION,
    DEFAULT_MIN_THRUST_FRACTION,
    DEFAULT_TILT_MAX,
)
from torchcontain.sim.integrators import INTEGRATORS
from torchcontain.sim.leaders import LEADER_DYNAMICS
from torchcontain.sim.observer import OBSERVER_INITS
from torchcontain.sim.team_dynamics import TeamDynamics
from torchcontain.sim.topology import GRAPHS, PINNINGS
from torchcontain.workflow.schema import ConfigError, check_types, param
from torchcontain.workflow.validators import (
    _check_points,
    check_multiple,
    check_nonnegative,
    check_positive,
    check_range,
    check_seed,
    check_spd,
)

Matrix = float | list[float] | list[list[float]]

#: Dimension of the learned channels' error state ``delta = [e; e_dot]`` and input; with
#: integral action the state is ``[e; e_dot; eta]``, ``eta = int e dt`` (3 more).
_N_STATE, _N_INPUT = 6, 3


#: ``data_filter_hz * warmup_s`` [Hz s] at least: exp(-0.707 * 2 pi * 4.5) = 2e-9 (D43).
DATA_FILTER_SETTLE = 4.5


@dataclass
class ChannelLearnerConfig:
    """Off-policy integral RL for one channel (position or attitude) of every follower.

    Cost ``J = int e^{-alpha (tau - t)} (delta^T Q delta + u^T R u - gamma2 Delta^T Delta)``
    (paper eq. (11)); error state ``delta = [e; e_dot]`` (6), input ``u`` (3), see
    ``docs/conventions.md``. ``Q`` and ``R`` accept a number (times I), a list of diagonal
    entries or a full nested-list matrix. With ``integral_weight`` set, the channel's state
    is ``[e; e_dot; eta]`` (9) with ``eta = int e dt`` and the cost's state weight is
    ``blockdiag(Q, integral_weight I_3)`` (integral action, D38).
    """

    Q: Matrix = param(
        [paper.POSITION_Q] * 6,
        "state weight Q (6x6 SPD): number*I, diagonal list or matrix",
        "cost/error^2",
    )
    R: Matrix = param(
        [paper.POSITION_R] * 3,
        "input weight R (3x3 SPD): number*I, diagonal list or matrix",
        "cost/input^2",
    )
    gamma2: float = param(
        paper.POSITION_GAMMA2,
        "disturbance attenuation level gamma^2 of the zero-sum game (> 0)",
        "",
    )
    alpha: float = param(paper.ALPHA, "discount rate alpha of the cost (paper: alpha_i)", "1/s")
    delta_T: float = param(
        0.06,
        "integral-RL interval length delta_T; an integer multiple of "
        "the sample step sim.dt*sim.record_every",
        "s",
    )
    n_intervals: int = param(
        300,
        "number of delta_T intervals of recorded data per follower "
        "(rows of the least-squares problem)",
        "",
    )
    solver: Literal["lstsq", "adam", "sgd", "lbfgs"] = param(
        "lstsq",
        "policy-evaluation solver: 'lstsq' (closed-form least squares) or the gradient learner "
        "with that torch.optim optimizer ('adam', 'sgd', 'lbfgs': the mean squared Bellman "
        "residual by autograd, whitened; D28)",
        "",
    )
    value: Literal["quadratic", "mlp"] = param(
        "quadratic",
        "value approximator: 'quadratic' (J = delta^T P delta, 21 weights; 45 with integral "
        "action) or 'mlp' (an MLP "
        "critic, needs a gradient solver)",
        "",
    )
    mlp_width: int = param(32, "value='mlp': hidden width (one hidden layer, tanh)", "")
    mlp_skip: bool = param(
        True,
        "value='mlp': J = the quadratic of (19) plus the network, with a linear output layer "
        "(D45); false: the network alone, its squared outputs averaged (does not learn the "
        "paper's channels: README)",
        "",
    )
    ridge: float = param(
        0.0,
        "Tikhonov regularisation added to the normal equations, "
        "relative to their largest diagonal entry (0 = none)",
        "",
    )
    eps_u: float = param(
        1e-6,
        "stop when the change of the control policy between iterations "
        "is <= eps_u (Algorithm 1, step 3, epsilon^u)",
        "",
    )
    eps_delta: float = param(
        1e-6,
        "stop when the change of the disturbance policy between "
        "iterations is <= eps_delta (Algorithm 1, epsilon^Delta)",
        "",
    )
    max_iterations: int = param(30, "maximum number of policy iterations", "")
    gd_lr: float = param(0.1, "gradient learner: initial learning rate (whitened coordinates)", "")
    gd_lr_final: float = param(1e-10, "gradient learner: learning rate at the last step", "")
    gd_schedule: Literal["cosine", "exponential", "constant"] = param(
        "cosine", "gradient learner: torch.optim.lr_scheduler schedule per iteration", ""
    )
    gd_steps: int = param(1000, "gradient learner: optimizer steps per policy iteration", "")
    gd_batch_size: int = param(
        0, "gradient learner: intervals per minibatch (0 = the whole buffer)", ""
    )
    gd_hidden_steps: int = param(
        50,
        "gradient learner, value='mlp' with mlp_skip: steps on the network's hidden layer per "
        "policy iteration, each after the whitened solve of the linear weights (D45)",
        "",
    )
    gd_hidden_lr: float = param(
        1e-2, "gradient learner, value='mlp' with mlp_skip: the hidden layer's initial rate", ""
    )
    gd_hidden_lr_decay: float = param(
        0.5,
        "gradient learner, value='mlp' with mlp_skip: the hidden layer's rate is "
        "gd_hidden_lr * gd_hidden_lr_decay^n at policy iteration n (D45)",
        "",
    )
    gd_output_ridge: float = param(
        1e-6,
        "gradient learner, value='mlp' with mlp_skip: weight decay of the network's output "
        "layer, relative to its columns' mean squares (D45)",
        "",
    )
    gd_precondition: Literal["whiten", "none"] = param(
        "whiten", "gradient learner: whiten the regression columns (Gauss-Newton, D28)", ""
    )
    exploration_amplitude: float = param(
        1.0,
        "amplitude of the sum-of-sinusoids exploration added to the behaviour input "
        "(RMS = amplitude/sqrt(2))",
        "input units (m/s^2 or (rad/s)^2)",
    )
    exploration_terms: int = param(10, "number of sinusoids per input channel", "")
    exploration_w_min: float = param(0.5, "lowest exploration frequency", "rad/s")
    exploration_w_max: float = param(
        20.0,
        "highest exploration frequency (below the Nyquist frequency pi/(sim.dt*sim.record_every))",
        "rad/s",
    )
    disturbance_exploration_amplitude: float = param(
        1.0,
        "amplitude of the exploratory disturbance Delta injected while collecting data, "
        "a force (position) or torque (attitude) as the environment applies it "
        "(Algorithm 1, step 1; 0 = the scenario's disturbance only, which may leave the "
        "least-squares problem rank-deficient)",
        "N or N m",
    )
    episodes: int = param(
        1,
        "independent episodes (parallel worlds) the n_intervals are recorded in, "
        "each from its own random initial state and exploration phases",
        "",
    )
    initial_offset: float = param(
        2.0,
        "random initial error per axis of the data episodes (position: "
        "episodes after the first; attitude: every episode)",
        "m or rad",
    )
    initial_rate: float = param(
        0.0, "random initial error rate per axis of the data episodes", "m/s or rad/s"
    )
    warmup_s: float = param(
        0.0,
        "position channel: flown before recording starts (the observers' "
        "start-up transient and the soft start are not recorded)",
        "s",
    )
    data_filter_hz: float | None = param(
        None,
        "position channel: cut-off of a 2nd-order Butterworth low-pass applied alike to every "
        "recorded signal (delta, input, disturbance) from t = 0, before the buffer (D43): it "
        "commutes with the linear channel, so the data still obey eq. (18), and it averages "
        "white measurement noise; the warm-up must let it settle (null: unfiltered)",
        "Hz",
    )
    data_error_from_rate: bool = param(
        False,
        "attitude channel: rebuild each episode's recorded error e from its measured rate, "
        "which carries no noise (D36): e = c + int e_dot dt, c per episode, follower and axis "
        "the least-squares fit to the measured e; the integral state is rebuilt from it (D44)",
        "",
    )
    test_collective: float = param(
        10.0,
        "attitude channel: constant collective command of the hover "
        "experiment (a test-stand setting, not a vehicle number; the "
        "vertical motion it causes identifies b_p)",
        "(rad/s)^2",
    )
    initial_policy: Literal["gains", "identified"] = param(
        "gains",
        "u^0 of Algorithm 1: 'gains' = the behaviour gains k0_pos, k0_vel; 'identified' = the "
        "game-ARE gain of a linear model fitted to the recorded data (no prior model; it only "
        "shortens policy iteration, which then refines the gain model-free)",
        "",
    )
    k0_pos: float = param(
        1.0,
        "initial admissible policy u = -(k0_pos e + k0_vel e_dot) per axis: gain on the error",
        "input/(m or rad)",
    )
    k0_vel: float = param(
        2.0, "initial admissible policy: gain on the error rate", "input/(m/s or rad/s)"
    )
    integral_weight: float | None = param(
        None,
        "integral action (D38): weight of eta = int e dt in the cost, the channel's state "
        "becoming [e; e_dot; eta] (9), learned by the same off-policy IRL (null: the paper's "
        "channel [e; e_dot])",
        "cost/(m s or rad s)^2",
    )
    k0_int: float = param(
        0.0,
        "integral action: behaviour gain on eta (u = -(... + k0_int eta)), also the initial "
        "policy's with initial_policy='gains'; 0 keeps the eta mode at 0, admissible for the "
        "discounted cost when alpha > 0; a positive one needs b k0_pos k0_vel > k0_int "
        "(Routh, b the channel's input gain) to be admissible",
        "input/(m s or rad s)",
    )

    @property
    def n_state(self) -> int:
        """Dimension of the channel's state: 6, or 9 with integral action."""
        return _N_STATE + (3 if self.integral_weight is not None else 0)

    def Q_matrix(self, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
        """The state weight of the cost, (n_state, n_state): ``Q`` (validated), with the
        integral block ``integral_weight I_3`` appended when integral action is on."""
        Q = check_spd("Q", self.Q, _N_STATE, dtype=dtype, device=device)
        if self.integral_weight is None:
            return Q
        eye = torch.eye(3, dtype=dtype, device=device)
        return torch.block_diag(Q, self.integral_weight * eye)

    def R_matrix(self, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
        """``R`` as a (3, 3) tensor (validated)."""
        return check_spd("R", self.R, _N_INPUT, dtype=dtype, device=device)

    def validate(self, prefix: str = "") -> None:
        """Check every field on its own (sample-step rules are in ExperimentConfig)."""
        check_types(self, prefix)
        check_spd(prefix + "Q", self.Q, _N_STATE)
        check_spd(prefix + "R", self.R, _N_INPUT)
        check_positive(prefix + "gamma2", self.gamma2)
        check_nonnegative(prefix + "alpha", self.alpha)
        check_positive(prefix + "delta_T", self.delta_T)
        check_range(prefix + "n_intervals", self.n_intervals, 1)
        check_range(prefix + "episodes", self.episodes, 1)
        if self.n_intervals % self.episodes:
            raise ConfigError(
                f"{prefix}n_intervals: expected a multiple of {prefix}episodes = "
                f"{self.episodes}, got {self.n_intervals}"
            )
        check_nonnegative(prefix + "ridge", self.ridge)
        check_nonnegative(prefix + "eps_u", self.eps_u)
        check_nonnegative(prefix + "eps_delta", self.eps_delta)
        check_range(prefix + "max_iterations", self.max_iterations, 1)
        check_positive(prefix + "gd_lr", self.gd_lr)
        check_positive(prefix + "gd_lr_final", self.gd_lr_final)
        check_range(prefix + "gd_steps", self.gd_steps, 1)
        check_range(prefix + "gd_batch_size", self.gd_batch_size, 0)
        check_range(prefix + "mlp_width", self.mlp_width, 1)
        check_range(prefix + "gd_hidden_steps", self.gd_hidden_steps, 1)
        check_positive(prefix + "gd_hidden_lr", self.gd_hidden_lr)
        check_nonnegative(prefix + "gd_output_ridge", self.gd_output_ridge)
        if not 0 < self.gd_hidden_lr_decay <= 1:
            raise ConfigError(
                f"{prefix}gd_hidden_lr_decay: expected a number in (0, 1], got "
                f"{self.gd_hidden_lr_decay!r}"
            )
        if self.gd_batch_size > self.n_intervals:
            raise ConfigError(
                f"{prefix}gd_batch_size: {self.gd_batch_size} intervals per minibatch, "
                f"{prefix}n_intervals = {self.n_intervals}"
            )
        if self.value == "mlp" and self.solver == "lstsq":
            raise ConfigError(
                f"{prefix}value: 'mlp' is nonlinear in its weights and needs a gradient solver "
                f"({prefix}solver = 'adam', 'sgd' or 'lbfgs'), got {prefix}solver = 'lstsq'"
            )
        check_nonnegative(prefix + "exploration_amplitude", self.exploration_amplitude)
        check_range(prefix + "exploration_terms", self.exploration_terms, 1)
        check_nonnegative(prefix + "exploration_w_min", self.exploration_w_min)
        check_range(
            prefix + "exploration_w_max",
            self.exploration_w_max,
            self.exploration_w_min,
            lo_open=True,
        )
        check_nonnegative(
            prefix + "disturbance_exploration_amplitude", self.disturbance_exploration_amplitude
        )
        check_nonnegative(prefix + "initial_offset", self.initial_offset)
        check_nonnegative(prefix + "initial_rate", self.initial_rate)
        check_nonnegative(prefix + "warmup_s", self.warmup_s)
        if self.data_filter_hz is not None:
            check_positive(prefix + "data_filter_hz", self.data_filter_hz)
            # The filter starts at rest at t = 0: its transient decays as exp(-0.707 * 2 pi
            # f t), which must be below 2e-9 (exp(-20)) when recording starts.
            if self.data_filter_hz * self.warmup_s < DATA_FILTER_SETTLE:
                raise ConfigError(
                    f"{prefix}data_filter_hz: the filter must settle during the warm-up, "
                    f"data_filter_hz * warmup_s >= {DATA_FILTER_SETTLE}; got "
                    f"{self.data_filter_hz} Hz * {self.warmup_s} s"
                )
        check_positive(prefix + "test_collective", self.test_collective)
        # Both gains > 0 make each axis' closed loop (a double integrator with positive
        # input gain) Hurwitz: the policy iteration needs an admissible start.
        check_positive(prefix + "k0_pos", self.k0_pos)
        check_positive(prefix + "k0_vel", self.k0_vel)
        if self.integral_weight is not None:
            check_positive(prefix + "integral_weight", self.integral_weight)
        check_nonnegative(prefix + "k0_int", self.k0_int)
        if self.k0_int > 0 and self.integral_weight is None:
            raise ConfigError(
                f"{prefix}k0_int: a gain on the integral needs integral action "
                f"({prefix}integral_weight), got k0_int = {self.k0_int} with integral_weight = null"
            )
        if (
            self.k0_int == 0
            and self.integral_weight is not None
            and self.alpha == 0
            and self.initial_policy == "gains"
        ):
            raise ConfigError(
                f"{prefix}k0_int: with alpha = 0 the initial policy (initial_policy = 'gains') "
                f"must also stabilise the integral (k0_int > 0); got k0_int = 0"
            )


def _position_channel() -> ChannelLearnerConfig:
    # Integral action by default (D38): the state [e; e_dot; eta] has 99 unknowns in eq. (18),
    # recorded as 4 episodes of 50 intervals of 0.06 s (3 s each, flown under the behaviour
    # policy after a 1.5 s warm-up that holds the observers' start-up transient; the episodes
    # after the first from random initial errors). Exploration of 1 m/s^2 on u_p and of 4 N on
    # Delta_p (measured, `python -m train.paper`: learned gain within 2.6e-5 of the augmented
    # game ARE). The paper's channel [e; e_dot] (configs/paper_faithful.yaml) needs 80 intervals
    # of one episode (condition number ~9e5, gain within 3.6e-5 in the release, 5.3e-5 learned
    # again at ec457a5).
    return ChannelLearnerConfig(
        n_intervals=200,
        episodes=4,
        integral_weight=17.0,
        exploration_amplitude=1.0,
        disturbance_exploration_amplitude=4.0,
        warmup_s=1.5,
    )


def _attitude_channel() -> ChannelLearnerConfig:
    # Paper: Q_Theta = 90 I6, R_Theta = I3, gamma_Theta^2 = 6; by default with integral action
    # (D38: weight 900 on eta, 10x Q_Theta's entries; 192 intervals for the 99 unknowns, where
    # the paper's channel needs 96). The attitude input is in (rad/s)^2 with an input gain
    # b_Theta/J ~ 3e6 1/s^2 per unit (paper's J, b_Theta). The behaviour loop (k0) is fast
    # (poles ~ -100 1/s on roll/pitch) and the exploration has the size of that feedback: the
    # actor is identified through u - u^n, so a recorded u orders of magnitude below the
    # optimal feedback leaves the actor columns nearly collinear. Measured (`python -m
    # train.paper`, with or without integral action): learned K within ~1e-4 of the game-ARE
    # gain. Small excitation (D2): the gyroscopic term w x Jw is a drift the linear model does
    # not have (it is not recorded: it needs J), so its bias in the learned gain grows with the
    # rates. Measured (initial errors 0.02 rad, 0.05 rad/s, exploration 1e-4, and ten times
    # less, the default): gain error 7.4e-4 / 1.7e-4 (the commands are in D2). The
    # exploratory torque, 1e-5 N m, is ~1 rad/s^2 on the paper's J ~ 1.3e-5 kg m^2.
    return ChannelLearnerConfig(
        Q=[paper.ATTITUDE_Q] * 6,
        R=[paper.ATTITUDE_R] * 3,
        gamma2=paper.ATTITUDE_GAMMA2,
        n_intervals=192,
        episodes=16,
        integral_weight=900.0,
        initial_offset=0.002,
        initial_rate=0.005,
        exploration_amplitude=1e-5,
        exploration_w_min=1.0,
        exploration_w_max=100.0,
        k0_pos=1e-3,
        k0_vel=3e-5,
        disturbance_exploration_amplitude=1e-5,
        initial_policy="identified",
        max_iterations=40,
    )


@dataclass
class LearnerConfig:
    """Learning of both channels."""

    position: ChannelLearnerConfig = param(
        _position_channel(), "position channel (paper: Q_p, R_p, gamma_p^2)"
    )
    attitude: ChannelLearnerConfig = param(
        _attitude_channel(), "attitude channel (paper: Q_Theta, R_Theta, gamma_Theta^2)"
    )
    seed: int = param(
        0,
        "seed of every random generator (exploration signals, initial "
        "phases); same seed and device -> identical learned weights",
        "",
    )

    def validate(self, prefix: str = "") -> None:
        check_types(self, prefix)
        self.position.validate(prefix + "position.")
        self.attitude.validate(prefix + "attitude.")
        if self.attitude.data_filter_hz is not None:
            raise ConfigError(
                f"{prefix}attitude.data_filter_hz: only the position channel's data can be "
                f"filtered (the hover experiment records from t = 0, with no warm-up for the "
                f"filter to settle in); got {self.attitude.data_filter_hz}"
            )
        if self.position.data_error_from_rate:
            raise ConfigError(
                f"{prefix}position.data_error_from_rate: only the attitude channel's error is "
                f"rebuilt from its rate (D44); the position channel's noise is low-passed "
                f"instead (data_filter_hz); got True"
            )
        check_seed(prefix + "seed", self.seed)


#: The Radau step's options that :class:`SimConfig` exposes, at the simulator's own defaults
#: (one source: the simulator's signature).
_STEP_DEFAULTS = {
    name: p.default
    for name, p in inspect.signature(TeamDynamics.__init__).parameters.items()
    if name in ("jacobian_reuse", "extrapolated_iterations")
}


@dataclass
class SimConfig:
    """Time integration of the team."""

    dt: float = param(5e-3, "integration step of the evaluation flights", "s")
    position_dt: float = param(
        2e-3,
        "integration step (RK4) of the position-channel data flight, "
        "recorded at every step (the learner needs data that satisfy the "
        "dynamics closely; measured gain error 3.6e-5 at 2e-3 s, 2.2e-6 at "
        "1e-3 s; D7)",
        "s",
    )
    attitude_dt: float = param(
        2.5e-4,
        "integration step (RK4) of the attitude-channel hover experiment, recorded at every step",
        "s",
    )
    duration: float = param(20.0, "simulated time of an evaluation run", "s")
    integrator: Literal[INTEGRATORS] = param(
        "radau5",
        "integrator of the flights under the cascade: 'radau5' (Radau IIA, order 5, stiffly "
        "accurate, on per-vehicle Jacobian blocks: a 20 s flight at 5 ms within 1e-4 m and "
        "1e-4 deg of a 4x smaller step at every sample, ~1.4x the cost of ros2w per flight; "
        "D27), "
        "'ros2w' (L-stable Rosenbrock on the same blocks: fast; on the paper's channels its "
        "stiff attitude lags by up to 1.2 deg in the start-up, under the default's integral "
        "action it diverges at 5 ms), 'exp2' (exponential Rosenbrock-Euler), 'ros2' "
        "(full exact Jacobian) or 'rk4' (explicit: unstable with the learned attitude loop)",
        "",
    )
    jacobian_reuse: int = param(
        _STEP_DEFAULTS["jacobian_reuse"],
        "radau5: the followers' Jacobian blocks and their LU factors serve this many "
        "consecutive steps of a flight (renewed for every world at once; 1: fresh at every "
        "step). Measured on 512 Monte Carlo worlds: 14.6 % less time than 4 steps a block, "
        "the claim metrics within 7.5e-7 m and 9.2e-8 deg of its flights (D46)",
        "",
    )
    extrapolated_iterations: int = param(
        _STEP_DEFAULTS["extrapolated_iterations"],
        "radau5: a step of a flight starts its simplified-Newton iteration from the last "
        "step's collocation polynomial (RADAU5's starting values) and makes this many fixed "
        "iterations instead of 3 from zero; worlds not yet converged iterate on (0: every "
        "step from zero; D47)",
        "",
    )
    record_every: int = param(
        2,
        "evaluation flights record one sample every record_every steps "
        "(the figures' and metrics' sample step is dt*record_every)",
        "",
    )
    dtype: Literal["float64", "float32"] = param(
        "float64",
        "floating-point precision (radau5 in float32: its float64-sized tolerances keep the "
        "start-up's steps iterating and halving, measured ~9x the cost a step: "
        "train.bench's closed_loop section)",
        "",
    )
    compile: bool = param(
        False,
        "torch.compile the evaluation flights' step: compiling costs minutes on 2 CPU cores, "
        "then each step is many times faster (python -m train.bench, closed_loop records); "
        "worth it for many or long flights, not for one",
        "",
    )
    threads: int = param(
        1,
        "CPU threads for torch (0 = torch's default). A paper team's tensors are "
        "tiny, so one thread avoids OpenMP overhead (measured: 2.8 vs 5.2 ms per "
        "ROS2-W step on 2 cores); raise it for many worlds",
        "",
    )
    device: str = param("cpu", "torch device, e.g. 'cpu', 'cuda', 'cuda:1'", "")

    def step_options(self) -> dict:
        """The Radau step's options for :class:`~torchcontain.sim.simulator.TeamSimulator`."""
        return {
            "jacobian_reuse": self.jacobian_reuse,
            "extrapolated_iterations": self.extrapolated_iterations,
        }

    @property
    def sample_dt(self) -> float:
        """Time between recorded samples, ``dt * record_every`` [s]."""
        return self.dt * self.record_every

    @property
    def torch_dtype(self) -> torch.dtype:
        return {"float64": torch.float64, "float32": torch.float32}[self.dtype]

    def validate(self, prefix: str = "") -> None:
        check_types(self, prefix)
        check_positive(prefix + "dt", self.dt)
        check_positive(prefix + "attitude_dt", self.attitude_dt)
        check_positive(prefix + "position_dt", self.position_dt)
        check_positive(prefix + "duration", self.duration)
        check_range(prefix + "record_every", self.record_every, 1)
        check_range(prefix + "jacobian_reuse", self.jacobian_reuse, 1)
        check_range(prefix + "extrapolated_iterations", self.extrapolated_iterations, 0)
        check_range(prefix + "threads", self.threads, 0)
        if self.dt > self.duration:
            raise ConfigError(
                f"{prefix}dt: expected dt <= {prefix}duration = "
                f"{self.duration:g} s, got {self.dt:g} s"
            )
        try:
            torch.device(self.device)
        except (RuntimeError, ValueError):
            raise ConfigError(
                f"{prefix}device: expected a torch device string such as 'cpu' "
                f"or 'cuda:0', got {self.device!r}"
            ) from None


@dataclass
class ControlConfig:
    """Cascade controller details outside the learned gains (``torchcontain.control``)."""

    tilt_max_deg: float | None = param(
        math.degrees(DEFAULT_TILT_MAX),
        "maximum angle between the thrust vector u_p and e3 in the reference extraction "
        "(prevents flips; null disables it, paper-literal)",
        "deg",
    )
    min_thrust_fraction: float | None = param(
        DEFAULT_MIN_THRUST_FRACTION,
        "lower bound of the vertical virtual input as a fraction of its (estimated) hover "
        "value (null disables it, paper-literal)",
        "",
    )
    max_thrust_fraction: float | None = param(
        DEFAULT_MAX_THRUST_FRACTION,
        "upper bound of |u_p| as a fraction of its (estimated) hover value: the thrust-to-"
        "weight ratio (null: unbounded, paper-literal)",
        "",
    )
    limit_knee: float | None = param(
        DEFAULT_LIMIT_KNEE,
        "the limits are C6-smooth, exact up to this fraction of each limit (null: hard "
        "limits; the exact reference rate needs smooth ones; D6)",
        "",
    )
    attitude_reference: Literal[ATTITUDE_REFERENCES] = param(
        "exact",
        "what the attitude loop tracks: 'exact' = Theta_r of eq. (20) with its exact rate "
        "along the measured motion (accelerometer); 'prefilter' = a smoothed Theta_r from a "
        "2nd-order prefilter; 'raw' = Theta_r with zero rate (paper-literal)",
        "",
    )
    position_reference: Literal[POSITION_REFERENCES] = param(
        "observer",
        "what the position loop tracks: 'observer' = the containment observer's position and "
        "its exact rates (D3); 'filtered' = the state of a 4th-order tracking filter driven by "
        "them, whose rates stay continuous when packet loss makes the observer's step (D42)",
        "",
    )
    position_filter_omega: float = param(
        DEFAULT_POSITION_FILTER_OMEGA,
        "the position filter's four-fold pole after its start (D42): lag 6 A / w^2 behind an "
        "acceleration A",
        "rad/s",
    )
    position_filter_start_omega: float = param(
        DEFAULT_POSITION_FILTER_START_OMEGA,
        "the position filter's pole at t = 0, moved to position_filter_omega over the soft "
        "start (1 s when soft_start_s is null), so the observers' start-up is followed (D42)",
        "rad/s",
    )
    soft_start_s: float | None = param(
        DEFAULT_SOFT_START_S,
        "the position command is faded in from hover over this time (C2 ramp), so that Theta_r "
        "starts at the vehicle's level attitude (null: no ramp)",
        "s",
    )
    integral_band_m: float | None = param(
        1.0,
        "with integral action in the position channel: anti-windup by conditional "
        "integration, eta_dot = e / (1 + |e|^2 / band^2), so that the approach to the target "
        "does not wind the integral up (D38; null: eta_dot = e)",
        "m",
    )
    prefilter_omega: float = param(DEFAULT_PREFILTER_OMEGA, "prefilter natural frequency", "rad/s")
    prefilter_zeta: float = param(DEFAULT_PREFILTER_ZETA, "prefilter damping ratio", "")
    yaw_ref: float = param(0.0, "yaw reference psi_r (not given by the paper)", "rad")

    def validate(self, prefix: str = "") -> None:
        check_types(self, prefix)
        if self.integral_band_m is not None:
            check_positive(prefix + "integral_band_m", self.integral_band_m)
        if self.tilt_max_deg is not None:
            check_range(
                prefix + "tilt_max_deg", self.tilt_max_deg, 0.0, 90.0, lo_open=True, hi_open=True
            )
        if self.min_thrust_fraction is not None:
            check_range(
                prefix + "min_thrust_fraction", self.min_thrust_fraction, 0.0, 1.0, hi_open=True
            )
        if self.max_thrust_fraction is not None:
            check_range(prefix + "max_thrust_fraction", self.max_thrust_fraction, 1.0, lo_open=True)
            # Hover must lie below where the (soft) vertical cap starts, or the vehicle
            # cannot hold altitude.
            cap = self.max_thrust_fraction * (
                self.limit_knee if self.limit_knee is not None else 1.0
            )
            if cap < 1.0:
                raise ConfigError(
                    f"{prefix}max_thrust_fraction: the vertical cap max_thrust_fraction * "
                    f"limit_knee = {cap:.3g} is below hover (1): the vehicle could not hold "
                    f"altitude; got max_thrust_fraction = {self.max_thrust_fraction}"
                )
        if self.limit_knee is not None:
            check_range(
                prefix + "limit_knee", self.limit_knee, 0.0, 1.0, lo_open=True, hi_open=True
            )
        if self.soft_start_s is not None:
            check_positive(prefix + "soft_start_s", self.soft_start_s)
        check_positive(prefix + "prefilter_omega", self.prefilter_omega)
        check_positive(prefix + "prefilter_zeta", self.prefilter_zeta)
        check_positive(prefix + "position_filter_omega", self.position_filter_omega)
        check_range(
            prefix + "position_filter_start_omega",
            self.position_filter_start_omega,
            self.position_filter_omega,
        )
        check_range(prefix + "yaw_ref", self.yaw_ref, -math.pi, math.pi)


@dataclass
class VehicleConfig:
    """The plant's true numbers (eq. (1)): a preset (``torchcontain.sim.vehicles``) and, per field,
    null (the preset's) or one value for all followers or a list of one per follower (``J`` and
    ``l_t``: a triple / pair, or a list of them). Only the simulator sees them; the learner and
    the learned cascade never do (D1)."""

    preset: Literal["paper", "crazyflie"] = param(
        "paper",
        "'paper': Section IV's numbers (no real vehicle); 'crazyflie': a Crazyflie 2.x "
        "(RotorPy's parameters from Foerster 2015; torchcontain/sim/vehicles.py)",
        "",
    )
    m: float | list[float] | None = param(None, "mass (null: the preset's)", "kg")
    J: list[float] | list[list[float]] | None = param(
        None, "principal moments of inertia (J_x, J_y, J_z) (null: the preset's)", "kg m^2"
    )
    k_omega: float | list[float] | None = param(
        None, "rotor thrust coefficient (null: the preset's)", "N/(rad/s)^2"
    )
    l_t: list[float] | list[list[float]] | None = param(
        None, "rotor arm factors (l_x, l_y) (null: the preset's)", "m"
    )
    k_tau: float | list[float] | None = param(
        None, "rotor drag-torque factor (null: the preset's)", "m"
    )

    def validate(self, prefix: str = "") -> None:
        check_types(self, prefix)
        for name, k in (("m", 0), ("J", 3), ("k_omega", 0), ("l_t", 2), ("k_tau", 0)):
            v = getattr(self, name)
            if v is None:
                continue
            flat = [v] if k == 0 and not isinstance(v, list) else v
            vals = [x for row in flat for x in (row if isinstance(row, list) else [row])]
            if k and not (
                len(flat) == k
                and not isinstance(flat[0], list)
                or all(isinstance(r, list) and len(r) == k for r in flat)
            ):
                raise ConfigError(
                    f"{prefix}{name}: expected {k} numbers or a list of {k}-lists, got {v!r}"
                )
            if not all(
                isinstance(x, (int, float))
                and not isinstance(x, bool)
                and math.isfinite(x)
                and x > 0
                for x in vals
            ):
                raise ConfigError(f"{prefix}{name}: expected finite positive numbers, got {v!r}")


_RANGE_UNITS = {
    "mass_scale": ("multiplier of each follower's mass m", "", True),
    "inertia_scale": ("multiplier of each moment of inertia J_x, J_y, J_z (per axis)", "", True),
    "k_omega_scale": ("multiplier of the rotor thrust coefficient k_omega", "", True),
    "arm_scale": ("multiplier of the arm factors l_x, l_y (per axis)", "", True),
    "k_tau_scale": ("multiplier of the drag-torque factor k_tau", "", True),
    "follower_offset": ("offset of each follower's start, per axis", "m", False),
    "leader_offset": ("offset of each leader's start, per axis", "m", False),
    "leader_velocity": ("each leader's initial velocity, per axis (added)", "m/s", False),
    "disturbance_scale": ("multiplier of the paper disturbance's amplitudes, per world", "", False),
    "disturbance_phase": ("phase added to the paper disturbance, per follower", "rad", False),
}


@dataclass
class RangesConfig:
    """Ranges of randomised worlds (``torchcontain.experiments.randomize.draw_worlds``): each
    ``[lo, hi]`` (uniform, or a truncated normal for the names in ``normal``) or null (not
    varied). World k of seed s is drawn from its own generator (s, k)."""

    mass_scale: list[float] | None = param(None, *_RANGE_UNITS["mass_scale"][:2])
    inertia_scale: list[float] | None = param(None, *_RANGE_UNITS["inertia_scale"][:2])
    k_omega_scale: list[float] | None = param(None, *_RANGE_UNITS["k_omega_scale"][:2])
    arm_scale: list[float] | None = param(None, *_RANGE_UNITS["arm_scale"][:2])
    k_tau_scale: list[float] | None = param(None, *_RANGE_UNITS["k_tau_scale"][:2])
    follower_offset: list[float] | None = param(None, *_RANGE_UNITS["follower_offset"][:2])
    leader_offset: list[float] | None = param(None, *_RANGE_UNITS["leader_offset"][:2])
    leader_velocity: list[float] | None = param(None, *_RANGE_UNITS["leader_velocity"][:2])
    disturbance_scale: list[float] | None = param(None, *_RANGE_UNITS["disturbance_scale"][:2])
    disturbance_phase: list[float] | None = param(None, *_RANGE_UNITS["disturbance_phase"][:2])
    graph: bool = param(
        False,
        "redraw the follower graph and pinning per world (the scenario's scenario.graph, "
        "scenario.pinning and scenario.mean_degree), each checked",
    )
    normal: list[str] = param(
        [],
        "names drawn from a normal of mean (lo+hi)/2 and std (hi-lo)/4, clamped to [lo, hi]",
    )

    def validate(self, prefix: str = "") -> None:
        check_types(self, prefix)
        for name, (_, _, positive) in _RANGE_UNITS.items():
            r = getattr(self, name)
            if r is None:
                continue
            if len(r) != 2 or not all(math.isfinite(x) for x in r):
                raise ConfigError(f"{prefix}{name}: expected [lo, hi] (finite numbers), got {r!r}")
            if r[0] > r[1]:
                raise ConfigError(f"{prefix}{name}: expected lo <= hi, got [{r[0]}, {r[1]}]")
            if positive and r[0] <= 0:
                raise ConfigError(
                    f"{prefix}{name}: expected lo > 0 (a scale of a physical parameter must keep "
                    f"it positive), got [{r[0]}, {r[1]}]"
                )
            if name == "disturbance_scale" and r[0] < 0:
                raise ConfigError(f"{prefix}{name}: expected lo >= 0, got [{r[0]}, {r[1]}]")
        bad = [n for n in self.normal if n not in _RANGE_UNITS]
        if bad:
            raise ConfigError(f"{prefix}normal: unknown names {bad}; valid: {list(_RANGE_UNITS)}")
        unset = [n for n in self.normal if getattr(self, n) is None]
        if unset:
            raise ConfigError(f"{prefix}normal: {unset} have no range")


#: Team sizes of the presets (followers, leaders).
_PRESET_TEAM = {"paper": (4, 5), "random": (4, 5)}


@dataclass
class ScenarioConfig:
    """Team, graph, leaders, observers and disturbances (``torchcontain.experiments.scenarios``).
    ``None`` fields take the preset's."""

    preset: Literal["paper", "random"] = param(
        "paper",
        "'paper': the paper's Section IV world with the documented choices "
        "(docs/paper-deviations.md; the paper-literal variant is configs/paper_literal.yaml); "
        "'random': a team of scenario.n_followers and scenario.n_leaders on a seeded graph, "
        "starting uniformly in a cube of side scenario.spread",
        "",
    )
    n_followers: int | None = param(
        None, "number of followers n_f (null: the preset's, 4; the paper preset has 4)", ""
    )
    n_leaders: int | None = param(
        None, "number of leaders n_l (null: the preset's, 5; the paper preset has 5)", ""
    )
    graph: Literal[GRAPHS] | None = param(
        None,
        "follower topology: 'ring' (i hears i-1), 'random' (strongly connected, mean in-degree "
        "scenario.mean_degree), 'complete' (null: paper -> ring, random -> random)",
        "",
    )
    mean_degree: float = param(2.0, "graph='random': mean in-degree, in [1, n_f - 1]", "")
    pinning: Literal[PINNINGS] | None = param(
        None,
        "leader->follower pinning: 'sparse' (i hears leaders i and i+1 mod n_l; every leader "
        "heard), 'single' (follower 0 hears all), 'random' (null: sparse, the paper's)",
        "",
    )
    seed: int = param(0, "seed of the random graph, pinning and starts", "")
    spread: float = param(
        20.0, "preset 'random': side of the cube (centred at 0) the starts are drawn in", "m"
    )
    leader_dynamics: Literal[LEADER_DYNAMICS] = param(
        "paper",
        "leader dynamics f_l: 'paper' (Section IV) or 'linear' (zeta_dot = F zeta, "
        "F = scenario.leader_matrix)",
        "",
    )
    leader_matrix: list[list[float]] | None = param(
        None,
        "leader_dynamics='linear': F (6x6) on zeta = [p, v] (null: constant velocity, "
        "F = [[0, I], [0, 0]])",
        "1/s",
    )
    observer_gain: float = param(
        paper.OBSERVER_GAIN, "containment-observer gain varrho_l of eq. (7)", "1/s"
    )
    observer_gain_check: Literal["error", "warn"] = param(
        "error",
        "a gain below the sufficient bound of eq. (7) for the graph is an error, or a warning "
        "(the bound is sufficient, not necessary)",
        "",
    )
    observer_init: Literal[OBSERVER_INITS] = param(
        "follower",
        "initial observer states xi (paper silent): 'follower' = each at its own "
        "follower's position and velocity (distributed: the follower's own information); "
        "'target' = at its containment target (M^-1 W) zeta(0) (centralised: needs the "
        "whole graph and every leader's state); 'zero' = all at the origin",
        "",
    )
    disturbance: Literal["paper", "zero"] = param(
        "paper", "disturbances d_p, d_Theta: the paper's (on every follower), or none", ""
    )
    disturbance_force_scale: float = param(
        1.0,
        "multiplier of the paper's force amplitudes (0.3, 0.2, 0.3 N), e.g. the mass ratio for "
        "another vehicle",
        "",
    )
    disturbance_torque_scale: float = param(
        1.0,
        "multiplier of the paper's torque amplitudes (0.9, 0.8, 0.9 N m), e.g. the inertia ratio",
        "",
    )
    vehicle: VehicleConfig = param(
        VehicleConfig(), "the followers' true parameters (the plant; known to the simulator only)"
    )
    leader_positions: list[list[float]] | None = param(
        None, "initial leader positions, one [x, y, z] per leader (null: preset)", "m"
    )
    leader_velocities: list[list[float]] | None = param(
        None, "initial leader velocities, one [vx, vy, vz] per leader (null: preset, zero)", "m/s"
    )
    follower_positions: list[list[float]] | None = param(
        None,
        "initial follower positions, one [x, y, z] per follower (null: preset); "
        "followers start at rest and level, as in the paper",
        "m",
    )
    ranges: RangesConfig = param(
        RangesConfig(),
        "ranges of randomised evaluation worlds around this scenario (draw_worlds; null: fixed)",
    )

    def team_size(self) -> tuple[int, int]:
        """``(n_f, n_l)``: the fields, or the preset's where they are null."""
        d_f, d_l = _PRESET_TEAM[self.preset]
        return (
            d_f if self.n_followers is None else self.n_followers,
            d_l if self.n_leaders is None else self.n_leaders,
        )

    def validate(self, prefix: str = "") -> None:
        check_types(self, prefix)
        for name in ("n_followers", "n_leaders"):
            if getattr(self, name) is not None:
                check_range(prefix + name, getattr(self, name), 1)
        n_f, n_l = self.team_size()
        if self.preset == "paper" and (n_f, n_l) != _PRESET_TEAM["paper"]:
            raise ConfigError(
                f"{prefix}n_followers, {prefix}n_leaders: the paper preset has 4 followers and "
                f"5 leaders, got {n_f} and {n_l}; use {prefix}preset=random for other teams"
            )
        check_positive(prefix + "mean_degree", self.mean_degree)
        check_positive(prefix + "spread", self.spread)
        check_positive(prefix + "observer_gain", self.observer_gain)
        check_nonnegative(prefix + "disturbance_force_scale", self.disturbance_force_scale)
        check_nonnegative(prefix + "disturbance_torque_scale", self.disturbance_torque_scale)
        if self.leader_matrix is not None and self.leader_dynamics != "linear":
            raise ConfigError(
                f"{prefix}leader_matrix: only used with {prefix}leader_dynamics=linear, "
                f"got leader_dynamics={self.leader_dynamics!r}"
            )
        self.vehicle.validate(prefix + "vehicle.")
        self.ranges.validate(prefix + "ranges.")
        for name, n, what in (
            ("leader_positions", n_l, "leaders"),
            ("leader_velocities", n_l, "leaders"),
            ("follower_positions", n_f, "followers"),
        ):
            k = _check_points(prefix + name, getattr(self, name), 3)
            if k is not None and k != n:
                raise ConfigError(f"{prefix}{name}: expected {n} entries ({n} {what}), got {k}")


@dataclass
class PlantConfig:
    """What the paper's rigid-body model leaves out (D33, D35, D36), each part optional; the
    simulator's only: the learner and the learned cascade never see these numbers (the wind's
    force is recorded as the disturbance it applies, like the paper's)."""

    rotor_tau: float | None = param(
        None, "first-order rotor time constant (null: rotors follow their commands at once)", "s"
    )
    w2_max_ratio: float | None = param(
        None,
        "upper limit of each rotor's squared speed over its hover value (null: no upper limit; "
        "the lower limit 0 always holds)",
        "",
    )

    wind: Literal["none", "steady", "gust", "dryden"] = param(
        "none",
        "wind as a drag force (D35): steady, a 1-cosine gust, or Dryden turbulence (MIL-F-8785C, "
        "low altitude) around a steady mean",
    )
    wind_speed: float = param(
        5.0, "mean wind speed (steady, Dryden: also sets sigma_w = 0.1 x it) or gust peak", "m/s"
    )
    wind_direction: float = param(0.0, "heading the mean wind blows toward, from +x to +y", "deg")
    wind_drag: float = param(
        0.1, "linear drag coefficient: the wind's force is wind_drag x wind velocity", "N s/m"
    )
    wind_altitude: float = param(10.0, "height for the Dryden scales (0 < h < 304.8 m)", "m")
    gust_start: float = param(5.0, "start of the 1-cosine gust", "s")
    gust_duration: float = param(2.0, "duration of the 1-cosine gust", "s")
    position_noise_std: float = param(
        0.0, "standard deviation of the measured position's noise, per axis (D36)", "m"
    )
    attitude_noise_std: float = param(
        0.0, "standard deviation of the measured Euler angles' noise, per angle (D36)", "rad"
    )
    delay: float = param(
        0.0,
        "delay of the measured vehicle state, a whole number of every simulator step (D36)",
        "s",
    )
    packet_loss: float | None = param(
        None, "probability that a graph link drops in one step (null: no loss model)", ""
    )
    packet_period: float = param(
        0.01, "packet period: links go down and up per period (a multiple of every step)", "s"
    )
    seed: int = param(0, "seed of the wind turbulence, sensor noise and packet loss streams", "")

    def validate(self, prefix: str = "") -> None:
        check_types(self, prefix)
        if self.rotor_tau is not None:
            check_positive(prefix + "rotor_tau", self.rotor_tau)
        if self.w2_max_ratio is not None:
            check_range(prefix + "w2_max_ratio", self.w2_max_ratio, 1.0, lo_open=True)
        for name in ("wind_speed", "wind_drag", "gust_start", "position_noise_std",
                     "attitude_noise_std", "delay"):  # fmt: skip
            check_nonnegative(prefix + name, getattr(self, name))
        check_range(prefix + "wind_direction", self.wind_direction)
        check_positive(prefix + "gust_duration", self.gust_duration)
        check_range(prefix + "wind_altitude", self.wind_altitude, 0.0, 304.8, lo_open=True,
                    hi_open=True)  # fmt: skip
        if self.wind == "dryden" and not self.wind_speed > 0:
            raise ConfigError(f"{prefix}wind_speed: Dryden turbulence needs a mean wind > 0 m/s")
        if self.packet_loss is not None:
            check_range(prefix + "packet_loss", self.packet_loss, 0.0, 1.0)
        check_positive(prefix + "packet_period", self.packet_period)


@dataclass
class LogConfig:
    """Run directory, monitoring and checkpoints."""

    run_dir: str = param("runs", "root directory of the runs; a run writes runs/<name>/", "")
    name: str = param(
        "paper",
        "run name; an existing runs/<name> is never overwritten "
        "(a suffix -1, -2, ... is added) unless resuming",
        "",
    )
    quiet: bool = param(False, "no progress bars", "")
    tensorboard: bool = param(True, "write TensorBoard events into the run directory", "")
    checkpoint_every: int = param(
        1, "write checkpoints/latest.pt every this many policy iterations", ""
    )
    keep_step_checkpoints: bool = param(
        False, "also keep checkpoints/step_XXXXXX.pt for every checkpoint written", ""
    )
    progress: bool = param(
        True, "progress bars on long loops (off anyway when quiet or stderr is not a terminal)", ""
    )
    animation: bool = param(
        True,
        "write figures/animation.gif of the learned flight (train.paper, train.evaluate; "
        "train.montecarlo: its worst world); skipped with a message when no encoder is found",
        "",
    )

    def validate(self, prefix: str = "") -> None:
        check_types(self, prefix)
        if not self.run_dir:
            raise ConfigError(f"{prefix}run_dir: expected a non-empty path")
        if not self.name or self.name in (".", "..") or "/" in self.name or "\\" in self.name:
            raise ConfigError(
                f"{prefix}name: expected a non-empty directory name without path "
                f"separators, got {self.name!r}"
            )
        check_range(prefix + "checkpoint_every", self.checkpoint_every, 1)


@dataclass
class ExperimentConfig:
    """Everything a training or evaluation run needs; saved in the run directory and in
    every checkpoint (``to_dict``)."""

    scenario: ScenarioConfig = param(ScenarioConfig(), "team, leaders, observers, disturbances")
    plant: PlantConfig = param(
        PlantConfig(), "rotors, wind, sensors and links beyond the paper's model"
    )
    sim: SimConfig = param(SimConfig(), "time integration")
    control: ControlConfig = param(ControlConfig(), "cascade controller")
    learner: LearnerConfig = param(LearnerConfig(), "reinforcement learning of both channels")
    log: LogConfig = param(LogConfig(), "run directory, monitoring, checkpoints")

    def validate(self) -> ExperimentConfig:
        """Check every field and the cross-field rules; returns ``self``.

        Cross-field rules: each channel's ``delta_T`` is an even multiple of its data's sample
        step (``sim.position_dt`` for the position channel, ``sim.attitude_dt`` for the attitude
        channel; even for Simpson's rule); ``exploration_w_max`` is below that step's Nyquist
        frequency; ``learner.attitude.data_error_from_rate`` needs ``plant.delay = 0``.
        """
        check_types(self)
        self.scenario.validate("scenario.")
        self.plant.validate("plant.")
        self.sim.validate("sim.")
        self.control.validate("control.")
        self.learner.validate("learner.")
        self.log.validate("log.")
        steps = {
            "position": ("sim.position_dt", self.sim.position_dt),
            "attitude": ("sim.attitude_dt", self.sim.attitude_dt),
        }
        for key, on in (
            ("delay", self.plant.delay > 0),
            ("packet_period", self.plant.packet_loss is not None),
        ):
            for name, h in [("sim.dt", self.sim.dt), *steps.values()] if on else ():
                v = getattr(self.plant, key)
                check_multiple(f"plant.{key}", v, h, f"the simulator step {name}")
        for ch in ("position", "attitude"):
            c = getattr(self.learner, ch)
            name, h = steps[ch]
            k = check_multiple(f"learner.{ch}.delta_T", c.delta_T, h, f"the sample step {name}")
            if k % 2:
                raise ConfigError(
                    f"learner.{ch}.delta_T: Simpson's rule needs an even number of sample "
                    f"steps {name} per interval, got delta_T/{name} = {k}"
                )
            nyquist = math.pi / h
            if c.exploration_w_max >= nyquist:
                raise ConfigError(
                    f"learner.{ch}.exploration_w_max: expected < the Nyquist "
                    f"frequency pi/{name} = {nyquist:g} rad/s, "
                    f"got {c.exploration_w_max:g} rad/s"
                )
        if self.learner.attitude.data_error_from_rate and self.plant.delay > 0:
            # A delayed measurement holds the initial state for the delay's first steps, where
            # the measured rate is not the derivative of the measured angle (not measured).
            raise ConfigError(
                f"learner.attitude.data_error_from_rate: needs undelayed measurements (the "
                f"delay holds the initial state, whose rate is not the angle's derivative "
                f"there); got plant.delay = {self.plant.delay} s"
            )
        return self
