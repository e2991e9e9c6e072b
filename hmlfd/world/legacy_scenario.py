"""Scenarios as earlier versions wrote them, which the datasets recorded then embed: the station's
keys at the top level (before the station was split off), the grasp motion flat in the
hierarchy block, hierarchy options taken out since, and task 2 written into the scenario (before
task files: a `task:` block of cup/nut/box keys, the box welded and the objects added in the
station's directives, the box jitter and the cup shift in the demonstrator block). `upgraded`
reads any of them as the scenario of today; task 2 comes out as diagrams/tasks/task2.yaml says.
"""

from dataclasses import MISSING, dataclass, field, fields, make_dataclass, replace

import numpy as np
from pydrake.common.yaml import yaml_load_typed
from pydrake.math import RollPitchYaw

from hmlfd.errors import HmlfdError
from hmlfd.world.scenario import GraspMotionConfig, Scenario, StationConfig
from hmlfd.world.task import Landmark, Region, Step, Task, TaskObject


def upgraded(text: str) -> Scenario:
    text, legacy_task = _pop_block(text, "task", lambda lines: any(
        line.strip().split(":", 1)[0] in _LEGACY_TASK_KEYS for line in lines))
    text, jitter = _pop_key(text, "demonstrator", "box_target_jitter")
    text = _renamed_key(text, "demonstrator", "cup_shift", "container_shift")
    text = _drop_retired_keys(_nest_grasp_motion(text))
    if _is_unsplit(text):
        scenario = _split(yaml_load_typed(schema=_UnsplitScenario, data=text))
    else:
        scenario = yaml_load_typed(schema=Scenario, data=text)
    if legacy_task is not None:
        old = yaml_load_typed(schema=_LegacyTaskDoc, data=legacy_task).task
        scenario = _with_legacy_task2(scenario, old, 0.015 if jitter is None else float(jitter))
    return scenario


# ---- task 2 before task files ---------------------------------------------------------------
@dataclass
class _LegacyTaskConfig:
    cup_model: str = "cup"
    nut_model: str = "nut"
    box_model: str = "box"
    cup_region: Region = field(default_factory=Region)
    nut_region: Region = field(default_factory=Region)
    place_region: Region = field(default_factory=Region)
    cup_height: float = 0.10
    cup_inner_radius: float = 0.0315
    cup_outer_radius: float = 0.0375
    box_inner_half_size: float = 0.10
    box_outer_half_size: float = 0.11
    box_floor_height: float = 0.01
    upright_tolerance_deg: float = 15.0
    lifted_height: float = 0.05
    held_distance: float = 0.08
    resting_tolerance: float = 0.012


@dataclass
class _LegacyTaskDoc:
    task: _LegacyTaskConfig = field(default_factory=_LegacyTaskConfig)


_LEGACY_TASK_KEYS = {f.name for f in fields(_LegacyTaskConfig)} - {"upright_tolerance_deg", "lifted_height",
                                                                   "held_distance", "resting_tolerance"}


def _with_legacy_task2(scenario: Scenario, old: _LegacyTaskConfig, jitter: float) -> Scenario:
    """The scenario with task 2 as a Task, its objects and the box taken out of the directives
    (the task adds them), the box where its weld put it."""
    names = {old.cup_model, old.nut_model, old.box_model}
    box_xy, box_yaw, kept = [0.0, 0.0], 0.0, []
    for d in scenario.station.directives:
        if d.add_model is not None and d.add_model.name in names:
            continue
        if d.add_weld is not None and d.add_weld.child.split("::")[0] == old.box_model:
            X = d.add_weld.X_PC.GetDeterministicValue() if d.add_weld.X_PC is not None else None
            if X is not None:
                box_xy = [float(v) for v in X.translation()[:2]]
                box_yaw = float(np.degrees(RollPitchYaw(X.rotation()).yaw_angle()))
            continue
        kept.append(d)
    task = Task(
        name="task2",
        description="Task 2 of the thesis (an embedded scenario from before task files).",
        objects=[TaskObject(name="cup", model=old.cup_model, region=old.cup_region),
                 TaskObject(name="nut", model=old.nut_model, region=old.nut_region)],
        landmarks=[Landmark(name="box", model=old.box_model, xy=box_xy, yaw_deg=box_yaw)],
        steps=[Step(pick="cup"), Step(place="cup", into="box", jitter=jitter), Step(pick="nut"),
               Step(place="nut", into="cup", drop=True), Step(pick="cup"),
               Step(place="cup", onto="table", region=old.place_region)],
        lifted_height=old.lifted_height, held_distance=old.held_distance,
        resting_tolerance=old.resting_tolerance, upright_tolerance_deg=old.upright_tolerance_deg)
    return replace(scenario, station=replace(scenario.station, directives=kept), task=task,
                   task_file=scenario.task_file or "tasks/task2.yaml")


