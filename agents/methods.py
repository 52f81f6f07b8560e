"""The four methods by name, and their tuning (:class:`MethodParams`).

Names and parameter types only, so that the configuration composes them without importing
the controllers; the one place that builds a method's controllers is :mod:`~rdlmpc.agents.build`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

from ..plant.validate import ConfigError
from .cmpc_params import CMPCParams
from .dmpc_params import DMPCParams
from .l1_params import L1Params
from .rdlmpc_params import RDLMPCParams


class Method(StrEnum):
    """The four methods. A member is the string the config holds (``Method.C_MPC == "c-mpc"``,
    same hash), so tables keyed by name and the TOML and JSON written stay as they were."""

    RD_LMPC = "rd-lmpc"
    C_MPC = "c-mpc"
    D_MPC = "d-mpc"
    L1 = "l1"

    def __repr__(self) -> str:  # error messages name the method as the config spells it
        return repr(self.value)

    @property
    def centralized(self) -> bool:
        """One controller for the whole system (``central``), not one agent per link."""
        return self is Method.C_MPC

    @property
    def certified(self) -> bool:
        """Publishes an LMI certificate per step: RD-LMPC per link, C-MPC for the whole system."""
        return self in (Method.RD_LMPC, Method.C_MPC)

    @property
    def link_certificates(self) -> bool:
        """Each link's agent publishes its own certificate (RD-LMPC)."""
        return self is Method.RD_LMPC


def certifies_inputs(method: Method, rd_lmpc: RDLMPCParams) -> bool:
    """Whether the run promises that every applied input is certified, which the verdict then holds it to:
    C-MPC (its law is the LMI's), RD-LMPC unless its applied input is left unchecked
    (``rd_lmpc.certify_input = "off"``: the paper's method as published, ``rd-lmpc-paper``, which makes no such
    claim; its certificates are still published and counted)."""
    return method.certified and not (method.link_certificates and rd_lmpc.certify_input == "off")


METHODS = tuple(m.value for m in Method)
DISTRIBUTED = tuple(m.value for m in Method if not m.centralized)


@dataclass(frozen=True)
class MethodParams:
    """Every method's tuning; only the chosen method's part is used."""

    rd_lmpc: RDLMPCParams = field(default_factory=RDLMPCParams)
    c_mpc: CMPCParams = field(default_factory=CMPCParams)
    d_mpc: DMPCParams = field(default_factory=DMPCParams)
    l1: L1Params = field(default_factory=L1Params)
    dkf_form: str = "consistent"
    sigma0: float = 1e-4


def check_method(method: str) -> Method:
    """``method`` as a :class:`Method`; a :class:`ConfigError` naming ``run.method`` if it is none."""
    if method not in METHODS:
        raise ConfigError(f"run.method: expected one of {list(METHODS)}, got {method!r}")
    return Method(method)


def iterations_of(method: Method | str, params: MethodParams) -> int:
    """Plans per sample of ``method``: ``rd_lmpc.iterations`` for RD-LMPC with a horizon, else 1."""
    if Method(method) is Method.RD_LMPC and params.rd_lmpc.horizon > 0:
        return params.rd_lmpc.iterations
    return 1
