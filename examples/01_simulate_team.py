"""A bare TeamSimulator rollout with a hand-written controller (no learning).

The paper's team (5 leaders, 4 followers, containment observers) flies 5 s while every
follower climbs 1 m and holds it with a hand-tuned PD law on thrust (a double pole at
-2 1/s: the altitude error is (1 + 2t) exp(-2t) m, 5e-4 m at 5 s) and levels its attitude.
The observers converge into the leaders' hull on their own: they only need the graph.

    python examples/01_simulate_team.py [--duration S]
"""

import argparse

import torch

from torchcontain import TeamSimulator, paper_scenario
from torchcontain.sim import GRAVITY, hull_distance
from torchcontain.sim.observer import observer_error
from torchcontain.workflow.validators import check_multiple


class HoverPD:
    """u = [thrust for hover plus a vertical PD; attitude PD to level], per follower."""

    def __init__(self, params, z_ref):
        self.p, self.z_ref = params, z_ref
        # Attitude: poles near -10 1/s per axis, J theta_ddot = b_Theta u_Theta.
        self.k_att = params.J / params.b_theta  # (n_f, 3)

    def __call__(self, t, state):
        x = state.followers  # (W, n_f, 12): p, v, Theta, Theta_dot
        z, vz = x[..., 2], x[..., 5]
        u = torch.zeros(*x.shape[:-1], 4, dtype=x.dtype)
        a_z = -4.0 * (z - self.z_ref) - 4.0 * vz
        u[..., 0] = self.p.m * (GRAVITY + a_z) / self.p.k_omega
        u[..., 1:] = -self.k_att * (100.0 * x[..., 6:9] + 20.0 * x[..., 9:12])
        return u


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=5.0, help="flight time [s]")
    args = ap.parse_args(argv)
    dt = 1e-3  # [s], RK4
    try:  # one line, not a traceback: a flight is a whole number of steps
        check_multiple("--duration", args.duration, dt, "the simulator step dt [s]")
    except ValueError as exc:
        ap.error(str(exc))

    sc = paper_scenario()
    sim = TeamSimulator(
        sc.params,
        sc.graph,
        leader_dynamics=sc.leader_dynamics,
        disturbance=None,
        observer_gain=sc.observer_gain,
        integrator="rk4",
        dt=dt,
    )
    state0 = sim.initial_state(sc.leaders0, sc.followers0, sc.observers0)
    z_ref = sc.followers0[:, 2] + 1.0
    ctrl = HoverPD(sc.params, z_ref)
    with torch.no_grad():
        traj = sim.rollout(state0, ctrl, args.duration, record_every=50)

    eps = observer_error(traj.observers[:, 0], traj.leaders[:, 0], sim.A, sim.pinning).norm(dim=-1)
    hull = hull_distance(traj.observers[:, 0, :, :3], traj.leaders[:, 0, :, :3])
    z_err = (traj.followers[-1, 0, :, 2] - z_ref).abs().max()
    print(f"flew {len(traj)} samples to t = {float(traj.t[-1]):.2f} s")
    print(
        f"observer error |eps_o| max: start {float(eps[0].max()):.3g}, end {float(eps[-1].max()):.3g}"
    )
    print(f"observers' distance to the leaders' hull at the end: {float(hull[-1].max()):.3g} m")
    print(f"followers' altitude error at the end: {float(z_err):.3g} m")
    return {
        "observer_error_end": float(eps[-1].max()),
        "hull_distance_end": float(hull[-1].max()),
        "altitude_error_end": float(z_err),
    }


if __name__ == "__main__":
    main()
