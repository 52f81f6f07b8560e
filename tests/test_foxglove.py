"""The shipped Foxglove layout: up to date, and every path it plots exists in a recording's views."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from rdlmpc.launch.foxglove import MAX_AGENTS_SHOWN, layout, paths
from rdlmpc.protocol.config import preset
from rdlmpc.protocol.keys import message_type_for_key

ROOT = Path(__file__).resolve().parent.parent
PATH_RE = re.compile(r"^(?P<topic>/[a-z0-9/]+)\.(?P<field>[a-z_]+)(?:\[(?P<index>\d+)\])?$")


def test_the_shipped_layout_is_the_generated_one() -> None:
    shipped = json.loads((ROOT / "docs" / "foxglove" / "paper.json").read_text())
    assert shipped == json.loads(json.dumps(layout(preset("paper").system_spec))), (
        "regenerate: rdlmpc config layout --preset paper --out docs/foxglove/paper.json"
    )


@pytest.mark.parametrize("name", ["paper", "platoon", "grid", "ring", "kbm"])
def test_every_plotted_path_is_a_field_of_its_topics_json_view(name: str) -> None:
    system = preset(name).system_spec
    lay = layout(system)
    ps = paths(lay)
    assert ps, "a layout with nothing to plot"
    shown = min(system.n_agents, MAX_AGENTS_SHOWN)
    n_total = sum(a.n_x for a in system.agents)
    for p in ps:
        m = PATH_RE.match(p)
        assert m, p
        cls = message_type_for_key(f"rdlmpc/r1/v1{m['topic']}")
        assert cls is not None, p
        assert m["field"] in cls.json_schema(view=True)["properties"], p
        if m["index"] is not None:
            link = re.match(r"^/link/(\d+)/", m["topic"])
            size = (
                {"x": n_total}
                if link is None
                else {"x_prior": system.agents[int(link[1])].n_x, "u": system.agents[int(link[1])].n_u}
            )
            assert int(m["index"]) < size[m["field"]], p
    # x, x-hat, u and the certificate for every agent shown, and the deadline misses; the certificate's plot has a
    # series on the Control, which every tick carries (the Certificate is sent only when the gains change)
    for i in range(shown):
        assert f"/link/{i}/certificate.gamma" in ps and f"/link/{i}/control.u[0]" in ps
        assert f"/link/{i}/control.margin" in paths({"configById": {"c": lay["configById"][f"Plot!g{i}"]}})
        assert f"/link/{i}/estimate.x_prior[0]" in ps
    assert "/plant/stats.deadline_misses_total" in ps
    # every panel id is placed in the mosaic exactly once
    placed = re.findall(r'"((?:Plot|RosOut)![a-z0-9]+)"', json.dumps(lay["layout"]))
    assert sorted(placed) == sorted(lay["configById"])
