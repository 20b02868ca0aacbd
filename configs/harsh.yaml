# The issue's harsher plant (README "The harsher plant", D40): 20 ms first-order rotor lag,
# rotor speeds limited to 2x hover (omega^2), Dryden turbulence (5 m/s mean), measurement noise,
# 10 % packet loss. Learned on all of it (`python -m train.paper --config configs/harsh.yaml`),
# both channels converge near their nominal game-ARE gains and the learned cascade flies the
# plant inside the hull, within the position claim (the position loop tracks a filtered
# reference, D42): the position channel learns from low-passed data (D43), the attitude
# channel from angles rebuilt from the noise-free rates (D44).
# Three choices made here, documented in D40 (and D44's, below):
# - the paper's torque disturbance is off: 0.9 N m on J ~ 1.3e-5 kg m^2 is ~7e4 rad/s^2, which
#   only the paper's ~3e7 1/s attitude loop rejects (the wind is this plant's disturbance);
# - the attitude game is scaled so that its fast mode (1.5e8 -> 148 1/s) is resolvable behind a
#   20 ms lag: R_Theta and gamma_Theta^2 times 1e12 (the same game as Q_Theta / 1e12; the slow
#   mode stays at 0.98 1/s), flown by RK4 at 1 ms (the loop is no longer stiff);
# - the attitude hover experiment is 1000x weaker than the paper's (below).
# The paper's channels [e; e_dot]: the README's figures for this preset were measured with
# them. Without this line it learns the default design's integral action (D38).
base: paper_faithful.yaml
scenario:
  disturbance: zero
plant:
  rotor_tau: 0.02
  w2_max_ratio: 2.0
  wind: dryden
  wind_speed: 5.0
  position_noise_std: 0.01
  attitude_noise_std: 0.001
  packet_loss: 0.1
control:
  # The position loop tracks a 4th-order filter of the observer (D42): under packet loss the
  # observer's own rate steps at every link that comes back, which breaks the position data's
  # channel equation and kicks the cascade over.
  position_reference: filtered
sim:
  integrator: rk4
  dt: 0.001
learner:
  position:
    # Learning under the position noise (D43): one 4 Hz low-pass on every recorded signal keeps
    # the channel equation and passes the noise in its band only; longer intervals and more
    # episodes make up for the excitation it removes (gain_rel_error_position_max of
    # `python -m train.paper --config configs/harsh.yaml` at 0747522: 3.0e-2; unfiltered,
    # `--set learner.position.data_filter_hz=null`: 1.08, not converged at the 30-iteration cap).
    data_filter_hz: 4.0
    delta_T: 0.24
    episodes: 8
    n_intervals: 160
  attitude:
    R: 1.0e12
    gamma2: 6.0e12
    # The hover experiment 1000x weaker than the paper's (D40): the gyroscopic drift the linear
    # channel lacks scales with the rates in the data, and against this ~1 1/s game the paper's
    # excitation leaves the learned gain 2.77e-2 (relative) from its game ARE behind the lag
    # (2.47 under the earlier behaviour gain 1e-3); these leave 6.3e-5 (6.8e-4).
    exploration_amplitude: 1.0e-8
    disturbance_exploration_amplitude: 1.0e-8
    initial_offset: 2.0e-6
    initial_rate: 5.0e-6
    # Learning under the attitude noise (D44): the angles are rebuilt from the noise-free
    # rates (one constant per episode fitted to the measured angles), and the behaviour gain
    # on the angle is 1000x weaker, because through it the 1e-3 rad noise drives the vehicle
    # with white torque 100x the exploration's, rates of ~1e-2 rad/s whose gyroscopic drift
    # breaks the linear channel (either alone: 1.18 or 15.5 from the game ARE; both: 1.6e-3).
    k0_pos: 1.0e-6
    data_error_from_rate: true
log:
  name: harsh
