"""Gymnasium environments of the containment task (needs the ``gym`` extra:
``pip install torchcontain[gym]``).

Importing this package registers ``torchcontain/Containment-v0``::

    import gymnasium
    import torchcontain.envs  # noqa: F401  (registers the id)

    envs = gymnasium.make_vec("torchcontain/Containment-v0", num_envs=8)  # batched worlds
    env = gymnasium.make("torchcontain/Containment-v0")  # one world

``make_vec`` builds :class:`ContainmentVectorEnv` (all worlds in one batched simulator);
``make`` builds :class:`ContainmentEnv`. Keyword arguments go to the constructors.
"""

from __future__ import annotations

try:
    import gymnasium
except ImportError as exc:  # pragma: no cover - depends on the installation
    raise ImportError("torchcontain.envs needs Gymnasium: pip install 'torchcontain[gym]'") from exc

from torchcontain.envs.containment import ContainmentVectorEnv, observation_size
from torchcontain.envs.single import ContainmentEnv

__all__ = ["ENV_ID", "ContainmentEnv", "ContainmentVectorEnv", "observation_size"]

ENV_ID = "torchcontain/Containment-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        ENV_ID,
        entry_point="torchcontain.envs.single:ContainmentEnv",
        vector_entry_point="torchcontain.envs.containment:ContainmentVectorEnv",
    )
