"""The paper's numbers (Section IV) and the choices that complete them, in one place.

Every other module takes these from here; this module imports nothing from the package, so
every layer may use it. Where the paper is silent the value is ours, marked with its
decision ID in ``docs/paper-deviations.md``.
"""

from __future__ import annotations

# ------------------------------------------------------------------ vehicle (eq. (1))
#: Mass m [kg] and rotor thrust coefficient k_omega [N/(rad/s)^2]: together they give the
#: printed b_p = k_omega / m = 1 (the split is ours, D9).
MASS = 1.0
K_OMEGA = 1.0
#: Principal moments of inertia (J_x, J_y, J_z) [kg m^2].
INERTIA = (0.013e-3, 0.015e-3, 0.0076e-3)
#: Rotor arm factors (l_x, l_y) [m] and drag-torque factor k_tau [m]: with k_omega = 1 they
#: give the printed b_Theta = diag(43.65, 44.18, 118.54) (D9).
ARM = (43.65, 44.18)
K_TAU = 118.54
#: The printed attitude input gains b_Theta [N m per (rad/s)^2] (= ARM, K_TAU times K_OMEGA).
B_THETA = (ARM[0] * K_OMEGA, ARM[1] * K_OMEGA, K_TAU * K_OMEGA)

# ------------------------------------------------------------------ team
#: Leaders' initial positions p_lv(0) [m].
LEADER_POSITIONS = (
    (-0.5, -0.4, -8.7),
    (-7.7, -4.8, -0.2),
    (-0.1, 0.2, 0.0),
    (-0.5, 9.0, -0.5),
    (-7.3, 5.0, 1.0),
)
#: Followers' initial positions p_fi(0) [m] (at rest and level).
FOLLOWER_POSITIONS = (
    (8.0, 5.0, 0.0),
    (-2.0, 3.0, -4.0),
    (1.0, 6.0, 2.0),
    (0.2, 8.4, 0.1),
)
#: Follower graph (D13; Fig. 1 is not legible in the text): a directed ring in which
#: follower i listens to follower i-1 (A[i, i-1] = 1), strongly connected as assumed.
ADJACENCY = (
    (0.0, 0.0, 0.0, 1.0),
    (1.0, 0.0, 0.0, 0.0),
    (0.0, 1.0, 0.0, 0.0),
    (0.0, 0.0, 1.0, 0.0),
)
#: Sparse leader->follower pinning (D13): follower i hears leaders i and i+1, so the
#: followers converge to distinct convex combinations of all five leaders (the paper's path
#: indicators would all be 1 and every observer would converge to the leaders' centroid).
PINNING = (
    (1.0, 1.0, 0.0, 0.0, 0.0),
    (0.0, 1.0, 1.0, 0.0, 0.0),
    (0.0, 0.0, 1.0, 1.0, 0.0),
    (0.0, 0.0, 0.0, 1.0, 1.0),
)
#: Containment-observer gain varrho_l of eq. (7) [1/s] (D14; above the eq.-(7) bound).
OBSERVER_GAIN = 10.0

# ------------------------------------------------------------------ costs (eqs. (10)-(12))
#: Discount rate alpha [1/s] of both channels.
ALPHA = 0.04
#: Position channel: Q_p = 17 I6, R_p = 2 I3, gamma_p^2 = 4.
POSITION_Q, POSITION_R, POSITION_GAMMA2 = 17.0, 2.0, 4.0
#: Attitude channel: Q_Theta = 90 I6, R_Theta = I3, gamma_Theta^2 = 6.
ATTITUDE_Q, ATTITUDE_R, ATTITUDE_GAMMA2 = 90.0, 1.0, 6.0
