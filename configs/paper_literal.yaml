# The paper's setup read literally where it is silent or ambiguous:
# - no attitude-reference prefilter: the attitude loop tracks the raw Theta_r with Theta_r_dot = 0;
# - all observers start at the origin.
# Thrust positivity and the tilt limit stay on: without them 3 of 4 followers flip and the
# flight diverges (NOTES.md). `python -m train.paper --config configs/paper_literal.yaml`
scenario:
  observer_init: zero
control:
  prefilter: false
log:
  name: paper_literal
