"""The one place that builds each method's controllers.

The reference loop, the agent node, the central node, admission and the problem cache all
build controllers here, so a method means the same thing everywhere. The methods' names and
tuning are :mod:`~rdlmpc.agents.methods`.
"""

from __future__ import annotations

import numpy as np

from ..plant.discrete import DiscreteSystem
from ..plant.uncertainty import NoiseSpec
from ..plant.validate import ConfigError
from .agent import CentralAgent, LinkAgent
from .cmpc import CentralizedMPC
from .compiled import ProblemCache
from .cooperation import Neighbourhood
from .dmpc import DistributedMPC
from .l1 import L1AdaptiveController
from .methods import Method, MethodParams, check_method
from .modelerror import DEFAULT_CONFIDENCE
from .rdlmpc import RDLMPCController


def link_agent(
    method: str,
    discrete: DiscreteSystem,
    i: int,
    noise: NoiseSpec,
    params: MethodParams,
    cache: ProblemCache | None = None,
) -> LinkAgent:
    """Agent ``i`` of a distributed method: its DKF and its controller.

    The weights ``M_i``, ``R_i``, the bound ``u_max_i`` and (when given) the Lasso weight
    ``S_i`` are the system's agent's. ``cache`` shares the compiled optimisation problems
    between agents of the same shape (and, persisted, between processes:
    :mod:`rdlmpc.protocol.problemcache`).
    """
    method = check_method(method)
    if method.centralized:
        raise ConfigError(f"run.method: {method!r} is centralized; it has no per-agent controllers")
    if hasattr(discrete, "spec") and not isinstance(discrete, DiscreteSystem):
        raise ConfigError("link_agent: expected a DiscreteSystem (rdlmpc.plant.discrete.discretise)")
    agent = discrete.system.agents[i]
    u_max = np.array(agent.u_max)
    if method is Method.RD_LMPC:
        nb = None
        if params.rd_lmpc.iterations > 1 and params.rd_lmpc.horizon > 0:
            nb = Neighbourhood.build(
                i, discrete.nominal, tuple(a.M for a in discrete.system.agents), params.rd_lmpc.horizon
            )
        ctrl = RDLMPCController(
            discrete.nominal[i],
            discrete.vertices[i],
            u_max,
            params.rd_lmpc,
            cache,
            M=agent.M,
            R=agent.R,
            S=agent.S,
            neighbourhood=nb,
        )
    elif method is Method.D_MPC:
        try:
            ctrl = DistributedMPC(discrete.nominal[i], u_max, params.d_mpc, cache, M=agent.M, R=agent.R)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ConfigError(
                f"d_mpc: agent {agent.name!r}: no LQR terminal cost for its nominal model "
                f"(is it stabilisable, and (A, M) detectable?): {exc}"
            ) from None
    else:
        ctrl = L1AdaptiveController(discrete.system, i, discrete.Ts, params.l1)
    confidence = params.rd_lmpc.confidence if 0.0 < params.rd_lmpc.confidence < 1.0 else DEFAULT_CONFIDENCE
    return LinkAgent(discrete, i, noise, ctrl, dkf_form=params.dkf_form, sigma0=params.sigma0, confidence=confidence)


def central_agent(discrete: DiscreteSystem, noise: NoiseSpec, params: MethodParams) -> CentralAgent:
    """C-MPC's controller with its centralized Kalman predictor."""
    return CentralAgent(discrete, noise, CentralizedMPC(discrete, params.c_mpc), sigma0=params.sigma0)
