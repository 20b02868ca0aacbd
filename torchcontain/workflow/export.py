"""Portable export of a learned cascade's policies: a JSON of gains, an ONNX graph, a sidecar.

JSON format (``FORMAT = "torchcontain-policy"``, ``FORMAT_VERSION = 1``)
------------------------------------------------------------------------
One object with

``format``, ``format_version``, ``library_version``
    what wrote it;
``signals``
    :func:`signals`: the order, units and meaning of every state and input of both channels,
    the angle convention (z-y-x Euler) and the frames (the same block is the ONNX sidecar);
``channels``
    ``{"position" | "attitude": {"K": n_f x 3 x n nested lists}}``, ``u = K delta`` per follower
    (the actor's feature normalisation is folded into ``K``, so there is nothing else to apply);
``b_p_hat``
    the estimated translational input gain per follower [m/s^2 per (rad/s)^2];
``control``
    the cascade's configuration (``ExperimentConfig.control``: limits, reference, integral band).

Floats are written with Python's shortest round-trip representation, so a JSON policy flies
bit for bit the trajectory of the checkpoint it came from.

ONNX graph (:func:`export_onnx`): inputs ``delta_position (batch, n_f, n_p)`` and
``delta_attitude (batch, n_f, n_a)``, outputs ``nu_position (batch, n_f, 3)`` and
``u_attitude (batch, n_f, 3)``, float64, the batch axis dynamic; units as in :func:`signals`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import warnings
from pathlib import Path

import torch
from torch import nn

from torchcontain.control.policies import CHANNEL_STATE_SIZES, LinearPolicy

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "ExportError",
    "export_onnx",
    "load_policy_json",
    "policy_json",
    "signals",
]

FORMAT = "torchcontain-policy"
FORMAT_VERSION = 1
CHANNELS = ("position", "attitude")


class ExportError(ValueError):
    """A policy file that cannot be read, or policies that cannot be exported."""


def _states(channel: str, n: int) -> list[dict]:
    if channel == "position":
        rows = [(f"e_{a}", "m", f"p_{a} - r_{a}, r the observer's reference") for a in "xyz"]
        rows += [(f"e_dot_{a}", "m/s", f"v_{a} - r_dot_{a}") for a in "xyz"]
        rows += [(f"eta_{a}", "m s", f"integral of e_{a} (anti-windup gated)") for a in "xyz"]
    else:
        names = ("phi", "theta", "psi")
        rows = [(f"e_{a}", "rad", f"{a} - {a}_r") for a in names]
        rows += [(f"e_dot_{a}", "rad/s", f"{a}_dot - {a}_r_dot") for a in names]
        rows += [(f"eta_{a}", "rad s", f"integral of e_{a}") for a in names]
    return [{"name": a, "unit": u, "meaning": m} for a, u, m in rows[:n]]


def _inputs(channel: str) -> list[dict]:
    if channel == "position":
        return [
            {
                "name": f"nu_{a}",
                "unit": "(rad/s)^2",
                "meaning": f"virtual input u_p,{a} minus the feedforward (r_ddot + g e3)_{a} / b_p_hat",
            }
            for a in "xyz"
        ]
    return [
        {"name": f"u_{a}", "unit": "(rad/s)^2", "meaning": f"rotor command u_{a}"}
        for a in ("phi", "theta", "psi")
    ]


def signals(n_position: int, n_attitude: int) -> dict:
    """The signal contract of an exported policy: order, units, angle convention, frames."""
    return {
        "control_law": "u = K delta per follower; K[f] of shape (3, n) maps follower f's state",
        "channels": {
            "position": {
                "state": _states("position", n_position),
                "input": _inputs("position"),
            },
            "attitude": {
                "state": _states("attitude", n_attitude),
                "input": _inputs("attitude"),
            },
        },
        "angles": (
            "Theta = (phi, theta, psi): z-y-x Euler angles (roll, pitch, yaw), "
            "R_IB = Rz(psi) Ry(theta) Rx(phi)"
        ),
        "frames": (
            "positions and velocities in the inertial frame I, z up, gravity -9.81 m/s^2 e3; "
            "thrust along the body z axis, u_z R_IB e3 = u_p"
        ),
        "commands": (
            "u = [u_z, u_phi, u_theta, u_psi], sums and differences of squared rotor speeds "
            "[(rad/s)^2]: u_z = w1+w2+w3+w4, u_phi = w2-w4, u_theta = w1-w3, u_psi = w1-w2+w3-w4"
        ),
        "units": "SI: m, s, rad, (rad/s)^2 for rotor commands",
    }


def _gain(policy, channel: str) -> torch.Tensor:
    K = getattr(policy, "K", None)
    if (
        not isinstance(policy, LinearPolicy)
        or K.ndim != 3
        or K.shape[-2] != 3
        or K.shape[-1] not in CHANNEL_STATE_SIZES
    ):
        raise ExportError(
            f"{channel}: only per-follower linear policies (LinearPolicy with K of shape "
            f"(n_f, 3, 6) or (n_f, 3, 9)) export, got {type(policy).__name__}"
            + ("" if K is None else f" with K of shape {tuple(K.shape)}")
        )
    return K.detach().to("cpu", torch.float64)


def _check_b_p_hat(b: torch.Tensor, where: str = "") -> None:
    """A gain [m/s^2 per (rad/s)^2] per follower: finite and > 0, written or read."""
    if not bool(torch.isfinite(b).all() and (b > 0).all()):
        raise ExportError(f"{where}b_p_hat: expected finite values > 0, got {b.tolist()}")


def _gains(policies) -> dict:
    """Both channels' gains, checked: one team size (what a reader of the file checks)."""
    missing = [c for c in CHANNELS if c not in policies]
    if missing:
        raise ExportError(f"policies: expected the channels {CHANNELS}, missing {missing}")
    K = {c: _gain(policies[c], c) for c in CHANNELS}
    if K["position"].shape[0] != K["attitude"].shape[0]:
        raise ExportError(
            f"the channels disagree on the team size: position {K['position'].shape[0]}, "
            f"attitude {K['attitude'].shape[0]} followers"
        )
    return K


