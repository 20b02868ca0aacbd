# The default `python -m train.paper` configuration, written out (every key is optional;
# `python -c "from torchcontain.config import *; print(config_help(ExperimentConfig))"` lists them).
scenario:
  observer_init: target     # each observer starts at its containment target (paper silent)
  observer_gain: 10.0
control:
  prefilter: true           # supplies Theta_r_dot; without it the attitude claim fails
  tilt_max_deg: 45.0
