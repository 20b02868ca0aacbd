# The default `python -m train.paper` configuration, written out (every key is optional;
# `python -c "from torchcontain.workflow.config import *; print(config_help(ExperimentConfig))"` lists them).
# The default design adds integral action to the paper's learned channels (D38); the paper's own
# channels are `configs/paper_faithful.yaml`.
scenario:
  observer_init: follower   # distributed start: each observer at its own follower (D4)
  observer_gain: 10.0
  vehicle:                  # the plant (the simulator's only); the learner never sees it (D1)
    m: 1.0
    k_omega: 1.0
control:
  attitude_reference: exact # Theta_r of eq. (20) with its exact rate (D3)
  soft_start_s: 1.0         # position command faded in from hover over 1 s (D5)
  tilt_max_deg: 45.0
  max_thrust_fraction: 2.0  # thrust-to-weight ratio 2 (D6)
  limit_knee: 0.8           # smooth limits (D6)
learner:                    # integral action in both learned channels (D38): state [e; e_dot; eta]
  position:
    integral_weight: 17.0   # weight on eta = int e dt (the paper's Q_p entries)
    n_intervals: 200        # 99 unknowns in eq. (18) for a 9-state channel
    episodes: 4
  attitude:
    integral_weight: 900.0  # 10x the paper's Q_Theta entries
    n_intervals: 192
  # `--config configs/paper_faithful.yaml`: the paper's own channels [e; e_dot]
