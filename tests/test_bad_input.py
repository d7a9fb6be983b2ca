"""Bad input that used to end in a traceback (issue 12, item 7): each is refused with exit 2 and a
message naming the file, the key and what is expected; nothing is started or written."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from conftest import CONFIGS, QUAD, hil
from hil_bridge import config
from hil_bridge.analysis.compare import compare_runs
from hil_bridge.core.errors import ConfigError
from hil_bridge.core.records import Recorder
from hil_bridge.core.signals import SignalTable

MAVLINK = CONFIGS / "quadrotor-pid-mavlink.toml"
HUGE = "1" + "0" * 400  # an integer no float can hold


def profile(tmp_path: Path, body: bytes | None) -> Path:
    """A board profile file with ``body`` (None: a directory where the file should be)."""
    p = tmp_path / "board.toml"
    if body is None:
        p.mkdir()
    else:
        p.write_bytes(body)
    return p


# case: tmp_path -> (config file, overrides, the file the error names, the key, a fragment of what
# is expected). The file named is the config, or the board profile when the fault is inside it.
Case = Callable[[Path], tuple[Path, list[str], Path, str, str]]


def _not_utf8(t: Path) -> tuple[Path, list[str], Path, str, str]:
    p = t / "latin1.toml"
    p.write_bytes(QUAD.read_bytes().replace(b"# ", "# é ".encode("latin-1"), 1))
    return p, [], p, "(file)", "expected a UTF-8 TOML file"


def _profile_case(body: bytes | None, key: str, fragment: str, in_profile: bool) -> Case:
    def case(t: Path) -> tuple[Path, list[str], Path, str, str]:
        p = profile(t, body)
        return QUAD, [f'board.profile="{p}"'], p if in_profile else QUAD, key, fragment
    return case


def _set(overrides: list[str], key: str, fragment: str, path: Path = QUAD) -> Case:
    return lambda t: (path, overrides, path, key, fragment)


LOAD_CASES: dict[str, Case] = {
    "config_not_utf8": _not_utf8,
    "plant_model_that_is_no_plant": _set(['plant.model="collections:OrderedDict"'], "plant.model",
                                         "a plant model (hil_bridge.core.protocols.PlantModel)"),
    "law_that_is_no_law": _set(['controller.law="collections:OrderedDict"'], "controller.law",
                               "a control law (hil_bridge.core.protocols.ControlLaw)"),
    "profile_is_a_directory": _profile_case(None, "board.profile", "Is a directory", False),
    "profile_not_utf8": _profile_case(b"name = '\xe9'\n", "board.profile", "UTF-8", False),
    "profile_syntax_error": _profile_case(b"[adc\n", "(syntax)", "expected valid TOML", True),
    "profile_adc_not_a_table": _profile_case(b"adc = 5\n", "adc", "expected a table", True),
    "profile_converter_not_a_table": _profile_case(b"[adc]\nadc16 = 5\n", "adc.adc16", "expected a table",
                                                   True),
    "profile_name_not_a_string": _profile_case(b"name = 5\n", "name", "expected a string", True),
    "duration_beyond_the_record_budget": _set(["run.duration_s=1e12"], "run.duration_s", "record budget"),
    "duration_that_overflows_the_tick_count": _set(["run.duration_s=1e300"], "run.duration_s",
                                                   "record budget"),
    "control_rate_above_1_mhz": _set(["run.control_rate_hz=1000000000000", "plant.rate_hz=1000000000000"],
                                     "run.control_rate_hz", "<= 1000000"),
    "plant_rate_above_100_mhz": _set(["plant.rate_hz=1000000000000"], "plant.rate_hz", "<= 100000000"),
    "zmq_endpoint_of_no_known_scheme": _set(['link.endpoint="foo://bar"'], "link.endpoint",
                                            "ipc://PATH or tcp://HOST:PORT"),
    "zmq_tcp_endpoint_without_a_port": _set(['link.endpoint="tcp://127.0.0.1"'], "link.endpoint",
                                            "tcp://HOST:PORT"),
    "mavlink_with_a_plant_that_cannot_serve_px4": _set(['plant.model="quadrotor"'], "plant.model",
                                                       "px4_sample", MAVLINK),
    "mavlink_with_a_safe_up_link_it_cannot_apply": _set(['link.up.on_missing="safe"'], "link.up.on_missing",
                                                        'expected "hold" for transport = "mavlink"', MAVLINK),
    "integer_too_large_for_a_float": _set([f"plant.params.mass_kg={HUGE}"], "plant.params.mass_kg",
                                          "a finite number"),
    "run_name_with_a_nul": _set(['run.name="a\\u0000b"'], "run.name", "NUL"),
    "out_dir_with_a_nul": _set(['run.out_dir="a\\u0000b"'], "run.out_dir", "NUL"),
    "link_delay_longer_than_the_run": _set(["link.up.delay_s=1e300"], "link.up.delay_s",
                                           "at most run.duration_s"),
}


@pytest.mark.parametrize("case", sorted(LOAD_CASES))
def test_bad_input_is_a_config_error_naming_file_and_key(tmp_path: Path, case: str) -> None:
    path, overrides, named, key, fragment = LOAD_CASES[case](tmp_path)
    with pytest.raises(ConfigError) as info:
        config.load(path, overrides)
    err = info.value
    assert (err.source, err.key) == (str(named), key)
    assert fragment in err.expected, err.expected


def test_hil_check_of_a_non_utf8_file_exits_2_without_a_traceback(tmp_path: Path) -> None:
    path = _not_utf8(tmp_path)[0]
    r = hil("check", str(path))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"{path}: (file): expected a UTF-8 TOML file: byte 0xe9" in r.stderr


def _record(folder: Path, name: str) -> None:
    rec = Recorder(folder / name, SignalTable.of(("tick", "1")))
    rec.write([0.0])
    rec.close()


def _empty(t: Path) -> Path:
    (t / "empty").mkdir(exist_ok=True)
    return t / "empty"


def _plant_only(t: Path) -> Path:
    _record(t / "plant-only", "plant")
    return t / "plant-only"


def _corrupt(t: Path, header: str) -> Path:
    """A run folder whose plant record has ``header`` for its JSON header."""
    folder = t / "corrupt"
    _record(folder, "plant")
    (folder / "plant.json").write_text(header)
    return folder


NOSUCH = "no-such-run"
# case: tmp_path -> (the hil arguments, fragments of stderr, a path that must not exist afterwards)
CliCase = Callable[[Path], tuple[list[str], list[str], Path | None]]
CLI_CASES: dict[str, CliCase] = {
    **{f"{cmd}_with_an_out_that_cannot_be_made": (
        lambda t, cmd=cmd: ([cmd, str(QUAD), "--out", "/dev/null/x"],
                            [f"{QUAD}: --out: expected a folder that can be made; "
                             "/dev/null/x: Not a directory"], None))
       for cmd in ("run", "sim", "plant", "controller")},
    "sim_with_an_out_dir_that_cannot_be_made": lambda t: (
        ["sim", str(QUAD), "--set", 'run.out_dir="/dev/null"'], [f"{QUAD}: run.out_dir: expected a folder"],
        None),
    "report_of_no_folder": lambda t: (
        ["report", str(t / NOSUCH)], [f"{t / NOSUCH}: (folder): expected a run folder; it does not exist"],
        None),
    "export_of_no_folder": lambda t: (["export", str(t / NOSUCH), "--format", "csv"],
                                      [f"{t / NOSUCH}: (folder): expected a run folder"], None),
    "compare_of_no_folder": lambda t: (["compare", str(t / NOSUCH), str(t / NOSUCH)],
                                       [f"{t / NOSUCH}: (folder): expected a run folder"], None),
    "compare_exact_of_two_folders_without_records": lambda t: (
        ["compare", "--exact", str(_empty(t)), str(_empty(t))], [f"{_empty(t)}: (folder)", "no record"],
        None),
    "export_of_a_folder_that_is_not_a_run": lambda t: (
        ["export", str(_empty(t)), "--format", "csv"], [f"{_empty(t)}: (folder)", "no record"], None),
    "report_of_a_folder_with_one_record": lambda t: (
        ["report", str(_plant_only(t))], [f"{_plant_only(t)}: (folder)", "plant.json and controller.json"],
        None),
    "export_of_a_record_whose_header_is_not_json": lambda t: (
        ["export", str(_corrupt(t, "{not json")), "--format", "csv"],
        [f"{t / 'corrupt' / 'plant.json'}: expected a record header (JSON)"], None),
    "compare_of_a_record_whose_columns_are_no_list": lambda t: (
        ["compare", str(_corrupt(t, '{"columns": 5}')), str(t / "corrupt")],
        [f"{t / 'corrupt' / 'plant.json'}: columns: expected a list of strings"], None),
    "tune_with_an_out_that_cannot_be_written": lambda t: (
        ["tune", str(QUAD), "--out", "/dev/null/x.toml", "--set", "run.duration_s=0.01", "--set",
         'tune.variables={"plant.params.mass_kg"=[0.4,0.5]}', "--set", "tune.iterations=1", "--set",
         "tune.particles=2", "--set", "tune.workers=1"],
        [f"{QUAD}: --out: expected a file in a writable folder"], None),
    "table_with_an_out_that_cannot_be_made": lambda t: (
        ["table", str(QUAD), "--set", "run.duration_s=0.01", "--out", "/dev/null/x"],
        [f"{QUAD}: --out: expected a folder that can be made; /dev/null/x: Not a directory"], None),
    "plant_with_an_endpoint_of_no_known_scheme": lambda t: (
        ["plant", str(QUAD), "--endpoint", "foo://bar", "--out", str(t / "node")],
        [f"{QUAD}: --endpoint: expected ipc://PATH or tcp://HOST:PORT"], t / "node"),
    "mavlink_run_with_a_plant_that_cannot_serve_px4": lambda t: (
        ["run", str(MAVLINK), "--set", 'plant.model="quadrotor"', "--out", str(t / "run")],
        [f"{MAVLINK}: plant.model: expected a plant that serves PX4"], t / "run"),
}


@pytest.mark.parametrize("case", sorted(CLI_CASES))
def test_bad_command_line_exits_2_naming_what_is_expected(tmp_path: Path, case: str) -> None:
    args, fragments, absent = CLI_CASES[case](tmp_path)
    before = sorted(tmp_path.rglob("*"))
    r = hil(*args)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    for fragment in fragments:
        assert fragment in r.stderr, r.stderr
    assert sorted(tmp_path.rglob("*")) == before  # nothing written: no record, no export, no plot
    if absent is not None:
        assert not absent.exists()


def test_compare_of_runs_with_no_record_in_common_is_not_identical(tmp_path: Path) -> None:
    _record(tmp_path / "a", "plant")
    _record(tmp_path / "b", "controller")
    text, identical = compare_runs(tmp_path / "a", tmp_path / "b")
    assert not identical
    assert text.startswith("nothing to compare")
    r = hil("compare", "--exact", str(tmp_path / "a"), str(tmp_path / "b"))
    assert r.returncode == 1 and "nothing to compare" in r.stdout


@pytest.mark.parametrize("key,value,bound", [("tune.particles", "1001", "<= 1000"),
                                             ("tune.iterations", "100001", "<= 100000"),
                                             ("tune.workers", "1025", "<= 1024")])
def test_a_tuning_beyond_what_a_machine_holds_is_refused(key: str, value: str, bound: str) -> None:
    out = hil("check", str(QUAD), "--set", f"{key}={value}")
    assert out.returncode == 2, out.stdout
    assert f"{key}: expected a value {bound}, got {value}" in out.stderr
