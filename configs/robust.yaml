# Integral action in both learned channels (docs/paper-deviations.md, D38): the position and
# attitude channels' states become [e; e_dot; eta], eta = int e dt, learned by the same
# off-policy IRL from recorded data. The weights on eta: 17 (the paper's Q_p entries) for the
# position integral, 900 (10x the paper's Q_Theta entries) for the attitude integral. A
# 9-state channel has 99 unknowns in eq. (18), hence more recorded intervals.
# `python -m train.paper --config configs/robust.yaml`; released as checkpoints/robust.pt.
learner:
  position:
    integral_weight: 17.0
    n_intervals: 200
    episodes: 4
  attitude:
    integral_weight: 900.0
    n_intervals: 192
control:
  integral_band_m: 1.0    # conditional integration: no wind-up on the approach (D38)
log:
  name: robust
