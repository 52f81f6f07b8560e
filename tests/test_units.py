"""Units the user declares (issue 28): ``state_units`` / ``input_units`` / ``output_units`` in the system
file and the generators' tables, carried in the recorded config, and shown by the figures, the exports,
the JSON views' channels, the live view and the Foxglove layout. Nothing is inferred from a name.

Pure tests: no network, no processes; the recording is a file written by the recorder's writer.
"""

from __future__ import annotations

import json
import tomllib
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from rdlmpc.launch import figstyle
from rdlmpc.launch.export import columns, header
from rdlmpc.launch.foxglove import layout
from rdlmpc.launch.recording import Recording, config_of
from rdlmpc.plant.system import UNDECLARED_UNIT, System
from rdlmpc.plant.validate import ConfigError
from rdlmpc.protocol.config import PRESETS, from_dict, preset
from rdlmpc.protocol.keys import link_key
from rdlmpc.protocol.mcaplog import McapRecorder
from rdlmpc.protocol.mcapread import read_run
from rdlmpc.protocol.mcapview import UNITS_KEY, view_units
from rdlmpc.protocol.messages import Measurement

#: A user's system whose input is named ``force`` in newtons: the old name table said kN.
CART = """
[system]
time = "continuous"
[[agent]]
name = "cart"
A = [[0.0, 1.0], [0.0, -0.1]]
B = [[0.0], [1.0]]
C = [[1.0, 0.0]]
u_max = [2.0]
x0 = [0.5, 0.0]
state_names = ["angle", "speed"]
input_names = ["force"]
state_units = ["m", "m/s"]
input_units = "N"
output_units = ["m"]
[[agent]]
name = "other"
A = [[0.5]]
B = [[1.0]]
u_max = [1.0]
x0 = [0.1]
state_names = ["angle"]
[[coupling]]
from = "other"
to = "cart"
A = [[0.0], [0.1]]
"""


@pytest.fixture
def cart(tmp_path: Path) -> System:
    path = tmp_path / "cart.toml"
    path.write_text(CART)
    return System.from_toml(str(path))


def test_units_are_read_per_entry_or_one_for_all(cart: System) -> None:
    a, b = cart.agents
    assert (a.state_units, a.input_units, a.output_units) == (("m", "m/s"), ("N",), ("m",))
    # not declared: empty, except the outputs of y = x (C left out), which are the states'
    assert (b.state_units, b.input_units, b.output_units) == (("",), ("",), ("",))
    assert System.from_dict(cart.to_dict()) == cart and cart.to_dict()["agent"][0]["input_units"] == ["N"]


@pytest.mark.parametrize(
    "line, error",
    [
        ('state_units = ["m"]', "agent['cart'].state_units: expected one unit string or a list of 2, got ['m']"),
        ('input_units = ["N", "N"]', "agent['cart'].input_units: expected one unit string or a list of 1"),
        ("input_units = 3", "agent['cart'].input_units: expected one unit string or a list of 1, got 3"),
        ('state_units = ["m", "m, s"]', "agent['cart'].state_units: 'm, s' is not a unit"),
        ('units = "m"', "agent[0].units: unknown key"),
    ],
)
def test_a_wrong_unit_is_one_line_naming_the_key(tmp_path: Path, line: str, error: str) -> None:
    text = CART.replace('state_units = ["m", "m/s"]\n', "").replace('input_units = "N"\n', "")
    path = tmp_path / "bad.toml"
    path.write_text(text.replace('input_names = ["force"]\n', f'input_names = ["force"]\n{line}\n', 1))
    with pytest.raises(ConfigError) as exc:
        System.from_toml(str(path))
    assert str(exc.value).startswith(error) and "\n" not in str(exc.value)


def test_every_preset_writes_its_units_in_its_file() -> None:
    """Each preset declares every unit in its TOML (its generator's table or its [[agent]]s), and
    the system it makes has those units; a generator's table takes new ones."""
    for name in PRESETS:
        if name == "fast":  # fast.toml is paper.toml's tuning only
            continue
        tables = tomllib.loads((files("rdlmpc.protocol.presets") / f"{name}.toml").read_text())
        declared = tables["agent"] if "agent" in tables else [tables[preset(name).source]]
        system = preset(name).system_spec
        for i, a in enumerate(system.agents):
            table = declared[min(i, len(declared) - 1)]
            for key in ("state_units", "input_units", "output_units"):
                written = table[key]
                assert getattr(a, key) == (
                    tuple(written) if isinstance(written, list) else (written,) * len(getattr(a, key))
                ), (name, a.name, key)
                assert all(getattr(a, key)), (name, a.name, key)
    g = preset("paper").replace(chain={"input_units": "kN m"}).system_spec
    assert g.agents[0].input_units == ("kN m",)
    with pytest.raises(ConfigError, match=r"^grid.state_units: expected one unit string or a list of 4"):
        preset("grid").replace(grid={"state_units": ["m"]})


