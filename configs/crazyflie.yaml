# The paper's design on a Crazyflie 2.x (scenario.vehicle.preset: crazyflie, D31), transported
# into the Crazyflie's units (D41): every weight, gain, amplitude and disturbance that the paper
# states in input units ((rad/s)^2) or in force/torque is rescaled so that the game, the
# behaviour loops and the disturbances are the paper's in acceleration units.
# Position: b_p = k_omega/m = 7.667e-7 (paper 1), D = 1/m = 33.33 (paper 1).
# Attitude: b_Theta = (6.916e-5, 6.916e-5, 2.699e-5) (paper 3.358e6, 2.945e6, 1.560e7),
#           D = 1/J = (69930, 69930, 34602) (paper 76923, 66667, 131579).
# R scales with (b_cf / b_paper)^2 per axis, gamma^2 with (D_cf / D_paper)^2 (the attitude
# gamma^2 is one number: the largest axis's, 6.60, the y axis's; x and z are then attenuated
# slightly less than the paper's), input-unit amplitudes and behaviour gains with b_paper / b_cf,
# force amplitudes with the mass ratio 0.03, torque amplitudes with J_x ratio 1.1.
# `python -m train.paper --config configs/crazyflie.yaml`.
# The paper's channels [e; e_dot]: the README's figures for this preset were measured with
# them. Without this line it learns the default design's integral action (D38).
base: paper_faithful.yaml
scenario:
  vehicle:
    preset: crazyflie
  disturbance_force_scale: 0.03
  disturbance_torque_scale: 1.1
learner:
  position:
    R: [1.175556e-12, 1.175556e-12, 1.175556e-12]  # 2 (7.667e-7)^2
    gamma2: 4444.444                                 # 4 (33.33)^2
    exploration_amplitude: 1.304348e6                # 1 m/s^2 of acceleration
    disturbance_exploration_amplitude: 0.12         # 4 m/s^2: 4 N on 1 kg -> 0.12 N on 0.03 kg
    k0_pos: 1.304348e6                               # 1 / 7.667e-7
    k0_vel: 2.608696e6
  attitude:
    R: [4.242665e-22, 5.513808e-22, 2.994269e-24]  # (b_cf / b_paper)^2 per axis
    gamma2: 6.601790                                 # 6 (69930 / 66667)^2, the y axis
    exploration_amplitude: 4.854904e5               # 1e-5 x 3.358e6 / 6.916e-5
    disturbance_exploration_amplitude: 1.1e-5        # 1e-5 N m x 1.1
    k0_pos: 4.854904e7                              # 1e-3 x 4.855e10
    k0_vel: 1.456471e6                               # 3e-5 x 4.855e10
    test_collective: 1.305157e7                      # 1.02 x hover (m g / k_omega = 1.2796e7)
log:
  name: crazyflie