def policy_json(policies: dict, b_p_hat: torch.Tensor, control, library_version: str) -> dict:
    """The JSON object of the format above (``json.dumps`` it to write); ``control`` a
    ``ControlConfig`` or its dict."""
    K = _gains(policies)
    n_f = K["position"].shape[0]
    b = torch.as_tensor(b_p_hat, dtype=torch.float64).cpu().reshape(-1)
    if b.numel() != n_f:
        raise ExportError(f"b_p_hat: expected {n_f} followers' estimates, got {b.numel()}")
    _check_b_p_hat(b)
    if dataclasses.is_dataclass(control):
        control = dataclasses.asdict(control)
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "library_version": library_version,
        "signals": signals(K["position"].shape[-1], K["attitude"].shape[-1]),
        "channels": {c: {"K": K[c].tolist()} for c in CHANNELS},
        "b_p_hat": b.tolist(),
        "control": dict(control),
    }


def load_policy_json(path, dtype=torch.float64, device=None) -> tuple[dict, torch.Tensor, dict]:
    """``(policies, b_p_hat, control)`` of a JSON policy file: ``LinearPolicy`` per channel,
    ``b_p_hat`` (n_f,), the control configuration as a dict (``from_dict(ControlConfig, .)``
    checks it). Raises :class:`ExportError` naming the file and the problem."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise ExportError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ExportError(f"{path}: a directory, not a policy file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ExportError(f"{path}: not a JSON file ({e})") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise ExportError(f"{path}: not a torchcontain policy (format {FORMAT!r} expected)")
    if obj.get("format_version") != FORMAT_VERSION:
        raise ExportError(
            f"{path}: format_version {obj.get('format_version')!r}, this library reads "
            f"{FORMAT_VERSION}"
        )
    policies = {}
    for c in CHANNELS:
        try:
            K = torch.tensor(obj["channels"][c]["K"], dtype=dtype, device=device)
        except (KeyError, TypeError, ValueError) as e:
            raise ExportError(
                f"{path}: channels.{c}.K missing or not a numeric array ({e})"
            ) from None
        if K.ndim != 3 or K.shape[1] != 3 or K.shape[2] not in CHANNEL_STATE_SIZES:
            raise ExportError(
                f"{path}: channels.{c}.K must have shape (n_f, 3, 6) or (n_f, 3, 9), "
                f"got {tuple(K.shape)}"
            )
        try:
            policies[c] = LinearPolicy(K)
        except ValueError as e:  # NaN or Inf
            raise ExportError(f"{path}: channels.{c}.K: {e}") from None
    try:
        b = torch.tensor(obj.get("b_p_hat", []), dtype=dtype, device=device).reshape(-1)
    except (TypeError, ValueError) as e:
        raise ExportError(f"{path}: b_p_hat is not a numeric array ({e})") from None
    n_f = policies["position"].K.shape[0]
    if policies["attitude"].K.shape[0] != n_f or b.numel() != n_f:
        raise ExportError(
            f"{path}: the channels and b_p_hat disagree on the team size: position {n_f}, "
            f"attitude {policies['attitude'].K.shape[0]}, b_p_hat {b.numel()} followers"
        )
    _check_b_p_hat(b, f"{path}: ")
    return policies, b, dict(obj.get("control", {}))


class _Policies(nn.Module):
    """Both channels in one graph: ``(delta_position, delta_attitude) -> (nu, u_attitude)``."""

    def __init__(self, position: torch.Tensor, attitude: torch.Tensor):
        super().__init__()
        self.register_buffer("K_position", position)
        self.register_buffer("K_attitude", attitude)

    def forward(self, delta_position, delta_attitude):
        nu = torch.einsum("fmn,bfn->bfm", self.K_position, delta_position)
        u = torch.einsum("fmn,bfn->bfm", self.K_attitude, delta_attitude)
        return nu, u


def export_onnx(policies: dict, path) -> None:
    """Write both channels' policies as one ONNX graph (names and shapes in the module doc).

    Needs the ``export`` extra (``onnx``, ``onnxscript``); raises :class:`ExportError` when it
    is missing.
    """
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as e:
        raise ExportError(
            f"ONNX export needs the export extra: pip install -e '.[export]' ({e})"
        ) from None
    K = _gains(policies)
    module = _Policies(K["position"], K["attitude"]).eval()
    n_f = K["position"].shape[0]
    args = (
        torch.zeros(2, n_f, K["position"].shape[-1], dtype=torch.float64),
        torch.zeros(2, n_f, K["attitude"].shape[-1], dtype=torch.float64),
    )
    batch = torch.export.Dim("batch")
    # The exporter's own chatter (deprecations inside torch, a note that both inputs share
    # the batch axis, which is intended) is not the user's business.
    quiet = logging.getLogger("torch.onnx")
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", (UserWarning, FutureWarning, DeprecationWarning))
            torch.onnx.export(
                module,
                args,
                str(path),
                input_names=["delta_position", "delta_attitude"],
                output_names=["nu_position", "u_attitude"],
                dynamic_shapes=({0: batch}, {0: batch}),
                dynamo=True,
                external_data=False,
                verbose=False,
            )
    finally:
        quiet.setLevel(level)
