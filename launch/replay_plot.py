"""``rdlmpc replay --plot``: the figures of a recording (per agent, and an all-agents overview),
drawn from :func:`rdlmpc.launch.recording.load`'s arrays.
"""

from __future__ import annotations

import numpy as np

from .recording import Recording, load

#: Above this many agents the overview's heat map has no per-agent tick labels (they would overlap).
HEATMAP_TICK_LIMIT = 24


def plot(path: str, out_dir: str, formats: tuple[str, ...] = ("png",)) -> list[str]:
    """Figures of a recording: one per agent, and an all-agents overview.

    Per agent ``subsystem<i>`` (``i`` from 0, as in the keys ``link/<i>`` and the nodes ``agent-<i>``): each
    state, true and estimated (the agent's prior ``x(k|k-1)``);
    the applied input with its bounds ``+-u_max``; the true uncertainty (``alpha_i(t)`` for two
    vertices, else each weight); ``gamma(t)`` and ``V(t)`` of its certificates where recorded.
    ``overview``: a heat map of ``||x_i(t)||`` over agent and time, the whole ``||x(t)||``, the
    largest ``|u| / u_max``, and C-MPC's ``gamma``, ``V``. Written in each of ``formats``.
    """
    from pathlib import Path

    from . import figstyle as fs

    rec = load(path)
    cfg, system = rec.config, rec.system
    method = cfg.run.method
    t, tk = rec.t, rec.t[:-1]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    with fs.style() as plt:
        for i, a in enumerate(system.agents):
            sx = system.state_slices[i]
            cert = i if rec.certifiers and rec.certifiers[0] != "central" else None
            has_cert = cert is not None and np.isfinite(rec.gamma[:, cert]).any()
            n = a.n_x + 2 + has_cert
            fig, ax = plt.subplots(n, 1, figsize=(7, 1.9 * n + 0.6), sharex=True, squeeze=False)
            ax = ax[:, 0]
            for h, name in enumerate(a.state_names):
                ax[h].plot(t, rec.x[:, sx][:, h], color=fs.COLOURS[method], label="true")
                if np.isfinite(rec.x_hat[:, sx][:, h]).any():
                    ax[h].plot(tk, rec.x_hat[:, sx][:, h], color="k", **fs.ESTIMATE_STYLE, label="estimate x(k|k-1)")
                ax[h].set_ylabel(fs.label(name, a.state_units[h], f"$x_{{{i},{h + 1}}}$"))
            _input_and_uncertainty(fs, ax[a.n_x], ax[a.n_x + 1], rec, i)
            if has_cert:
                ac = ax[-1]
                ac.semilogy(tk, rec.gamma[:, cert], color="tab:brown", label="$\\gamma(t)$")
                ac.semilogy(tk, rec.V[:, cert], color="tab:cyan", label="$V(t) = \\gamma x'Q^{-1}x$")
                fb = np.nonzero(rec.fallback[:, cert])[0]
                if fb.size:
                    ac.plot(tk[fb], rec.gamma[fb, cert], "x", color="k", label="fallback")
                ac.set_ylabel("certificate [-]")
            ax[-1].set_xlabel("t [s]")
            fig.suptitle(f"{fs.LABELS[method]}: subsystem {i} ({a.name})")
            fs.finish(fig, ax)
            files += fs.save(fig, out / f"subsystem{i}", formats)
        files += fs.save(_overview(plt, fs, rec, _changes(path, cfg)), out / "overview", formats)
    return [str(f) for f in files]


def _changes(path: str, cfg) -> list[tuple[float, str, bool]]:
    """Plug and play: each decided change of the topology as ``(t, label, applied)`` (none for a fixed topology)."""
    if not cfg.event and all(a.present for a in cfg.system_spec.agents):
        return []
    from ..protocol.mcapread import read_run
    from ..protocol.plugplay import TopologyDecision

    decided = read_run(path).of_type(TopologyDecision)
    return [(m.k * cfg.run.Ts, f"{m.kind} {m.agent}", m.accepted) for _, _, m in decided]


