"""Where RD-LMPC costs more than D-MPC: is D-MPC's input one that RD-LMPC's certificate covers?

Run::

    python benchmarks/certified_gap.py kbm paper                  # presets
    python benchmarks/certified_gap.py my-system.toml --any       # a config file; --any: also the kappa grid
    python benchmarks/certified_gap.py grid --duration 5

RD-LMPC runs through the in-process reference loop (``agents/reference.py``). At each of its agents' steps
(the warm-up included) a D-MPC controller of the same agent is stepped on the same observation (the same
estimate, the neighbours' estimates and plans), and its input is checked by the exact check of (*)
(``agents/certify.py``, on the ball the tick certifies on) under the tick's certificate; with ``--any``, where
that fails, under a fresh solve of eq. 20 at every ``kappa`` of ``rd_lmpc.alpha_search`` too. Prints, per
config, the counts and the median ``|u_D - u_RD|``. A D-MPC input outside every certificate is one the
certified controller may not apply: the gap between the two costs is then the price of the guarantee.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rdlmpc.agents import rdlmpc as rd
from rdlmpc.agents.dmpc import DistributedMPC
from rdlmpc.agents.reference import simulate
from rdlmpc.protocol.cachedir import cache_dir
from rdlmpc.protocol.config import RunConfig, load, preset
from rdlmpc.protocol.problemcache import DiskProblemCache


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("configs", nargs="+", help="preset names or config files (.toml)")
    ap.add_argument("--any", action="store_true", help="also try every kappa of the grid where the tick's fails")
    ap.add_argument("--duration", type=float, help="simulated seconds (default: each config's)")
    args = ap.parse_args()
    cache = DiskProblemCache(cache_dir())
    step = rd.RDLMPCController.step
    counts: dict[str, float] = {}
    du: list[float] = []
    cfg: RunConfig | None = None

    def checked(self: rd.RDLMPCController, obs):  # RD-LMPC's step, then D-MPC's input on the same observation
        d = step(self, obs)
        use = self.last
        if use is None:
            return d
        dm = getattr(self, "_gap_dmpc", None)
        if dm is None:
            dm = self._gap_dmpc = DistributedMPC(
                self.nominal, self.u_max, cfg.method_params.d_mpc, cache, M=self.M, R=self.R
            )
        u = dm.step(obs).u
        x = np.asarray(obs.x_hat, dtype=float)
        counts["ticks"] += 1
        du.append(float(np.linalg.norm(u - d.u)))
        if self.margin(use, x, u) >= 0.0:
            counts["tick"] += 1
            counts["any"] += 1
        elif args.any:
            E, _ = self.error_bounds(obs)
            for k in self.params.alpha_search:
                s = self.lmi.solve(x, k, d.certificate.beta, E)
                if s.ok and self.margin(s, x, u) >= 0.0:
                    counts["any"] += 1
                    break
        return d

    rd.RDLMPCController.step = checked
    for name in args.configs:
        counts.update(ticks=0, tick=0, any=0)
        du.clear()
        cfg = load(name) if name.endswith(".toml") else preset(name)
        if args.duration:
            cfg = cfg.replace(run={"duration": args.duration})
        t = time.perf_counter()
        tr = simulate(cfg.scenario, "rd-lmpc", cfg.method_params, problems=cache)
        n = int(counts["ticks"])
        line = (
            f"{name}: RD-LMPC cost {tr.cost():.6g}; D-MPC's input certified by the tick's certificate "
            f"{int(counts['tick'])}/{n} ({100 * counts['tick'] / max(n, 1):.1f} %)"
        )
        if args.any:
            share = 100 * counts["any"] / max(n, 1)
            line += f", by some certificate on the kappa grid {int(counts['any'])}/{n} ({share:.1f} %)"
        print(f"{line}; median |u_D - u_RD| {np.median(du):.3g}; {time.perf_counter() - t:.0f} s", flush=True)


if __name__ == "__main__":
    main()