# ---- line-level edits of block-style YAML (as yaml_dump_typed writes it and our files are) ----
def _pop_block(text: str, block: str, is_legacy) -> tuple[str, str | None]:
    """(text without the top-level `block:`, that block as its own document) when is_legacy(its
    lines); else (text, None)."""
    lines, inside, start, end = text.splitlines(), False, None, None
    for i, line in enumerate(lines):
        if line[:1].isalpha():
            if inside:
                end = i
                break
            inside = line.startswith(f"{block}:")
            start = i if inside else start
    if start is None:
        return text, None
    end = len(lines) if end is None else end
    body = lines[start:end]
    if not is_legacy(body[1:]):
        return text, None
    return "\n".join(lines[:start] + lines[end:]) + "\n", "\n".join(body) + "\n"


def _block_lines(text: str, block: str):
    """(line, whether it is a direct key of top-level `block`) for every line."""
    inside = False
    for line in text.splitlines():
        if line[:1].isalpha():
            inside = line.startswith(f"{block}:")
        yield line, inside and line[:2] == "  " and line[2:3].isalpha()


def _pop_key(text: str, block: str, key: str):
    out, value = [], None
    for line, direct in _block_lines(text, block):
        k, _, v = line.strip().partition(":")
        if direct and k == key:
            value = v.strip()
            continue
        out.append(line)
    return "\n".join(out) + "\n", value


def _renamed_key(text: str, block: str, old: str, new: str) -> str:
    out = []
    for line, direct in _block_lines(text, block):
        if direct and line.strip().split(":", 1)[0] == old:
            line = line.replace(old, new, 1)
        out.append(line)
    return "\n".join(out) + "\n"


# ---- the station split off ---------------------------------------------------------------------
def _unsplit_schema():
    """The scenario as written before the station was split off: the station's fields at the top
    level, then the others."""
    def copy(f):
        default = {"default_factory": f.default_factory} if f.default is MISSING else {"default": f.default}
        return f.name, f.type, field(**default)

    others = [f for f in fields(Scenario) if f.name != "station"]
    return make_dataclass("UnsplitScenario", [copy(f) for f in (*fields(StationConfig), *others)])


_UnsplitScenario = _unsplit_schema()
_STATION_KEYS = tuple(f.name for f in fields(StationConfig))


def _split(old) -> Scenario:
    station = StationConfig(**{k: getattr(old, k) for k in _STATION_KEYS})
    return Scenario(station=station, **{f.name: getattr(old, f.name) for f in fields(Scenario) if f.name != "station"})


def _is_unsplit(text: str) -> bool:
    return any(line.split(":", 1)[0] in _STATION_KEYS for line in text.splitlines() if line[:1].isalpha())


# ---- the grasp motion nested, options retired ------------------------------------------------
_GRASP_MOTION_KEYS = tuple(f.name for f in fields(GraspMotionConfig))


def _nest_grasp_motion(text: str) -> str:
    """`text` with a flat hierarchy block's grasp-motion keys moved into `motion:`."""
    out, moved = [], []
    for line, direct in _block_lines(text + "end:\n", "hierarchy"):
        if line[:1].isalpha() and moved:  # a top-level key ends the block before it
            out += ["  motion:", *("  " + m for m in moved)]
            moved = []
        if direct and line[2:].split(":", 1)[0] in _GRASP_MOTION_KEYS:
            moved.append(line)
            continue
        out.append(line)
    return "\n".join(out[:-1]) + "\n"


# hierarchy options taken out (docs/experiments.md), with the value every run since kept: a file
# written before may still hold them at that value
_RETIRED_HIERARCHY_KEYS = {"centre_grasps": "true", "hand_back": "hold", "places": "skills"}
# hierarchy options the hierarchy now learns from the demonstrations or reads from the models'
# shape files, whatever a file written before says (each with the lines nested under it)
_LEARNED_HIERARCHY_KEYS = ("grasp_objects", "locate_rise", "locate_reach")


def _drop_retired_keys(text: str) -> str:
    out, dropping = [], False
    for line, direct in _block_lines(text, "hierarchy"):
        key, _, value = line.strip().partition(":")
        if dropping and line.startswith("    "):
            continue
        dropping = False
        if direct and key in _RETIRED_HIERARCHY_KEYS:
            if value.strip() != _RETIRED_HIERARCHY_KEYS[key]:
                raise HmlfdError(f"hierarchy.{key}: {value.strip()} is an option this version of hmlfd no longer has "
                                 "(docs/experiments.md)")
            continue
        if direct and key in _LEARNED_HIERARCHY_KEYS:
            dropping = True
            continue
        out.append(line)
    return "\n".join(out) + "\n"
