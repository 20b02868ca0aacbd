# The paper's setup read literally where it is silent or ambiguous:
# - the attitude loop tracks the raw Theta_r of eq. (20) with Theta_r_dot = 0;
# - all observers start at the origin; no soft start, no thrust bound, hard limits.
# Thrust positivity and the tilt limit stay on: without them 3 of 4 followers flip and the
# flight diverges (docs/paper-deviations.md). `python -m train.paper --config configs/paper_literal.yaml`
# The paper's channels [e; e_dot]: the README's figures for this preset were measured with
# them. Without this line it learns the default design's integral action (D38).
base: paper_faithful.yaml
scenario:
  observer_init: zero
control:
  attitude_reference: raw
  soft_start_s: null
  max_thrust_fraction: null
  limit_knee: null
log:
  name: paper_literal
