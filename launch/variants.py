"""Named method settings for ``rdlmpc compare``: the four methods, and variants of them with their own row.

A variant is a method with some of its configuration fixed, under its own name, so that a comparison
shows it beside the method's default. The one variant:

* ``rd-lmpc-paper``: RD-LMPC as the paper publishes it. The QP's first input is applied unchecked
  (``rd_lmpc.certify_input = "off"``: the LMI certifies the law ``u = F x + K z``, not the input that
  the QP chose), and the certificate is about the estimate (``rd_lmpc.confidence = 0``: the
  estimation error is not in the certified set or in ``beta``). The default ``rd-lmpc`` certifies
  the applied input and the true state at the stated confidence.
"""

from __future__ import annotations

from ..agents.methods import METHODS, Method
from ..protocol.config import RunConfig

RD_LMPC_PAPER = "rd-lmpc-paper"
#: Variant name -> (the method it runs, the config sections it changes).
VARIANTS: dict[str, tuple[Method, dict[str, dict]]] = {
    RD_LMPC_PAPER: (Method.RD_LMPC, {"rd_lmpc": {"certify_input": "off", "confidence": 0.0}}),
}
#: What ``compare --methods`` accepts: every method, each followed by its variants (the order of the tables).
COMPARE_METHODS = tuple(n for m in METHODS for n in (m, *(v for v, (b, _) in VARIANTS.items() if b == m)))


def base_method(name: str) -> Method:
    """The method a name runs (a variant's, or the method itself)."""
    return VARIANTS[name][0] if name in VARIANTS else Method(name)


def variant_config(cfg: RunConfig, name: str) -> RunConfig:
    """``cfg`` running ``name``: its method, with the variant's settings."""
    method, changes = VARIANTS[name] if name in VARIANTS else (Method(name), {})
    return cfg.replace(run={"method": method.value}, **changes)


__all__ = ["COMPARE_METHODS", "RD_LMPC_PAPER", "VARIANTS", "base_method", "variant_config"]
