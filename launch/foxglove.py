"""A Foxglove layout for a run's system: per agent, x against x-hat, u, its certificate; the deadline misses.

The recording's JSON views have stable topics (``/plant/truth``, ``/link/<i>/estimate``,
:func:`~rdlmpc.protocol.mcaplog.view_topic`), so one layout serves every run of a system:
``rdlmpc config layout [--preset P | --config F] --out layout.json``, then *Import layout* in
Foxglove and open any recording of that system. ``docs/foxglove/paper.json`` is the paper
preset's. Plots use the message's log time (simulated time in lockstep).

Panels: for each agent a plot of its true state (``/plant/truth.x``) with its prior estimate
(``/link/<i>/estimate.x_prior``), a plot of its input (``/link/<i>/control.u``) and a plot of its
certificate: the margin of (*) at the applied input, per tick (``/link/<i>/control.margin``), and
``gamma`` (``/link/<i>/certificate.gamma``, sent when the gains change); one plot of the plant's
deadline misses; the log panel on ``/log`` (the run events and the nodes' WARNING-and-above log
records). Large systems get the first :data:`MAX_AGENTS_SHOWN` agents (a layout of 64 agents' plots is
unreadable; the overview figure of ``rdlmpc replay --plot`` covers them).
"""

from __future__ import annotations

from typing import Any

from ..plant.system import System
from ..protocol.mcapview import LOG_CHANNEL_TOPIC, LOG_DEBUG

__all__ = ["layout", "MAX_AGENTS_SHOWN", "paths"]

MAX_AGENTS_SHOWN = 8


def _plot(title: str, series: list[tuple[str, str]]) -> dict[str, Any]:
    return {
        "foxglovePanelTitle": title,
        "paths": [
            {"value": v, "label": label, "enabled": True, "timestampMethod": "receiveTime"} for v, label in series
        ],
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "showLegend": True,
        "legendDisplay": "floating",
        "isSynced": True,
        "xAxisVal": "timestamp",
    }


def _tree(ids: list[Any], direction: str = "column") -> Any:
    """A balanced split tree of the panels (Foxglove's mosaic layout)."""
    if len(ids) == 1:
        return ids[0]
    half = len(ids) // 2
    other = "row" if direction == "column" else "column"
    return {
        "direction": direction,
        "first": _tree(ids[:half], other),
        "second": _tree(ids[half:], other),
        "splitPercentage": 100.0 * half / len(ids),
    }


def _with_unit(name: str, unit: str) -> str:
    """A series label with the unit the system declares (none: the bare name)."""
    return f"{name} [{unit}]" if unit else name


def _certificate_series(i: int) -> list[tuple[str, str]]:
    """Agent ``i``'s certificate plot: the margin of (*) at the applied input, which every Control carries (a
    point per tick), and ``gamma``, which only the Certificate does, sent when the gains change (a point per
    new certificate: per tick when eq. 20 is solved every step, once per agent when its first solution keeps
    certifying, as with the ``fast`` preset)."""
    return [
        (f"/link/{i}/control.margin", "margin of (*) at u (>= 0: certified)"),
        (f"/link/{i}/certificate.gamma", "gamma (when the gains change)"),
    ]


def layout(system: System) -> dict[str, Any]:
    """The layout (Foxglove's JSON) for ``system``'s recordings."""
    panels: dict[str, dict[str, Any]] = {}
    xs = system.state_slices
    rows: list[Any] = []
    for i, agent in enumerate(system.agents[:MAX_AGENTS_SHOWN]):
        names = [_with_unit(name, unit) for name, unit in zip(agent.state_names, agent.state_units)]
        state = [(f"/plant/truth.x[{xs[i].start + h}]", f"{name} true") for h, name in enumerate(names)]
        state += [(f"/link/{i}/estimate.x_prior[{h}]", f"{name} estimate") for h, name in enumerate(names)]
        ids = [f"Plot!x{i}", f"Plot!u{i}", f"Plot!g{i}"]
        panels[ids[0]] = _plot(f"{agent.name}: state, true and estimated", state)
        panels[ids[1]] = _plot(
            f"{agent.name}: input",
            [
                (f"/link/{i}/control.u[{h}]", _with_unit(name, unit))
                for h, (name, unit) in enumerate(zip(agent.input_names, agent.input_units))
            ],
        )
        panels[ids[2]] = _plot(f"{agent.name}: certificate", _certificate_series(i))
        rows.append(_tree(ids, "row"))
    panels["Plot!misses"] = _plot("deadline misses (total)", [("/plant/stats.deadline_misses_total", "misses")])
    panels["RosOut!log"] = {
        "foxglovePanelTitle": "run events and node logs",
        "topicToRender": LOG_CHANNEL_TOPIC,
        "searchTerms": [],
        "minLogLevel": LOG_DEBUG,
    }
    tail = {"direction": "row", "first": "Plot!misses", "second": "RosOut!log", "splitPercentage": 50.0}
    return {
        "configById": panels,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
        "layout": _tree([*rows, tail], "column"),
    }


def paths(lay: dict[str, Any]) -> list[str]:
    """Every message path the layout's plots read (for checking them against a recording)."""
    return [p["value"] for c in lay["configById"].values() for p in c.get("paths", [])]
