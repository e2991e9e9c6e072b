"""Scenario YAML: typed loading, clear errors."""

import pytest

from hmlfd.errors import HmlfdError
from hmlfd.world.scenario import load_scenario, scenario_from_yaml, scenario_to_yaml

from conftest import run_in_process


def test_default_scenario_loads_and_round_trips(scenario):
    assert len(scenario.station.cameras) == 3
    assert {c.rgb_port or c.depth_port for c in scenario.station.cameras} == {"rgb_left", "rgb_right", "depth"}
    again = scenario_from_yaml(scenario_to_yaml(scenario))
    assert scenario_to_yaml(again) == scenario_to_yaml(scenario)


def test_a_scenario_written_before_the_station_split_loads_the_same(tmp_path, scenario):
    """Files and datasets from before the split hold the station's keys at the top level: they
    load into the same scenario, and stay typed (a misspelt key there is still an error)."""
    from hmlfd import DEFAULT_SCENARIO

    lines = DEFAULT_SCENARIO.read_text().splitlines(keepends=True)
    start = lines.index("station:\n")
    end = next(i for i in range(start + 1, len(lines)) if lines[i][:1] not in (" ", "\n"))
    flat = "".join(lines[:start] + [line[2:] if line.startswith("  ") else line for line in lines[start + 1:end]]
                   + lines[end:])
    assert "\nplant_config:" in flat and "\nstation:" not in flat
    old = tmp_path / "unsplit.yaml"
    old.write_text(flat)
    assert scenario_to_yaml(load_scenario(old)) == scenario_to_yaml(scenario)
    old.write_text(flat.replace("gripper:\n", "gripper:\n  grip_typo: 1\n", 1))
    with pytest.raises(HmlfdError, match="grip_typo"):
        load_scenario(old)


def test_a_hierarchy_block_written_before_its_motion_block_loads_the_same(tmp_path, scenario):
    """Datasets recorded before GraspMotionConfig hold the hierarchy's grasp motion (heights,
    speed, IK limits) in the hierarchy block itself: they load into the same scenario, values
    kept, and a misspelt key there is still an error."""
    text = scenario_to_yaml(scenario)
    block = text[text.index("  motion:\n"):text.index("  stall_time:")]
    flat = text.replace(block, "".join(line[2:] + "\n" for line in block.splitlines()[1:]))
    assert "  motion:" not in flat and "\n  approach_height: 0.1\n" in flat
    assert scenario_to_yaml(scenario_from_yaml(flat)) == text
    old = tmp_path / "flat_hierarchy.yaml"
    old.write_text(flat.replace("  lift_height: 0.2\n", "  lift_height: 0.25\n"))
    assert load_scenario(old).hierarchy.motion.lift_height == 0.25
    old.write_text(flat.replace("  speed_fraction: 0.5\n", "  speed_fraction: 0.5\n  speed_typo: 1\n"))
    with pytest.raises(HmlfdError, match="speed_typo"):
        load_scenario(old)


def test_a_pick_scenario_with_a_bad_grasp_motion_is_refused(tmp_path):
    from hmlfd import DIAGRAMS_DIR
    from hmlfd.grasping.pick import load_pick_scenario

    bad = tmp_path / "pick.yaml"
    for old, new, message in (("speed_fraction: 0.5", "speed_fraction: 0.0", "pick.motion.speed_fraction must be positive"),
                              ("lift_height: 0.20", "lift_height: 0.05", "pick.motion.lift_height must exceed")):
        bad.write_text((DIAGRAMS_DIR / "pick.yaml").read_text().replace(old, new))
        with pytest.raises(HmlfdError, match=message):
            load_pick_scenario(bad)


def test_unknown_key_is_a_one_line_error(tmp_path):
    from hmlfd import DEFAULT_SCENARIO

    bad = tmp_path / "bad.yaml"
    bad.write_text(DEFAULT_SCENARIO.read_text().replace("recorder:\n", "recorder:\n  frame_rate_typo: 3\n"))
    with pytest.raises(HmlfdError) as e:
        load_scenario(bad)
    assert "frame_rate_typo" in str(e.value) and "\n" not in str(e.value)


def test_scenario_with_unknown_key_fails_the_command_cleanly(tmp_path):
    from hmlfd import DEFAULT_SCENARIO

    bad = tmp_path / "bad.yaml"
    bad.write_text(DEFAULT_SCENARIO.read_text() + "cameras_typo: []\n")
    out = tmp_path / "demos.h5"
    proc = run_in_process("record_demonstrations.py", "--num-demos", 1, "--out", out, "--scenario", bad)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "cameras_typo" in lines[0] and "Traceback" not in proc.stderr
    assert not out.exists()


def test_bad_values_are_reported(tmp_path):
    from hmlfd import DEFAULT_SCENARIO

    bad = tmp_path / "bad.yaml"
    bad.write_text(DEFAULT_SCENARIO.read_text().replace("rate_hz: 10.0", "rate_hz: -1.0"))
    with pytest.raises(HmlfdError, match="rate_hz"):
        load_scenario(bad)
    bad.write_text(DEFAULT_SCENARIO.read_text().replace("recorder:\n", "  container_shift: -0.01\nrecorder:\n"))
    with pytest.raises(HmlfdError, match="demonstrator.container_shift must be >= 0"):
        load_scenario(bad)
    bad.write_text(DEFAULT_SCENARIO.read_text().replace("joint_upper: [3.1416, 0.0,", "joint_upper: [3.1416, -4.0,"))
    with pytest.raises(HmlfdError, match="hierarchy.motion.joint_lower and joint_upper"):
        load_scenario(bad)
    for old, new, message in (("self_margin: 0.015", "self_margin: -0.01", "hierarchy.self_margin must be positive"),
                              ("task_file: tasks/task2.yaml", "task_file: tasks/missing.yaml", "task file not found")):
        bad.write_text(DEFAULT_SCENARIO.read_text().replace(old, new))
        with pytest.raises(HmlfdError, match=message):
            load_scenario(bad)
    with pytest.raises(HmlfdError, match="not found"):
        load_scenario(tmp_path / "missing.yaml")


def test_a_scenario_from_before_task_files_loads_as_task_2(tmp_path, scenario):
    """Datasets recorded before task files embed a scenario with task 2 written into it (a task
    block of cup/nut/box keys, the objects and the welded box in the directives, the box jitter
    and the cup shift in the demonstrator block): it loads as diagrams/tasks/task2.yaml, with
    the plant's directives and the teacher's values as they were."""
    from pathlib import Path

    text = (Path(__file__).parent / "data" / "scenario_before_task_files.yaml").read_text()
    assert "cup_model: cup" in text and "box_target_jitter" in text and "cup_shift: 0.03" in text
    old = scenario_from_yaml(text)
    for key in ("objects", "landmarks", "steps", "lifted_height", "held_distance", "resting_tolerance"):
        assert getattr(old.task, key) == getattr(scenario.task, key), key
    assert old.task.step_names() == scenario.task.step_names()
    assert old.demonstrator.container_shift == 0.03
    assert [d.add_model.name for d in old.station.directives if d.add_model] == ["table", "ur10", "rg2"]
    from hmlfd.world.models import station_directives

    assert len(station_directives(old)) == len(station_directives(scenario)) == 10  # the station's 6, the box and its weld, the cup, the nut
