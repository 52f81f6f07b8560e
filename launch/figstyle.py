"""One figure style for ``rdlmpc replay --plot`` and ``rdlmpc compare``: units, grid and legend on
every axis, one colour per method, the same sizes, saved as PNG, SVG and/or PDF.

Matplotlib is used headless (``Agg``); nothing here is imported by the pure maths.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Sequence

from ..agents.methods import Method
from ..plant.system import UNDECLARED_UNIT
from .variants import RD_LMPC_PAPER

#: Figure formats :func:`save` writes (matplotlib's own backends: no extra dependency).
FORMATS = ("png", "svg", "pdf")
#: Raster resolution of PNGs [dots per inch]; vector formats ignore it.
PNG_DPI = 110

LABELS = {
    Method.RD_LMPC: "RD-LMPC",
    Method.C_MPC: "C-MPC",
    Method.D_MPC: "D-MPC",
    Method.L1: "L1 adaptive",
    RD_LMPC_PAPER: "RD-LMPC (paper)",
}
#: One colour per method in every figure (matplotlib's tab10, colour-blind-safe order).
COLOURS = {
    Method.RD_LMPC: "tab:blue",
    Method.C_MPC: "tab:orange",
    Method.D_MPC: "tab:green",
    Method.L1: "tab:red",
    RD_LMPC_PAPER: "tab:purple",
}
#: Line style per method where colour is taken by the agent (the overview).
STYLES = {Method.RD_LMPC: "-", Method.C_MPC: ":", Method.D_MPC: "--", Method.L1: "-.", RD_LMPC_PAPER: ".-"}
BOUND_STYLE = {"color": "0.35", "ls": "--", "lw": 0.9}  #: the input bounds +-u_max
ESTIMATE_STYLE = {"ls": "--", "lw": 1.0}  #: an estimate drawn over its true value

_RC = {
    "axes.grid": True,
    "grid.alpha": 0.3,
    "axes.titlesize": 10,
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "figure.titlesize": 11,
    "legend.framealpha": 0.8,
    "svg.fonttype": "none",
    "pdf.fonttype": 42,
}


def unit_text(unit: str) -> str:
    """A unit as a figure shows it: as the system declares it, or that it declares none."""
    return unit or UNDECLARED_UNIT


def label(name: str, unit: str, symbol: str | None = None) -> str:
    """An axis label with the unit the system declares (``Agent.state_units``): ``angle x_1,1 [rad]``."""
    return f"{name}{' ' + symbol if symbol else ''} [{unit_text(unit)}]"


def common_unit(units: Sequence[str]) -> str:
    """One axis for several signals: their unit if they share one, else ``see legend``."""
    distinct = set(units)
    return unit_text(distinct.pop()) if len(distinct) == 1 else "see legend"


@contextmanager
def style() -> Iterator[object]:
    """``matplotlib.pyplot`` under the shared style (headless)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with plt.rc_context(_RC):
        yield plt


def finish(fig, axes: Sequence, *, legend: bool = True) -> None:
    """Grid and legend on every axis that has labelled artists; a tight layout."""
    for ax in axes:
        ax.grid(True, alpha=_RC["grid.alpha"])
        if legend and ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best")
    fig.tight_layout()


def save(fig, base: Path, formats: Sequence[str] = ("png",)) -> list[Path]:
    """Write ``fig`` as ``base.<fmt>`` for each format; close it; the paths written."""
    import matplotlib.pyplot as plt

    out = []
    for fmt in formats:
        if fmt not in FORMATS:
            raise ValueError(f"figure format: expected one of {list(FORMATS)}, got {fmt!r}")
        path = base.with_suffix(f".{fmt}")
        fig.savefig(path, dpi=PNG_DPI if fmt == "png" else None)
        out.append(path)
    plt.close(fig)
    return out


__all__ = [
    "BOUND_STYLE",
    "COLOURS",
    "ESTIMATE_STYLE",
    "FORMATS",
    "LABELS",
    "STYLES",
    "common_unit",
    "finish",
    "label",
    "save",
    "style",
    "unit_text",
]
