# The default `python -m train.paper` configuration, written out (every key is optional;
# `python -c "from torchcontain.workflow.config import *; print(config_help(ExperimentConfig))"` lists them).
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
