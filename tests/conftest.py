"""Shared fixtures: the real scenario, the real station, and one real recorded dataset (made
once per test session by the real command line, reused by the schema, plot and HTML tests)."""

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import pytest

# Two test processes share two cores: each one's torch (and the scripts it starts) would run one
# intra-op thread per core and oversubscribe them. One thread each: the suite took 191 s against
# 270 s with torch's default, one sitting after the other (6.0 against 8.5 min of CPU).
if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) > 1:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")

from hmlfd import DEFAULT_SCENARIO, REPO_ROOT  # noqa: E402 (after the thread count)
from hmlfd.world.scenario import load_scenario

SCRIPTS = REPO_ROOT / "scripts"
# Every process this session starts carries it (the xdist workers inherit the controller's), so
# that the end of the session can tell its own Ray processes from anyone else's.
SESSION_TAG = "HMLFD_TEST_SESSION"
os.environ.setdefault(SESSION_TAG, f"{os.getpid()}-{time.time_ns()}")


def tagged_processes(name: str, value: str) -> dict[int, str]:
    """pid -> command line of every live process whose environment has name=value."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/environ", "rb") as f:
                if f"{name}={value}".encode() not in f.read().split(b"\0"):
                    continue
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmdline = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
            with open(f"/proc/{entry}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":  # a zombie is gone, only not yet reaped
                    continue
        except OSError:  # ended while we looked, or not ours to read
            continue
        found[int(entry)] = cmdline
    return found


def lingering(name: str, value: str, timeout: float = 30.0, keep=lambda cmdline: True) -> dict[int, str]:
    """tagged_processes(name, value) whose command line `keep` accepts, after waiting up to
    `timeout` s for them to end (a Ray that is still stopping)."""
    deadline = time.time() + timeout
    while True:
        left = {pid: cmd for pid, cmd in tagged_processes(name, value).items() if keep(cmd)}
        if not left or time.time() >= deadline:
            return left
        time.sleep(0.5)


def _is_ray(cmdline: str) -> bool:
    return cmdline.startswith("ray::") or "/ray/" in cmdline or "raylet" in cmdline or "gcs_server" in cmdline


def pytest_sessionfinish(session, exitstatus):
    """No Ray process outlives the tests that started it (issue 15): checked once, by the
    controller, after every test process has ended."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        return
    left = lingering(SESSION_TAG, os.environ[SESSION_TAG], keep=_is_ray)
    if left:
        lines = "\n".join(f"  {pid}: {cmd[:120]}" for pid, cmd in sorted(left.items()))
        print(f"\nRay processes left behind by the tests:\n{lines}", file=sys.stderr)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def run_script(name, *args, timeout=600, check=False):
    """Runs scripts/<name> with this interpreter; returns the CompletedProcess."""
    proc = subprocess.run([sys.executable, str(SCRIPTS / name), *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=REPO_ROOT)
    if check and proc.returncode != 0:
        raise AssertionError(f"{name} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def run_in_process(name, *args) -> subprocess.CompletedProcess:
    """Runs scripts/<name>'s command in this process, as `hmlfd.cli.run` runs it (its exit
    status, its one-line error), and returns what run_script would. For the commands that refuse
    bad input before any work: a test saves the 4-7 s of a new interpreter importing Drake and
    torch. Everything the command changes of the process (argv, SIGTERM's handler, the debug
    variable) is put back."""
    import contextlib
    import importlib
    import io
    import re

    from hmlfd import cli

    module = re.search(r"^from (\S+) import cli$", (SCRIPTS / name).read_text(), re.M).group(1)
    main = importlib.import_module(module).main
    argv = [str(a) for a in args]
    saved = sys.argv, signal.getsignal(signal.SIGTERM), os.environ.get(cli.DEBUG_ENV)
    out, err = io.StringIO(), io.StringIO()
    try:
        sys.argv = [name, *argv]
        with contextlib.chdir(REPO_ROOT), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                cli.run(main, argv)
                code = 0
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.argv = saved[0]
        signal.signal(signal.SIGTERM, saved[1])
        if saved[2] is None:
            os.environ.pop(cli.DEBUG_ENV, None)
        else:
            os.environ[cli.DEBUG_ENV] = saved[2]
    return subprocess.CompletedProcess([name, *argv], code, out.getvalue(), err.getvalue())


def last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


def stop_after_first(args: list, out, what: str, timeout: float = 300.0):
    """Starts a script, SIGTERMs it once its --out JSON `out` holds one finished `what` (episodes,
    piles); returns the exit code and stderr."""
    stderr = tempfile.TemporaryFile(mode="w+")  # a pipe could fill with progress bars and block the script
    proc = subprocess.Popen([sys.executable, str(SCRIPTS / args[0]), *map(str, args[1:])], stdout=subprocess.DEVNULL,
                            stderr=stderr, text=True)
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if out.exists() and len(json.loads(out.read_text())[what]) >= 1:
                proc.send_signal(signal.SIGTERM)
                break
            time.sleep(0.05)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    stderr.seek(0)
    return proc.returncode, stderr.read()


def without_wall_times(document: dict, records: str) -> dict:
    drop = {"wall_time", "wall_s", "mean_wall_s", "interrupted", "run"}
    clean = lambda d: {k: clean(v) if isinstance(v, dict) else v for k, v in d.items() if k not in drop}
    return {**clean(document), records: [clean(r) for r in document[records]]}


def made_once(tmp_path_factory, name: str, make):
    """(folder, make(folder)) with `make` run once per test run however many pytest-xdist
    processes ask: the first makes it under a lock, the others wait for it and read its result
    (JSON). A make that failed leaves no result, so the next asker tries again."""
    import fcntl
    import shutil

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the base the workers' temporary folders share
    folder, result = root / f"shared-{name}", root / f"shared-{name}.json"
    with open(root / f"shared-{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not result.exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            result.write_text(json.dumps(make(folder)))
        return folder, json.loads(result.read_text())


@pytest.fixture(scope="session")
def scenario():
    return load_scenario(DEFAULT_SCENARIO)


@pytest.fixture(scope="session")
def recorded(tmp_path_factory):
    """One demonstration recorded by scripts/record_demonstrations.py, with its HTML."""
    def record(out):
        proc = run_script("record_demonstrations.py", "--num-demos", 1, "--seed", 3, "--out", out / "demos.h5",
                          "--html", out / "demo.html", "--json", check=True)
        return last_json(proc.stdout)

    out, summary = made_once(tmp_path_factory, "recorded", record)
    return {"dir": out, "h5": out / "demos.h5", "html": out / "demo.html", "summary": summary}


@pytest.fixture(scope="session")
def small_nut_piles():
    """The real pile diagram with 5 nuts instead of 15 (fast to settle)."""
    import dataclasses

    from hmlfd import DIAGRAMS_DIR
    from hmlfd.grasping.piles import build_pile_diagram, load_pile_scenario

    scenario = load_pile_scenario(DIAGRAMS_DIR / "piles.yaml")
    scenario = dataclasses.replace(scenario, pile=dataclasses.replace(scenario.pile, counts={"nut": 5, "cup": 3}))
    return build_pile_diagram(scenario, "nut")


@pytest.fixture(scope="session")
def tiny_nut_skill(tmp_path_factory, small_nut_piles):
    """A real (if barely trained) grasp skill: 3 small nut piles, two epochs (the library and
    the piles it was trained on)."""
    from hmlfd.grasping.generate import pile_header, pile_record
    from hmlfd.grasping.pile_dataset import append_piles
    from hmlfd.grasping.train import train_gpn

    def make(root):
        records = [pile_record(small_nut_piles, seed) for seed in (30, 31, 32)]
        append_piles(root / "piles.h5", records, pile_header(small_nut_piles, records[0]))
        train_gpn([root / "piles.h5"], root / "library" / "nut", epochs=2)

    root, _ = made_once(tmp_path_factory, "nut_skill", make)
    return root / "library", root / "piles.h5"


@pytest.fixture(scope="session")
def two_demos(recorded, tmp_path_factory):
    """Two real demonstrations, one to train and one held out: the recorded one (seed 3) and a
    second recorded from seed 4, so that the held-out figures are never training data."""
    import h5py
    import numpy as np

    def make(root):
        run_script("record_demonstrations.py", "--num-demos", 1, "--seed", 4, "--out", root / "second.h5", check=True)
        shutil.copyfile(recorded["h5"], root / "two.h5")
        with h5py.File(root / "two.h5", "a") as f, h5py.File(root / "second.h5", "r") as second:
            second.copy(second["data/demo_0"], f["data"], "demo_1")
            del f["mask"]
            f.create_dataset("mask/train", data=np.array([b"demo_0"]))
            f.create_dataset("mask/valid", data=np.array([b"demo_1"]))

    root, _ = made_once(tmp_path_factory, "two_demos", make)
    return root / "two.h5"


def tiny_recipe(base: str = "vision", **fields):
    """A recipe of learning/recipe.py (`base`) at a test's size: one encoder epoch, three LSTM
    epochs, no comparison LSTMs; `fields` override it."""
    import dataclasses

    from hmlfd.learning.recipe import RECIPES

    tiny = {"encoder_epochs": 1, "encoder_batch": 16, "sequence_epochs": 3, "sequence_batch": 2, "comparison": False}
    return dataclasses.replace(RECIPES[base], **{**tiny, **fields})


@pytest.fixture(scope="session")
def tiny_policy(two_demos, tmp_path_factory):
    """A real (if barely trained) policy bundle of the vision recipe, with its comparison LSTMs:
    one encoder epoch, three LSTM epochs."""
    from hmlfd.learning.train_policy import train_policy

    root, metrics = made_once(tmp_path_factory, "policy", lambda root: train_policy(
        [two_demos], root / "bundle", tiny_recipe(comparison=True)))
    return root / "bundle", metrics


def small_pile_scenario(folder):
    """diagrams/piles.yaml with 4 nuts and 3 cups a pile (fast to settle), written into `folder`."""
    from hmlfd import DIAGRAMS_DIR

    text = (DIAGRAMS_DIR / "piles.yaml").read_text().replace("counts: {cup: 15, nut: 40}", "counts: {cup: 3, nut: 4}")
    path = folder / "small_piles.yaml"
    path.write_text(text)
    return path


def in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def nut_place_library(skill_library, out, target=(0.45, 0.15, 0.02)):
    """A skill library of the grasp skill `skill_library` (a nut's) and hand-written place skills
    for the task 2 scene: one pick of the nut, let go at `target` in the world frame, and the
    decisions "pick 0" with nothing placed, "place 0" holding the nut, "done" once it is there.
    Returns its folder."""
    import shutil

    from hmlfd.learning.places import Place, PlaceSkills

    shutil.copytree(skill_library, out)
    place = Place("nut", "world", list(target), [0.0] * 3, grasped_at=[0.55, 0.40, 0.0], grasped_spread=[0.0] * 3,
                  settled=list(target), tolerance=[0.02, 0.02])
    PlaceSkills([place], {"cup": 0.0, "nut": 0.0}, demos=2, models={"cup": "cup", "nut": "nut", "box": "box"},
                start={"cup": [0.65, 0.0, 0.0], "nut": [0.55, 0.40, 0.0], "box": [0.6, -0.5, 0.0]},
                start_spread={"cup": 0.1, "nut": 0.05, "box": 0.0},
                decisions=[[[0], None, "pick 0"], [[0], "nut", "place 0"], [[1], None, "done"]]).save(out)
    return out


def station_with_arm_over(scenario, X_tcp, objects: dict | None = None):
    """The station alone in a diagram, the arm at the tcp pose X_tcp, the fingers open, each
    body of `objects` (name -> RigidTransform) posed. A namespace: station, context (the
    diagram's), station_context, handles, kinematics, q, and points() (the world points the
    wrist depth camera sees beyond the gripper now, as the hierarchy reads them)."""
    from types import SimpleNamespace

    import numpy as np
    from pydrake.systems.framework import DiagramBuilder

    from hmlfd.kinematics.ur10_ik import Ur10Kinematics
    from hmlfd.replay.episode import WRIST_DEPTH_PORT
    from hmlfd.replay.wrist_depth import wrist_points
    from hmlfd.world.models import task_body
    from hmlfd.world.station import build_station, set_robot_configuration, station_handles

    builder = DiagramBuilder()
    station = builder.AddSystem(build_station(scenario))
    diagram = builder.Build()
    h = station_handles(station, scenario)
    kin = Ur10Kinematics.from_plant(h.plant, h.plant.CreateDefaultContext(), h.arm, h.gripper,
                                    scenario.station.gripper.tcp_frame)
    q = kin.solve(X_tcp, scenario.station.arm.home).q
    context = diagram.CreateDefaultContext()
    station_context = station.GetMyMutableContextFromRoot(context)
    set_robot_configuration(station, station_context, scenario, q, scenario.station.gripper.max_opening)
    plant_context = h.plant.GetMyMutableContextFromRoot(context)
    for name, X in (objects or {}).items():
        h.plant.SetFreeBodyPose(plant_context, task_body(h.plant, name), X)
    camera = next(c.config for c in scenario.station.cameras if c.depth_port == WRIST_DEPTH_PORT)
    K = np.array(camera.MakeCameras()[1].core().intrinsics().intrinsic_matrix())

    def points():
        return wrist_points(station.GetOutputPort(WRIST_DEPTH_PORT).Eval(station_context),
                            station.GetOutputPort(f"{camera.name}_pose").Eval(station_context), K, X_tcp,
                            scenario.hierarchy.self_margin)

    return SimpleNamespace(station=station, context=context, station_context=station_context, handles=h,
                           kinematics=kin, q=q, camera=camera, points=points)


def hierarchy_in_a_diagram(scenario, library, X_tcp, gripper: float, controller: str = "learned"):
    """The station and the HierarchicalController of `library` in a diagram of their own, the arm
    at the tcp pose X_tcp and its fingers at `gripper`. A namespace: diagram, context, station,
    controller, handles, kinematics, q (the start joints)."""
    from types import SimpleNamespace

    from pydrake.systems.framework import DiagramBuilder

    from hmlfd.kinematics.ur10_ik import Ur10Kinematics
    from hmlfd.replay.episode import add_hierarchy
    from hmlfd.world.station import build_station, set_robot_configuration, station_handles

    builder = DiagramBuilder()
    station = builder.AddSystem(build_station(scenario))
    h = station_handles(station, scenario)
    kin = Ur10Kinematics.from_plant(h.plant, h.plant.CreateDefaultContext(), h.arm, h.gripper,
                                    scenario.station.gripper.tcp_frame)
    q = kin.solve(X_tcp, scenario.station.arm.home).q
    hierarchy = add_hierarchy(builder, station, scenario, library, controller)
    builder.Connect(hierarchy.GetOutputPort("joint_command"), station.GetInputPort("joint_command"))
    builder.Connect(hierarchy.GetOutputPort("gripper_command"), station.GetInputPort("gripper_command"))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    set_robot_configuration(station, station.GetMyMutableContextFromRoot(context), scenario, q, gripper)
    return SimpleNamespace(diagram=diagram, context=context, station=station, controller=hierarchy, handles=h,
                           kinematics=kin, q=q)


def expert_episode(scenario, seed):
    """The teacher in expert mode (as DAgger asks it) at the start of seed's episode, simulator
    initialized: (record diagram, context, simulator, station handles, plant context)."""
    from pydrake.systems.analysis import Simulator

    from hmlfd.recording.episode import build_record_diagram
    from hmlfd.world.episodes import sample_episode, set_episode_world
    from hmlfd.world.station import set_robot_at_home, station_handles

    rd = build_record_diagram(scenario, expert=True)
    context = rd.diagram.CreateDefaultContext()
    set_robot_at_home(rd.station, rd.station.GetMyMutableContextFromRoot(context), scenario)
    h = station_handles(rd.station, scenario)
    plant_context = h.plant.GetMyMutableContextFromRoot(context)
    spec = sample_episode(scenario, seed)
    set_episode_world(h.plant, plant_context, scenario.task, spec)
    rd.demonstrator.set_episode(rd.demonstrator.GetMyMutableContextFromRoot(context), spec)
    simulator = Simulator(rd.diagram, context)
    simulator.Initialize()
    return rd, context, simulator, h, plant_context


def advance_teacher_while(rd, context, simulator, keep_going, reasons, until=80.0):
    """Advances in 0.1 s ticks while keep_going(plan) holds, noting each new word of the teacher."""
    demo_context = rd.demonstrator.GetMyContextFromRoot(context)
    while context.get_time() < until and rd.demonstrator.plan(demo_context).status == 0 \
            and keep_going(rd.demonstrator.plan(demo_context)):
        simulator.AdvanceTo(context.get_time() + 0.1)
        message = rd.demonstrator.plan(demo_context).message
        if message and message not in reasons:
            reasons.append(message)
