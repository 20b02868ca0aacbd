"""The controller: reference extraction, the cascade, linear policies, the H-infinity game.

* :mod:`~torchcontain.control.reference` -- the attitude reference of eq. (20) with its
  limits, and the observer-based position reference.
* :mod:`~torchcontain.control.prefilter` -- the optional smoothed attitude reference and the
  optional filtered position reference (D42).
* :mod:`~torchcontain.control.cascade` -- :class:`CascadeController` (position loop ->
  attitude reference -> attitude loop) and the hover test-stand controller.
* :mod:`~torchcontain.control.policies` -- :class:`LinearPolicy`, :class:`WorldPolicies`.
* :mod:`~torchcontain.control.game` -- the discounted game ARE (eq. (14)), ``solve_game_are``.
* :mod:`~torchcontain.control.linear` -- linear test systems for verifying the learner.
"""

from torchcontain.control.cascade import CascadeController, HoverAttitudeController
from torchcontain.control.game import (
    GameSolution,
    GammaTooSmallError,
    minimum_gamma2,
    solve_game_are,
)
from torchcontain.control.policies import LinearPolicy, WorldPolicies
from torchcontain.control.prefilter import PositionReferenceFilter, ReferencePrefilter
from torchcontain.control.reference import AttitudeReference, ObserverReference, attitude_reference

__all__ = [
    "AttitudeReference",
    "CascadeController",
    "GameSolution",
    "GammaTooSmallError",
    "HoverAttitudeController",
    "LinearPolicy",
    "ObserverReference",
    "PositionReferenceFilter",
    "ReferencePrefilter",
    "WorldPolicies",
    "attitude_reference",
    "minimum_gamma2",
    "solve_game_are",
]
