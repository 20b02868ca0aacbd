"""The learner's configuration: :class:`LearnerConfig`, one :class:`ChannelLearnerConfig` per
learned channel (the position and the attitude loop)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from torchcontain import paper
from torchcontain.workflow.schema import ConfigError, check_types, param
from torchcontain.workflow.validators import (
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
        "the channel input's units ((rad/s)^2: u_p and u_Theta are rotor commands)",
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
    # after the first from random initial errors). Exploration of 1 (rad/s)^2 on u_p (1 m/s^2 on
    # the paper's vehicle) and of 4 N on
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
