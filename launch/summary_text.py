"""The text ``rdlmpc replay`` prints for a :class:`~rdlmpc.launch.replay.Summary`: one line per figure,
in the order a reader checks a run (delivery, certificates, containment, timing, cost)."""

from __future__ import annotations

import numpy as np

from .containment import containment_lines
from .delivery import delivery_line
from .replay import Summary


def period_line(s: Summary, Ts: float) -> str:
    """The real-time period's median and p99. A tick lasts until the wall clock reaches the next sample, so
    its wall is the period; tick 0 is given apart, since it waits for every agent's first input (its
    decision has no earlier certificate to start from), and would otherwise be a short run's p99."""
    walls = list(s.tick_walls)
    first = ""
    if s.first_tick_wall is not None and len(walls) > 1:
        walls.remove(s.first_tick_wall)
        first = f"  (tick 0, which waits for every first input: {s.first_tick_wall * 1e3:.2f})"
    tw = np.array(walls) * 1e3
    return (
        f"tick period ms (real time, Ts = {Ts * 1e3:g}): median {np.median(tw):.2f}  "
        f"p99 {np.percentile(tw, 99):.2f}{first}"
    )


def _scheduled(s: Summary) -> str:
    """The summary's note of the inputs applied by the decision schedule (none: nothing)."""
    return f"   scheduled inputs (not misses): {s.scheduled_inputs}" if s.scheduled_inputs else ""


def format_summary(s: Summary) -> str:
    cfg = s.config
    lines = [
        f"run {s.run}: {cfg.run.method}, {cfg.system_spec.name} of {cfg.n_agents} agents, "
        f"{s.ticks}/{cfg.scenario.n_ticks} ticks, "
        f"mode {cfg.run.mode}, seed {cfg.run.seed}"
    ]
    if s.truncated:
        lines.append(f"TRUNCATED recording: recovered every complete chunk, {s.lost_bytes} bytes lost")
    lines += s.damage_lines + s.topology_lines
    raw = {k: v for k, v in sorted(s.counts.items()) if not k.startswith("/")}
    lines.append(f"channels: {len(raw)} raw (+ JSON views), messages: {sum(raw.values())}")
    for name in sorted(s.missing):
        lines.append(f"  {name:12s} missing {s.missing[name]:5d}  duplicated {s.duplicated[name]:5d}")
    if s.nodes_reporting:
        lines.append(delivery_line(s.published, s.recorded, s.lost_in_file, s.nodes_reporting, s.nodes_expected))
    elif s.damage_lines:
        lines.append(f"delivery: no node's counts in the file; {sum(s.lost_in_file.values())} messages lost in it")
    lines.append(f"deadline misses: {s.deadline_misses}   input bound violations: {s.bound_violations}{_scheduled(s)}")
    if s.deadline_misses:
        lines.append("missed inputs replaced by: " + ", ".join(f"{n} {p}" for p, n in s.missed_inputs.items()))
    if s.undecodable_by_key:
        worst = sorted(s.undecodable_by_key.items(), key=lambda kv: -kv[1])[:3]
        lines.append(
            f"undecodable samples: {sum(s.undecodable_by_key.values())} on {len(s.undecodable_by_key)} keys "
            f"(most: {', '.join(f'{k} {n}' for k, n in worst)})"
        )
    if s.node_logs or s.node_logs_dropped:
        lines.append(format_node_logs(s))
    if s.extra_copies:
        lines.append("exact copies recorded: " + ", ".join(f"{k} {n}" for k, n in sorted(s.extra_copies.items())))
    lines += certificate_lines(s)
    if s.inputs_applied:
        lines.append(format_applied(s))
    if s.inside_total:
        lines += [
            f"true state inside certified set: {100.0 * s.inside / s.inside_total:.2f} % of agent-ticks "
            f"({s.inside}/{s.inside_total}, worst x'Q^-1x {s.worst_inside:.3g})",
            *containment_lines(s),
        ]
    if s.bound_total:
        lines.append(
            f"interaction bound held: {100.0 * s.bound_held / s.bound_total:.2f} % "
            f"(true ||z(k)||^2 <= beta; {100.0 * s.bound_held_horizon / s.bound_total:.2f} % for every "
            f"tick of the horizon)"
        )
    if s.tick_walls and cfg.run.mode == "realtime":
        lines.append(period_line(s, cfg.run.Ts))
    elif s.tick_walls:
        tw = np.array(s.tick_walls) * 1e3
        lines.append(
            f"tick latency ms (y(k) out to every u(k) in, plant clock): median {np.median(tw):.2f}  "
            f"p99 {np.percentile(tw, 99):.2f}"
        )
    if s.input_latency:
        il = np.array(s.input_latency) * 1e3
        lines.append(
            f"input latency ms (first y(k) to last u(k), receipt times): median {np.median(il):.2f}  "
            f"p99 {np.percentile(il, 99):.2f}  max {il.max():.2f}"
        )
    lines.append("cost J = sum_k sum_i x_i'M_i x_i + u_i'R_i u_i (true state):")
    names = [a.name for a in cfg.system_spec.agents]
    for i, c in enumerate(s.cost_per_link):
        lines.append(f"  link {i} ({names[i]}): {c:.6f}")
    lines.append(f"  total : {s.cost:.6f}   per step: {s.cost / max(s.ticks, 1):.6f}")
    return "\n".join(lines)


