"""ArduCopter SITL flies our plant through its JSON backend (``hil ardupilot``): arm in GUIDED,
take off, hold, land; a mission. They need an ArduPilot SITL build: set ARDUPILOT_SITL_DIR to
its source tree (README, "Connecting ArduPilot")."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest
from test_ardupilot import free_instance

from conftest import CONFIGS, Processes, events

AP = CONFIGS / "ardupilot-sitl.toml"
BUILD = os.environ.get("ARDUPILOT_SITL_DIR", "")

pytestmark = pytest.mark.skipif(
    not BUILD, reason="ARDUPILOT_SITL_DIR is not set: it names an ArduPilot source tree with a SITL build "
    "(build/sitl/bin/arducopter); see the README, Connecting ArduPilot")


def fly(procs: Processes, run: Path, *args: str) -> dict[str, Any]:
    """``hil ardupilot`` to its end; its summary. No arducopter or plant is left running."""
    p = procs.start("ardupilot", str(AP), "--ardupilot", BUILD, "--out", str(run), "--instance",
                    str(free_instance()), "--set", 'link.endpoint="auto"', *args)
    code = p.wait(timeout=1200)
    out, err = p.communicate()
    assert code == 0, err[-2000:] + out[-2000:]
    started = next(e for e in events(run) if e["source"] == "launcher" and e["event"] == "started")
    for key in ("ardupilot_pid", "plant_pid"):
        with pytest.raises(ProcessLookupError):
            os.kill(int(started[key]), 0)
    summary: dict[str, Any] = json.loads((run / "summary.json").read_text())
    print(json.dumps({"realtime_factor": summary["realtime_factor"],
                      "flight": summary["ardupilot_flight"],
                      "frames": summary["link"]["frames"]}))  # the figures, with -s
    return summary


def test_arm_in_guided_take_off_hold_and_land(tmp_path: Path, procs: Processes) -> None:
    s = fly(procs, tmp_path / "run", "--fly", "hover", "--altitude", "5", "--hold", "10")
    f = s["ardupilot_flight"]
    assert f["time_to_arm_s"] > 0
    hold = f["hold"]
    assert hold["seconds"] >= 10 and hold["altitude_error_max_m"] < 0.5
    assert hold["horizontal_drift_max_m"] < 1.0
    assert abs(f["landed"]["z_m"]) < 0.05 and abs(f["landed"]["vz_m_s"]) < 0.05  # on the ground, disarmed
    assert f["landed"]["touchdown_speed_m_s"] < 1.0  # LAND's final descent (LAND_SPEED 0.5 m/s), no drop
    assert 4.5 < f["max_altitude_m"] < 6.0
    assert s["link"]["frames"]["plant"].get("foreign", 0) == 0


def test_a_mission_uploaded_over_mavlink_is_flown(tmp_path: Path, procs: Processes) -> None:
    """Take-off to 5 m, 10 m north, 10 m east, land there: the truth passes both waypoints."""
    s = fly(procs, tmp_path / "run", "--fly", "mission", "--altitude", "5")
    f = s["ardupilot_flight"]
    flight = json.loads((tmp_path / "run" / "ardupilot-flight.json").read_text())
    assert [1, 2, 3] == [n for n in flight["reached"] if n in (1, 2, 3)][:3]
    assert f["max_north_m"] > 9.0 and f["max_east_m"] > 9.0
    assert abs(f["landed"]["z_m"]) < 0.05
