"""Vehicle presets: the follower parameters of eq. (1) for named vehicles, in SI units.

Fields as in :class:`~torchcontain.sim.params.QuadrotorParams`: ``m`` [kg], ``J``
(J_x, J_y, J_z) [kg m^2], ``k_omega`` [N/(rad/s)^2], ``l_t`` (l_x, l_y) [m], ``k_tau`` [m].

* ``paper``: Section IV's numbers (:mod:`torchcontain.paper`; the split of ``b_p`` and
  ``b_Theta`` into these fields is D9). They describe no real vehicle (``l_t = 43.65 m``).
* ``crazyflie``: a Bitcraze Crazyflie 2.x, as parameterised by RotorPy (Folk et al., 2023,
  ``rotorpy/vehicles/crazyflie_params.py``), whose inertia and rotor coefficients come from
  J. Foerster, "System Identification of the Crazyflie 2.0 Nano Quadrocopter", ETH Zurich,
  2015: m = 0.03 kg, J = (1.43, 1.43, 2.89)e-5 kg m^2, thrust coefficient
  k_eta = 2.3e-8 N/(rad/s)^2, yaw-moment coefficient k_m = 7.8e-10 N m/(rad/s)^2, arm
  d = 0.043 m, rotor speeds 0..2500 rad/s. Our rotor map (:data:`~torchcontain.sim.dynamics.
  ALLOCATION`) has the rotors on the body axes (a "+" frame), so ``l_t = (d, d)``; the yaw
  factor is ``k_tau = k_m / k_eta``. Hover needs omega^2 = m g / (4 k_eta) = 3.2e6 (rad/s)^2
  per rotor, so the top speed allows ``omega^2_max`` = 1.95 x hover (:data:`W2_MAX_RATIO`).
"""

from __future__ import annotations

from torchcontain import paper

__all__ = ["VEHICLES", "W2_MAX_RATIO"]

_CF_ARM = 0.043
_CF_K_ETA, _CF_K_M = 2.3e-8, 7.8e-10

#: name -> field -> value (scalars or tuples), SI units (module docstring).
VEHICLES: dict[str, dict[str, float | tuple[float, ...]]] = {
    "paper": {
        "m": paper.MASS,
        "J": paper.INERTIA,
        "k_omega": paper.K_OMEGA,
        "l_t": paper.ARM,
        "k_tau": paper.K_TAU,
    },
    "crazyflie": {
        "m": 0.03,
        "J": (1.43e-5, 1.43e-5, 2.89e-5),
        "k_omega": _CF_K_ETA,
        "l_t": (_CF_ARM, _CF_ARM),
        "k_tau": _CF_K_M / _CF_K_ETA,
    },
}

#: Per-rotor ``omega^2_max`` over the hover ``omega^2`` where the source gives a top speed:
#: Crazyflie 2500^2 / (0.03 * 9.81 / (4 * 2.3e-8)).
W2_MAX_RATIO = {"crazyflie": 2500.0**2 / (0.03 * 9.81 / (4 * _CF_K_ETA))}