def certificate_lines(s: Summary) -> list[str]:
    """``certificates: 60 (3 issued), re-checked OK 60, ...`` and, when any was refused, the first reason."""
    lines = []
    if s.certificates:
        lines.append(
            f"certificates: {s.certificates} ({s.certificates_issued} issued), re-checked OK "
            f"{s.certificates_ok}, fallbacks {s.fallbacks}, "
            f"worst relative min eigenvalue {s.worst_recheck:.2e}"
            + (
                f", not re-checkable (no vertices in metadata) {s.certificates_unchecked}"
                if s.certificates_unchecked
                else ""
            )
        )
    if s.certificates_refused:
        lines.append(f"certificate ids refused: {s.certificates_refused} (first: {s.refusals[0]})")
    return lines


def format_applied(s: Summary) -> str:
    """``applied inputs certified: A/B (qp 95; not certified: no solution 5; worst relative margin of (*) ...)``:
    B every input the plant applied, A those certified (:func:`count_applied`)."""
    kinds = ", ".join(f"{k or 'n/a'} {n}" for k, n in sorted(s.applied.items()))
    parts = [kinds or "none certified"]
    if s.uncertified:
        parts.append(
            "not certified: " + ", ".join(f"{k} {n}" for k, n in sorted(s.uncertified.items(), key=lambda kv: -kv[1]))
        )
    if np.isfinite(s.worst_margin):
        parts.append(f"worst relative margin of (*) {s.worst_margin:.2e}")
    return f"applied inputs certified: {s.inputs_certified}/{s.inputs_applied} ({'; '.join(parts)})"


def format_node_logs(s: Summary) -> str:
    """``node logs: 3 warnings, 0 errors (most: plant 2, agent-1 1)``, and the records their senders dropped."""

    def n(count: int, what: str) -> str:
        return f"{count} {what}{'' if count == 1 else 's'}"

    text = f"node logs: {n(s.node_logs.get('warning', 0), 'warning')}, {n(s.node_logs.get('error', 0), 'error')}"
    if s.node_logs.get("critical"):
        text += f", {s.node_logs['critical']} critical"
    if s.node_logs_by_node:
        worst = sorted(s.node_logs_by_node.items(), key=lambda kv: (-kv[1], kv[0]))[:3]
        text += f" (most: {', '.join(f'{k} {v}' for k, v in worst)})"
    if s.node_logs_dropped:
        text += f"; {s.node_logs_dropped} more not forwarded over their node's rate cap (they are in its log file)"
    return text
