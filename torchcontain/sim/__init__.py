"""The world: vehicles, leaders, disturbances, graph, observers, integrators, the team simulator.

Imports nothing from the controller or the learner. See ``docs/conventions.md`` for units,
frames and array layouts.

* :mod:`~torchcontain.sim.params`, :mod:`~torchcontain.sim.vehicles` -- vehicle parameters
  (eq. (1)) with units; named vehicles (the paper's, a Crazyflie 2.x).
* :mod:`~torchcontain.sim.dynamics` -- follower dynamics, rotor map and limits.
* :mod:`~torchcontain.sim.leaders`, :mod:`~torchcontain.sim.disturbances`,
  :mod:`~torchcontain.sim.signals`, :mod:`~torchcontain.sim.wind` -- exogenous motion and forces.
* :mod:`~torchcontain.sim.actuators`, :mod:`~torchcontain.sim.sensors`,
  :mod:`~torchcontain.sim.links`, :mod:`~torchcontain.sim.noise` -- rotor lag, measurement noise
  and delay, packet loss, and the seeded per-world streams they draw from.
* :mod:`~torchcontain.sim.graph`, :mod:`~torchcontain.sim.topology`, :mod:`~torchcontain.sim.observer`,
  :mod:`~torchcontain.sim.hull` -- communication graph, containment observers (eq. (7)),
  the leaders' convex hull; graph generators for any team.
* :mod:`~torchcontain.sim.integrators`, :mod:`~torchcontain.sim.state`,
  :mod:`~torchcontain.sim.simulator` -- time stepping, the state and trajectory records,
  :class:`TeamSimulator`.
"""

from torchcontain.sim.graph import CommunicationGraph
from torchcontain.sim.hull import hull_distance, hull_projection
from torchcontain.sim.params import GRAVITY, QuadrotorParams
from torchcontain.sim.simulator import TeamSimulator
from torchcontain.sim.state import NonFiniteStateError, StepInfo, TeamState, Trajectory

__all__ = [
    "GRAVITY",
    "CommunicationGraph",
    "NonFiniteStateError",
    "QuadrotorParams",
    "StepInfo",
    "TeamSimulator",
    "TeamState",
    "Trajectory",
    "hull_distance",
    "hull_projection",
]
