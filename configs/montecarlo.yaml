# Default evaluation ranges of `python -m train.montecarlo` (applied on top of the checkpoint's
# configuration): vehicle mass +-20 %, inertia +-30 %, follower starts uniform in a 20 m cube
# around the scenario's, the paper disturbance's amplitudes x[0, 3] with random phases.
scenario:
  ranges:
    mass_scale: [0.8, 1.2]
    inertia_scale: [0.7, 1.3]
    follower_offset: [-10.0, 10.0]
    disturbance_scale: [0.0, 3.0]
    disturbance_phase: [0.0, 6.283185307179586]
