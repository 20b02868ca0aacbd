# The issue's harsher plant (README "The harsher plant is not solved yet", D40):
# 20 ms first-order rotor lag, rotor speeds limited to 2x hover (omega^2), Dryden turbulence
# (5 m/s mean), measurement noise, 10 % packet loss. NOT SOLVED YET: learned on it
# (`python -m train.paper --config configs/harsh.yaml`) the position channel does not converge
# under the noise and the loss; learned without them and flown on all of it, the team flips
# (the measurements are in README and D40). Two choices made here, both documented in D40:
# - the paper's torque disturbance is off: 0.9 N m on J ~ 1.3e-5 kg m^2 is ~7e4 rad/s^2, which
#   only the paper's ~3e7 1/s attitude loop rejects (the wind is this plant's disturbance);
# - the attitude game is scaled so that its fast mode (1.5e8 -> 148 1/s) is resolvable behind a
#   20 ms lag: R_Theta and gamma_Theta^2 times 1e12 (the same game as Q_Theta / 1e12; the slow
#   mode stays at 0.98 1/s), flown by RK4 at 1 ms (the loop is no longer stiff).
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
sim:
  integrator: rk4
  dt: 0.001
learner:
  attitude:
    R: 1.0e12
    gamma2: 6.0e12
log:
  name: harsh
