"""The four methods by name, and the one place that builds their controllers.

The reference loop, the agent node and the central node all build controllers here, so a
method means the same thing everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..plant.model import ConfigError, DiscreteChain
from ..plant.uncertainty import NoiseSpec
from .agent import CentralAgent, LinkAgent
from .cmpc import CentralizedMPC, CMPCParams
from .compiled import ProblemCache
from .dmpc import DistributedMPC, DMPCParams
from .l1 import L1AdaptiveController, L1Params
from .rdlmpc import RDLMPCController, RDLMPCParams

METHODS = ("rd-lmpc", "c-mpc", "d-mpc", "l1")
DISTRIBUTED = ("rd-lmpc", "d-mpc", "l1")


@dataclass(frozen=True)
class MethodParams:
    """Every method's tuning; only the chosen method's part is used."""

    rd_lmpc: RDLMPCParams = field(default_factory=RDLMPCParams)
    c_mpc: CMPCParams = field(default_factory=CMPCParams)
    d_mpc: DMPCParams = field(default_factory=DMPCParams)
    l1: L1Params = field(default_factory=L1Params)
    dkf_form: str = "consistent"
    sigma0: float = 1e-4


def check_method(method: str) -> str:
    if method not in METHODS:
        raise ConfigError(f"run.method: expected one of {list(METHODS)}, got {method!r}")
    return method


def link_agent(method: str, chain: DiscreteChain, i: int, noise: NoiseSpec, params: MethodParams,
               cache: ProblemCache | None = None) -> LinkAgent:
    """Agent ``i`` of a distributed method: its DKF and its controller.

    ``cache`` shares the compiled optimisation problems between agents of the same shape (and,
    persisted, between processes: :mod:`rdlmpc.launch.problemcache`).
    """
    check_method(method)
    if method not in DISTRIBUTED:
        raise ConfigError(f"run.method: {method!r} is centralized; it has no per-link agents")
    u_max = np.array([chain.spec.u_max[i]])
    if method == "rd-lmpc":
        ctrl = RDLMPCController(chain.nominal[i], chain.vertices[i], u_max, params.rd_lmpc, cache)
    elif method == "d-mpc":
        ctrl = DistributedMPC(chain.nominal[i], u_max, params.d_mpc, cache)
    else:
        ctrl = L1AdaptiveController(chain.spec, i, chain.Ts, params.l1)
    return LinkAgent(chain, i, noise, ctrl, dkf_form=params.dkf_form, sigma0=params.sigma0)


def central_agent(chain: DiscreteChain, noise: NoiseSpec, params: MethodParams) -> CentralAgent:
    """C-MPC's controller with its centralized Kalman predictor."""
    return CentralAgent(chain, noise, CentralizedMPC(chain, params.c_mpc), sigma0=params.sigma0)
