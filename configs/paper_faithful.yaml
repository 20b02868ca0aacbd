# The paper's own channels, [e; e_dot] per loop, learned and flown without integral action
# (docs/paper-deviations.md, D38): the paper-faithful variant of the default design.
# `python -m train.paper --config configs/paper_faithful.yaml`; released as
# checkpoints/paper_faithful.pt. The default (configs/paper.yaml) adds eta = int e dt to both
# channels; this file sets them back, with the paper channels' smaller data sets (21 + 18 + 18
# unknowns in eq. (18) instead of 99).
learner:
  position:
    integral_weight: null
    n_intervals: 80
    episodes: 1
  attitude:
    integral_weight: null
    n_intervals: 96
log:
  name: paper_faithful
