"""torchcontain: RL-based optimal containment control of quadrotor teams in PyTorch.

Implements "Optimal Containment Control of Multiple Quadrotors via Reinforcement
Learning": a vectorised simulator of quadrotor followers and nonlinear leaders,
distributed containment observers, and a cascade controller whose position and
attitude loops are learned from data by off-policy integral RL for a discounted
H-infinity zero-sum game.
"""

__version__ = "0.1.0"