def test_no_unit_is_inferred_from_a_name(cart: System) -> None:
    assert not hasattr(figstyle, "NAME_UNITS")
    a, b = cart.agents
    assert figstyle.label(a.input_names[0], a.input_units[0]) == "force [N]"  # not kN: the file says N
    assert figstyle.label(b.state_names[0], b.state_units[0]) == f"angle [{UNDECLARED_UNIT}]"  # not rad
    assert figstyle.common_unit(("N", "N")) == "N" and figstyle.common_unit(("N", "m")) == "see legend"


def _recording(system: System) -> Recording:
    """A two-tick recording of ``system`` (arrays only: what the export reads)."""
    cfg = from_dict({**system.to_dict(), "run": {"duration": 0.2}})
    T, nx, nu, ny = 2, system.n_states, system.n_inputs, system.n_outputs
    nan = lambda *s: np.full(s, np.nan)  # noqa: E731
    return Recording(
        config=cfg,
        run="r",
        t=np.arange(T + 1) * 0.1,
        x=np.zeros((T + 1, nx)),
        u=np.zeros((T, nu)),
        y=np.zeros((T, ny)),
        weights=np.ones((T, system.n_weights)),
        x_hat=nan(T, nx),
        certifiers=(),
        gamma=nan(T, 0),
        V=nan(T, 0),
        fallback=np.zeros((T, 0), bool),
        u_max=np.ones(nu),
        deadline_misses=np.zeros(T),
        tick_wall=np.zeros(T),
        step_time=np.zeros((T, 2)),
    )


def test_the_export_gives_each_column_its_declared_unit(cart: System) -> None:
    units = {name: unit for name, unit, _, _ in columns(_recording(cart))}
    assert units["x.cart.angle"] == "m" and units["xhat.cart.speed"] == "m/s"
    assert units["u.cart.force"] == "N" and units["y.cart.0"] == "m" and units["u.other.u1"] == ""
    assert header("u.cart.force", "N") == "u.cart.force [N]" and header("k", "") == "k"


def test_units_travel_in_the_recording_to_replay_and_the_views(cart: System, tmp_path: Path) -> None:
    """The recorded config carries the units (replay reads them back), and each view channel of a
    system-shaped array has them in its metadata, as the live view's channels do."""
    cfg = from_dict({**cart.to_dict(), "run": {"duration": 0.2}})
    run, out = "u1", tmp_path / "u.mcap"
    meta = {"rdlmpc.config": {"json": json.dumps(cfg.to_dict()), "run": run}}
    with McapRecorder(out, metadata=meta, run=run, n_links=2, flush_interval=None, fsync=False, views="live") as rec:
        msg = Measurement(run=run, k=0, link=0, y=np.array([0.5]), t=0.0)
        rec.write(link_key(run, 0, "measurement"), msg.encode(), 1)
    _, back = config_of(read_run(str(out)))
    assert back.system_spec.agents[0].state_units == ("m", "m/s") and back.system_spec == cart
    with open(out, "rb") as f:
        chans = {c.topic: c.metadata for c in make_reader(f).get_summary().channels.values()}
    view = chans["/link/0/measurement"]
    assert json.loads(view[UNITS_KEY]) == {"y": ["m"]} and view["view_of"] == link_key(run, 0, "measurement")
    units = {t: json.loads(v) for t, v in view_units(cart).items()}
    assert units["/plant/truth"]["x"] == ["m", "m/s", ""] and units["/link/0/control"] == {"u": ["N"]}
    assert units["/link/1/estimate"] == {"x_prior": [""], "innovation": [""]}


def test_the_live_view_gives_its_channels_the_units(cart: System) -> None:
    from rdlmpc.launch.live import LiveView

    made = []

    class FakeChannel:  # the SDK's Channel as LiveView calls it: what metadata it was given
        def __init__(self, topic, *, schema, message_encoding, metadata, context):
            made.append((topic, metadata))

        def log(self, data, *, log_time):
            pass

    class FakeFoxglove:
        Channel = FakeChannel

        @staticmethod
        def Schema(**kw):
            return kw

    view = LiveView(FakeFoxglove, "u1", 2, None, units=view_units(cart))
    view.publish(
        link_key("u1", 0, "measurement"), Measurement(run="u1", k=0, link=0, y=np.array([0.5]), t=0.0).encode(), 1
    )
    assert made and made[0][0] == "/link/0/measurement" and json.loads(made[0][1][UNITS_KEY]) == {"y": ["m"]}


def test_the_foxglove_layout_labels_carry_the_units(cart: System) -> None:
    labels = [p["label"] for c in layout(cart)["configById"].values() for p in c.get("paths", [])]
    assert "angle [m] true" in labels and "speed [m/s] estimate" in labels and "force [N]" in labels
    assert "angle true" in labels  # the second agent declares none: its bare name, no guess
