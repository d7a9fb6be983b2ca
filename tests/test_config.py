"""Configuration errors name the file, the key and what is expected, before anything starts."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from conftest import CONFIGS, QUAD, hil
from hil_bridge import config
from hil_bridge.core.errors import ConfigError


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def quad_with(tmp_path: Path, **edits: str) -> Path:
    """The quadrotor config with lines replaced (``key=new line``) or appended."""
    text = QUAD.read_text()
    for old, new in edits.items():
        text = text.replace(old, new)
    return write(tmp_path, text)


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_config_loads(path: Path) -> None:
    cfg = config.load(path)
    assert cfg.run.ticks > 0


def expect(path: Path, key: str, fragment: str, overrides: tuple[str, ...] = ()) -> None:
    with pytest.raises(ConfigError) as info:
        config.load(path, overrides)
    err = info.value
    assert err.source == str(path)
    assert err.key == key
    assert fragment in err.expected
    assert str(path) in str(err) and key in str(err)


EDITS = {
    # case: (line in quadrotor-pid.toml, its replacement, the key named, a fragment of what is expected)
    "unknown_key": ("mass_kg = 0.486", "mass_kgs = 0.486", "plant.params.mass_kgs", "unknown key"),
    "unknown_key_in_a_nested_gain_table": ("kp = 2.25\nki = 0.1", "kp = 2.25\nkii = 0.1",
                                           "controller.params.x.kii", "unknown key"),
    "wrong_type": ("control_rate_hz = 1000", 'control_rate_hz = "fast"', "run.control_rate_hz", "an integer"),
    "wrong_list_length": ("position_m = [1.0, 0.0, 0.0]", "position_m = [1.0, 0.0]",
                          "plant.initial.position_m", "a list of 3"),
    "missing_value": ("duration_s = 20.0\n", "", "run.duration_s", "missing value"),
    "missing_model": ('model = "quadrotor"\n', "", "plant.model", "missing value"),
    "unknown_model_lists_the_known_ones": ('model = "quadrotor"', 'model = "quadcopter"', "plant.model",
                                           "quadrotor"),
    "unknown_trajectory_kind": ('kind = "helix"', 'kind = "spiral"', "controller.trajectory.kind", "helix"),
    "out_of_range_value": ("mass_kg = 0.486", "mass_kg = -1.0", "plant.params.mass_kg", "> 0"),
    "control_rate_must_divide_the_plant_rate": ("rate_hz = 1000 ", "rate_hz = 1500 ", "plant.rate_hz",
                                                "whole multiple of run.control_rate_hz"),
    "missing_plant_rate": ("rate_hz = 1000 ", "", "plant.rate_hz", "missing value: expected an integer"),
}


@pytest.mark.parametrize("case", sorted(EDITS))
def test_a_wrong_line_is_refused_naming_its_key(tmp_path: Path, case: str) -> None:
    old, new, key, fragment = EDITS[case]
    assert old in QUAD.read_text()  # the edit applies: the error comes from it
    expect(quad_with(tmp_path, **{old: new}), key, fragment)


def test_duration_must_be_whole_ticks(tmp_path: Path) -> None:
    expect(QUAD, "run.duration_s", "whole number of control ticks", ("run.duration_s=1.0005",))


def test_syntax_error_names_the_file(tmp_path: Path) -> None:
    expect(write(tmp_path, "[run\n"), "(syntax)", "valid TOML")


def test_set_overrides_a_value_and_changes_the_hash() -> None:
    base = config.load(QUAD)
    cfg = config.load(QUAD, ["plant.params.mass_kg=0.5", 'run.mode="realtime"'])
    assert cfg.plant.parts["params"].mass_kg == 0.5
    assert cfg.run.mode == "realtime"
    assert cfg.hash != base.hash


def test_set_of_a_local_key_keeps_the_hash() -> None:
    """Endpoint and CPU differ between two machines; they must not break the handshake."""
    cfg = config.load(QUAD, ['link.endpoint="tcp://127.0.0.1:7000"', "plant.cpu=0"])
    assert cfg.hash == config.load(QUAD).hash


def test_set_of_an_unknown_key_is_refused() -> None:
    expect(QUAD, "run.duratoin_s", "unknown key", ("run.duratoin_s=3",))


def test_a_partial_gain_table_keeps_the_other_defaults(tmp_path: Path) -> None:
    cfg = config.load(QUAD, ["controller.params.phi.kp=100.0"])
    gains = cfg.controller.parts["params"].phi
    assert gains.kp == 100.0 and gains.kd == 24.0  # kd from the cascade's default, not zero


def test_resolved_config_reloads_to_the_same_config(tmp_path: Path) -> None:
    import tomli_w
    cfg = config.load(QUAD)
    p = tmp_path / "resolved.toml"
    p.write_text(tomli_w.dumps(dict(cfg.resolved)))
    again = config.load(p)
    assert again.resolved == cfg.resolved and again.hash == cfg.hash
    assert tomllib.loads(p.read_text())["plant"]["params"]["motor_tau_s"] == 0.02


def test_hil_check_exits_2_and_names_file_and_key(tmp_path: Path) -> None:
    p = quad_with(tmp_path, **{"timeout_s = 2.0": "timeout_s = 0"})
    r = hil("check", str(p))
    assert r.returncode == 2
    assert f"{p}: link.timeout_s: expected a value > 0" in r.stderr


def test_hil_run_with_a_bad_config_starts_nothing(tmp_path: Path) -> None:
    p = quad_with(tmp_path, **{"rate_hz = 1000 ": "rate_hz = 999 "})
    out = tmp_path / "run"
    r = hil("run", str(p), "--out", str(out))
    assert r.returncode == 2 and "plant.rate_hz" in r.stderr
    assert not out.exists()


def test_hil_check_print_lists_every_key_with_its_default() -> None:
    r = hil("check", str(QUAD), "--print")
    assert r.returncode == 0, r.stderr
    printed = tomllib.loads(r.stdout)
    assert printed == config.load(QUAD).resolved
    assert printed["plant"]["params"]["inertia_z_kg_m2"] == 7.6566e-3  # a default the file does not set


def test_hil_check_accepts_the_default() -> None:
    r = hil("check", str(QUAD))
    assert r.returncode == 0, r.stderr
    assert "20000 ticks" in r.stdout


def _leaves(tree: dict, prefix: str = "") -> list[str]:  # type: ignore[type-arg]
    out = []
    for k, v in tree.items():
        out += _leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else [f"{prefix}{k}"]
    return out


@pytest.mark.parametrize("kind", ["helix", "step", "vtol"])
def test_every_key_is_documented_in_the_readme(kind: str) -> None:
    """Each key the loader accepts appears in the README's reference, and each one it documents
    for these sections is accepted (a misspelled or forgotten key fails here)."""
    readme = (QUAD.parent.parent / "README.md").read_text()
    cfg = config.load(QUAD, [f'controller.trajectory={{kind = "{kind}"}}'])  # the whole table replaced
    assert cfg.resolved["controller"]["trajectory"]["kind"] == kind
    _assert_documented(cfg, readme)


@pytest.mark.parametrize("name", ["sapf-sc.toml", "sapf-hc.toml", "sapf-smc.toml", "sapf-none.toml"])
def test_every_filter_key_is_documented_in_the_readme(name: str) -> None:
    _assert_documented(config.load(QUAD.parent / name), (QUAD.parent.parent / "README.md").read_text())


def _assert_documented(cfg: config.Config, readme: str) -> None:
    for key in _leaves(dict(cfg.resolved)):
        leaf, tail = key.rsplit(".", 1)[-1], ".".join(key.split(".")[-2:])
        names = (leaf, tail, key, f"*.{leaf}")
        assert any(f"`{name}`" in readme for name in names), f"{key} is not documented"


def test_every_default_meets_its_own_constraints() -> None:
    """A default a config may leave out is a value the loader would accept (plant.rate_hz used to
    default to 0 below its own minimum of 1: now it has no default)."""
    import dataclasses

    from hil_bridge.board import chains, converters, impair
    from hil_bridge.core.tables import check
    from hil_bridge.link import settings
    classes = [c for m in (config, chains, converters, impair, settings) for c in vars(m).values()
               if dataclasses.is_dataclass(c) and isinstance(c, type) and c.__module__ == m.__name__]
    assert config.PlantSection in classes and len(classes) > 10
    for cls in classes:
        for f in dataclasses.fields(cls):
            if f.default is not dataclasses.MISSING and f.metadata:
                check(f.default, f.metadata, f"{cls.__name__}.{f.name}", "(defaults)")


PANEL = '[[live.panels]]\ntitle = "height"\nsignals = ["plant.z", "controller.z_ref"]\n'
LIVE_EDITS = {
    # case: ([[live.panels]] tables appended to quadrotor-pid.toml, the key named, what is expected)
    "unknown_signal": ('[[live.panels]]\ntitle = "t"\nsignals = ["plant.z", "plant.zz"]\n',
                       "live.panels[0].signals[1]", "unknown signal 'plant.zz'"),
    "unknown_role": ('[[live.panels]]\ntitle = "t"\nsignals = ["board.z"]\n', "live.panels[0].signals[0]",
                     "ROLE plant or controller"),
    "unknown_group": ('[[live.panels]]\ntitle = "t"\nsignals = ["plant.*stat"]\n',
                      "live.panels[0].signals[0]", "*state"),
    "empty_panel": (PANEL + '[[live.panels]]\ntitle = "nothing"\nsignals = []\n', "live.panels[1].signals",
                    "at least one signal"),
    "no_signals": ('[[live.panels]]\ntitle = "t"\n', "live.panels[0].signals", "missing value"),
    "signals_not_a_list": ('[[live.panels]]\ntitle = "t"\nsignals = "plant.z"\n', "live.panels[0].signals",
                           "a list of strings"),
    "title_not_a_string": ('[[live.panels]]\ntitle = 3\nsignals = ["plant.z"]\n', "live.panels[0].title",
                           "a string"),
    "unknown_kind": (PANEL + 'kind = "pie"\n', "live.panels[0].kind", "lines, xy, thd"),
    "unknown_key": (PANEL + "colour = 1\n", "live.panels[0].colour", "unknown key"),
    "xy_needs_pairs": (PANEL.replace('"controller.z_ref"]', '"plant.x", "plant.y"]') + 'kind = "xy"\n',
                       "live.panels[0].signals", "pairs (x, y)"),
    "thd_needs_a_fundamental": (PANEL.replace('"controller.z_ref"', '"plant.x"') + 'kind = "thd"\n',
                                "live.panels[0].fundamental_hz",
                                "no plant.source.frequency_hz"),
    "thd_of_one_node": (PANEL + 'kind = "thd"\nfundamental_hz = 5.0\n', "live.panels[0].signals[1]",
                        "signals of one node"),
    "no_panels": ("[live]\npanels = []\n", "live.panels", "one or more [[live.panels]]"),
    "unknown_live_key": ("[live]\npanel = 1\n", "live.panel", "unknown key"),
}


@pytest.mark.parametrize("case", sorted(LIVE_EDITS))
def test_a_wrong_live_panel_is_refused_naming_its_key(tmp_path: Path, case: str) -> None:
    text, key, fragment = LIVE_EDITS[case]
    expect(write(tmp_path, QUAD.read_text() + "\n" + text), key, fragment)


def test_hil_check_refuses_a_wrong_panel_with_exit_2(tmp_path: Path) -> None:
    p = write(tmp_path, QUAD.read_text() + "\n" + LIVE_EDITS["unknown_signal"][0])
    r = hil("check", str(p))
    assert r.returncode == 2 and f"{p}: live.panels[0].signals[1]: expected" in r.stderr
    assert "Traceback" not in r.stderr


def test_panels_come_from_the_config_else_from_the_plant_and_never_change_the_hash(tmp_path: Path) -> None:
    sapf = config.load(CONFIGS / "sapf-sc.toml")  # no [live]: the filter's defaults, with its THD
    thd = [p for p in sapf.panels if p.kind == "thd"]
    assert [(p.signals, p.fundamental_hz, p.cycles, p.limit_pct) for p in thd] == [
        (("plant.i_s", "plant.i_L"), 50.0, 10, 5.0)]
    assert {"plant.v_s", "plant.i_s", "plant.i_L", "plant.Vc"} <= {s for p in sapf.panels for s in p.signals}
    assert "live" not in sapf.resolved  # the defaults live in one place, not in each run's config
    quad = config.load(QUAD)
    assert {p.kind for p in quad.panels} == {"lines", "xy"}
    mine = config.load(write(tmp_path, QUAD.read_text() + "\n" + PANEL))
    assert [(p.title, p.signals) for p in mine.panels] == [("height", ("plant.z", "controller.z_ref"))]
    assert mine.resolved["live"]["panels"][0]["signals"] == ["plant.z", "controller.z_ref"]
    assert mine.hash == quad.hash  # what a page shows changes nothing in the run: it replays
    import tomli_w
    again = tmp_path / "resolved.toml"
    again.write_text(tomli_w.dumps(dict(mine.resolved)))
    assert config.load(again).panels == mine.panels