def _input_and_uncertainty(fs, au, aw, rec: Recording, i: int) -> None:
    """Agent ``i``'s applied input with its bounds on ``au``, its true uncertainty on ``aw``."""
    system = rec.system
    a, su, sw = system.agents[i], system.input_slices[i], system.weight_slices[i]
    tk = rec.t[:-1]
    for h, name in enumerate(a.input_names):
        au.step(
            tk, rec.u[:, su][:, h], where="post", label=f"{name} $u_{{{i},{h + 1}}}$ [{fs.unit_text(a.input_units[h])}]"
        )
    umax = rec.u_max[su]
    for h, b in enumerate(np.unique(umax)):
        au.axhline(b, **fs.BOUND_STYLE, label="$\\pm u_{max}$" if h == 0 else None)
        au.axhline(-b, **fs.BOUND_STYLE)
    au.set_ylabel(f"input [{fs.common_unit(a.input_units)}]")
    w = rec.weights[:, sw]
    if w.shape[1] == 2:
        aw.step(tk, w[:, 1] - w[:, 0], where="post", color="tab:purple", label="$\\alpha_i(t)$ (true)")
        aw.set_ylabel("uncertainty $\\alpha$ [-]")
        aw.set_ylim(-1.05, 1.05)
    else:
        for h in range(w.shape[1]):
            aw.step(tk, w[:, h], where="post", label=f"$\\lambda_{{{h}}}$")
        aw.set_ylabel("vertex weights [-]")


def _overview(plt, fs, rec: Recording, changes: list[tuple[float, str, bool]] = ()):
    """Every agent at a glance: heat map of ``||x_i(t)||``, ``||x(t)||``, ``max |u|/u_max``, C-MPC's certificate;
    each change of the topology a vertical line (solid: applied, dotted: refused) labelled on ``||x(t)||``."""
    system, method = rec.system, rec.config.run.method
    tk, Ts = rec.t[:-1], rec.config.run.Ts
    norms = np.array([np.linalg.norm(rec.x[:, s], axis=1) for s in system.state_slices])  # (N, T + 1)
    central = bool(rec.certifiers) and rec.certifiers[0] == "central"
    n = 3 + central
    fig, ax = plt.subplots(
        n,
        1,
        figsize=(8, 2.2 * n + 1.2),
        sharex=True,
        gridspec_kw={"height_ratios": [max(2.0, system.n_agents / 8)] + [1] * (n - 1)},
    )
    im = ax[0].imshow(
        norms,
        aspect="auto",
        origin="lower",
        interpolation="nearest",
        cmap="viridis",
        extent=(rec.t[0] - Ts / 2, rec.t[-1] + Ts / 2, -0.5, system.n_agents - 0.5),
    )  # cells centred on ticks
    cb = fig.colorbar(im, ax=ax[0], pad=0.01)
    cb.set_label("$\\|x_i(t)\\|$ [state units]")
    ax[0].set_ylabel("agent")
    if system.n_agents <= HEATMAP_TICK_LIMIT:
        ax[0].set_yticks(range(system.n_agents), [a.name for a in system.agents])
    ax[0].grid(False)
    ax[1].semilogy(rec.t, np.linalg.norm(rec.x, axis=1), color=fs.COLOURS[method], label="$\\|x(t)\\|$, every agent")
    ax[1].set_ylabel("$\\|x\\|$ [state units]")
    ax[2].step(
        tk,
        np.abs(rec.u / rec.u_max).max(axis=1),
        where="post",
        color=fs.COLOURS[method],
        label="max over inputs of $|u|/u_{max}$",
    )
    ax[2].axhline(1.0, **fs.BOUND_STYLE, label="bound")
    ax[2].set_ylabel("$|u|/u_{max}$ [-]")
    ax[2].set_ylim(0, 1.1)
    if central:
        ax[3].semilogy(tk, rec.gamma[:, 0], color="tab:brown", label="$\\gamma(t)$")
        ax[3].semilogy(tk, rec.V[:, 0], color="tab:cyan", label="$V(t)$")
        ax[3].set_ylabel("certificate [-]")
    for tc, text, applied in changes:
        for a in ax:
            a.axvline(tc, color="k", lw=0.8, ls="-" if applied else ":")
        ax[1].annotate(
            text + ("" if applied else " (refused)"),
            (tc, 1.0),
            xycoords=("data", "axes fraction"),
            rotation=90,
            va="top",
            ha="right",
            fontsize=7,
        )
    ax[-1].set_xlabel("t [s]")
    fig.suptitle(f"{fs.LABELS[method]}: {system.name} of {system.n_agents} agents")
    fs.finish(fig, ax[1:])
    return fig


__all__ = ["HEATMAP_TICK_LIMIT", "plot"]
