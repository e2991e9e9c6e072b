"""The pick-from-pile diagram in real physics, and the evaluate_grasping command."""

from dataclasses import replace

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix

from conftest import last_json, run_in_process, run_script, stop_after_first, without_wall_times
from hmlfd import DIAGRAMS_DIR
from hmlfd.errors import HmlfdError
from hmlfd.grasping.evaluate import oracle_grasp, overhead_view, random_image_grasp
from hmlfd.grasping.generate import pile_record
from hmlfd.grasping.pick import build_pick_diagram, load_pick_scenario, pile_in_pick_world, run_pick


def _small_pick_scenario(tmp_path):
    """diagrams/pick.yaml, its piles made of 4 nuts or 3 cups (fast), as files in tmp_path."""
    piles = (DIAGRAMS_DIR / "piles.yaml").read_text().replace("counts: {cup: 15, nut: 40}", "counts: {cup: 3, nut: 4}")
    (tmp_path / "small_piles.yaml").write_text(piles)
    pick = (DIAGRAMS_DIR / "pick.yaml").read_text().replace("pile_scenario: piles.yaml", "pile_scenario: small_piles.yaml")
    assert "small_piles.yaml" in pick
    (tmp_path / "small_pick.yaml").write_text(pick)
    return tmp_path / "small_pick.yaml"


@pytest.fixture(scope="module")
def small_pick(tmp_path_factory):
    from hmlfd.grasping.piles import build_pile_diagram

    path = _small_pick_scenario(tmp_path_factory.mktemp("pick"))
    scenario, pile_scenario = load_pick_scenario(path)
    piles = build_pile_diagram(pile_scenario, "nut")
    return path, piles, build_pick_diagram(scenario, pile_scenario, "nut")


def test_oracle_pick_lifts_a_nut_and_an_empty_grasp_lifts_nothing(small_pick):
    _, piles, pd = small_pick
    pile = pile_record(piles, 7)
    assert pile["usable"].any()
    poses = pile_in_pick_world(pd, pile["poses"], piles.bin_pose)
    # the pile moved onto the pick station's bin keeps its place relative to the bin
    rel = [(pd.X_WBin.inverse() @ X).translation() for X in poses]
    assert np.allclose(rel, [(piles.bin_pose.inverse() @ RigidTransform(p[:3])).translation() for p in pile["poses"]])

    grasp = oracle_grasp(poses, pile["usable"], pile["free"], piles.grasp_points.pairs(), piles.bin_pose, pile["poses"])
    result = run_pick(pd, poses, grasp)
    assert result.success, result.message
    assert 0 <= result.lifted_object < len(poses) and pile["in_bin"][result.lifted_object]
    assert result.sim_time > pd.scenario.pick.hold_time and np.allclose(result.grasp_pose[:3, 3], grasp.translation(), atol=2e-3)

    # straight down onto an empty corner of the bin floor: the gripper closes on nothing
    occupied = np.array([X.translation()[:2] for X in poses])
    corners = [pd.X_WBin @ np.array([sx * 0.15, sy * 0.10, 0.02]) for sx in (-1, 1) for sy in (-1, 1)]
    empty = max(corners, key=lambda c: np.min(np.linalg.norm(occupied - np.ravel(c)[:2], axis=1)))
    down = RotationMatrix.MakeXRotation(np.pi)
    result = run_pick(pd, poses, RigidTransform(down, np.ravel(empty)))
    assert not result.success and result.message == "nothing lifted"


def test_unreachable_or_missing_grasp_fails_cleanly(small_pick):
    _, piles, pd = small_pick
    pile = pile_record(piles, 8)
    poses = pile_in_pick_world(pd, pile["poses"], piles.bin_pose)
    far = RigidTransform(RotationMatrix.MakeXRotation(np.pi), [3.0, 0.0, 0.05])
    result = run_pick(pd, poses, far)
    assert not result.success and "unreachable" in result.message
    result = run_pick(pd, poses, far, score=0.0)
    assert not result.success and result.message == "no grasp proposed"
    with pytest.raises(HmlfdError, match="give a grasp exactly when"):
        run_pick(pd, poses)


def test_image_only_baseline_follows_the_depth_image_not_the_poses(small_pick):
    import inspect

    _, piles, pd = small_pick
    assert not {"poses", "pile", "in_bin"} & set(inspect.signature(random_image_grasp).parameters)
    pile = pile_record(piles, 7)
    poses = pile_in_pick_world(pd, pile["poses"], piles.bin_pose)
    depth, X_WC, K = overhead_view(pd, poses)
    args = (X_WC, K, pd.X_WBin, pd.pile_scenario.bin_inner_half_size, pd.pile_scenario.bin_floor_height, 0.008)
    kept = [X.translation() for X, inside in zip(poses, pile["in_bin"]) if inside]
    for seed in range(5):  # on the pile: over a nut, the tcp 8 mm under the heap's surface there
        grasp = random_image_grasp(depth, *args, seed).translation()
        assert min(np.linalg.norm(p[:2] - grasp[:2]) for p in kept) < 0.03
        assert pd.X_WBin.translation()[2] < grasp[2] < max(p[2] for p in kept) + 0.02
    assert random_image_grasp(depth, *args, 3).IsExactlyEqualTo(random_image_grasp(depth, *args, 3))
    # the same camera over the bin with every nut taken away: nothing to grasp
    empty, _, _ = overhead_view(pd, [RigidTransform([3.0 * k, 5.0, -5.0]) for k in range(len(poses))])
    assert random_image_grasp(empty, *args, 0) is None
    # a heap painted into the empty bin's image, where no nut is: the grasp goes there
    painted = empty.copy()
    painted[60:68, 60:68] -= 0.03  # 3 cm nearer the camera than the floor
    grasp = random_image_grasp(painted, *args, 0).translation()
    p_C = np.linalg.inv(X_WC) @ np.append(grasp + [0.0, 0.0, 0.008], 1.0)
    u, v = (K @ p_C[:3])[:2] / p_C[2]
    assert 59.5 <= u <= 68.5 and 59.5 <= v <= 68.5


def test_a_pile_of_cups_gets_a_pick_diagram(tmp_path):
    """Several cups in the station (a pile): no single 'cup' body for the task's object poses."""
    from hmlfd.grasping.piles import build_pile_diagram

    scenario, pile_scenario = load_pick_scenario(_small_pick_scenario(tmp_path))
    pd = build_pick_diagram(scenario, pile_scenario, "cup")
    assert len(pd.objects) == 3 and not pd.station.HasOutputPort("object_poses")
    piles = build_pile_diagram(pile_scenario, "cup")
    depth, _, _ = overhead_view(pd, pile_in_pick_world(pd, pile_record(piles, 3)["poses"], piles.bin_pose))
    assert np.isfinite(depth).all() and depth.min() < 0.70  # a cup stands out of the bin floor (0.74 m away)


def test_the_fingers_stop_at_a_cups_wall_and_lift_it():
    """Held-out dense pile 900001: the oracle grips an upright cup on the bin floor across its
    rim. At the RG2's full 40 N a finger squeezed 9 mm into the 6 mm wall at 5 ms, went through
    and closed on nothing; diagrams/pick.yaml's lower grip force for cups stops the fingers at the
    wall, and the cup comes up."""
    from hmlfd.grasping.piles import build_pile_diagram

    scenario, pile_scenario = load_pick_scenario()
    piles = build_pile_diagram(pile_scenario, "cup")
    pd = build_pick_diagram(scenario, pile_scenario, "cup")
    assert [a.effort_limit() for a in _finger_actuators(pd)] == [scenario.pick.grip_force["cup"]] * 2
    pile = pile_record(piles, 900001)
    poses = pile_in_pick_world(pd, pile["poses"], piles.bin_pose)
    grasp = oracle_grasp(poses, pile["usable"], pile["free"], piles.grasp_points.pairs(), piles.bin_pose, pile["poses"])
    target = min(range(len(poses)), key=lambda k: np.linalg.norm(poses[k].translation()[:2] - grasp.translation()[:2]))
    upright = poses[target].rotation().matrix()[2, 2] > np.cos(np.radians(5))
    assert upright and (pd.X_WBin.inverse() @ poses[target]).translation()[2] < pile_scenario.bin_floor_height + 0.002
    result = run_pick(pd, poses, grasp)
    assert result.success, result.message
    assert result.lifted_object == target


def _finger_actuators(pd):
    plant = pd.station.GetSubsystemByName("plant")
    rg2 = plant.GetModelInstanceByName("rg2")
    return [plant.get_joint_actuator(i) for i in plant.GetJointActuatorIndices(rg2)]


def test_grip_force_is_per_object_and_checked(small_pick):
    path, _, nut_pd = small_pick
    scenario, pile_scenario = load_pick_scenario(path)
    assert "nut" not in scenario.pick.grip_force  # nuts keep the model's 40 N
    assert [a.effort_limit() for a in _finger_actuators(nut_pd)] == [40.0, 40.0]
    bad = path.parent / "bad_force.yaml"  # beside the small pile scenario it names
    bad.write_text(path.read_text().replace("grip_force: {cup:", "grip_force: {bolt: 10, cup:"))
    with pytest.raises(HmlfdError, match="grip_force names bolt"):
        load_pick_scenario(bad)
    too_strong = replace(scenario, pick=replace(scenario.pick, grip_force={"nut": 80.0}))
    with pytest.raises(HmlfdError, match="station.gripper.force 80.0 N"):
        build_pick_diagram(too_strong, pile_scenario, "nut")


def test_evaluate_grasping_command(tmp_path, tiny_nut_skill):
    library, _ = tiny_nut_skill
    scenario = _small_pick_scenario(tmp_path)
    proc = run_script("evaluate_grasping.py", "--object", "nut", "--skill", library, "--num-piles", 1, "--seed", 900000,
                      "--scenario", scenario, "--html", tmp_path / "pick.html", "--json", check=True)
    summary = last_json(proc.stdout)
    assert summary["n"] == 1 and summary["success_rate"] == summary["methods"]["gpn"]["successes"]  # of 1 pile
    assert set(summary["baselines"]) == {"random_image", "random_object", "oracle"}
    for method in ("gpn", "random_image", "random_object", "oracle"):
        s = summary["methods"][method]
        assert s["successes"] + sum(s["failures"].values()) == 1
        assert summary["baselines"].get(method, summary["success_rate"]) == s["success_rate"]
    assert summary["piles"][0]["seed"] == 900000 and "gpn" in proc.stdout
    html = (tmp_path / "pick.html").read_text()
    assert len(html) > 100_000 and "meshcat" in html.lower()

    # the learning curve from this run's result, which says how many piles its skill trained on
    import json

    assert summary["skill_train_piles"] == 2  # the tiny skill: 3 piles, 1 of them for validation
    result = tmp_path / "result.json"
    result.write_text(json.dumps(summary))
    older = tmp_path / "older.json"
    older.write_text(json.dumps({k: v for k, v in summary.items() if k != "skill_train_piles"}))
    curve = tmp_path / "curve.png"
    proc = run_in_process("plot_grasp_curve.py", "--result", result, "--result", f"20={older}", "--result",
                          f"other recipe:{result}", "--out", curve, "--json")
    assert proc.returncode == 0, proc.stderr
    points = last_json(proc.stdout)["points"]
    assert [(pt["series"], pt["train_piles"]) for pt in points] == [("gpn", 2), ("gpn", 20), ("other recipe", 2)]
    assert points[0]["gpn"] == summary["methods"]["gpn"]["successes"]
    assert curve.read_bytes()[:4] == b"\x89PNG"
    for args, expect in (((older,), "does not say how many piles"), ((tmp_path / "nowhere.json",), "no such file"),
                         ((f"x={result}",), "PILES must be a positive whole number"), ((curve,), "is not JSON"),
                         ((tmp_path,), "Is a directory")):
        bad = run_in_process("plot_grasp_curve.py", *[a for r in args for a in ("--result", r)], "--out", tmp_path / "c.png")
        assert bad.returncode == 2 and expect in bad.stderr and "Traceback" not in bad.stderr, bad.stderr


def test_evaluate_grasping_bad_input(tmp_path, tiny_nut_skill):
    library, _ = tiny_nut_skill

    def fails(*args, expect):
        proc = run_in_process("evaluate_grasping.py", *map(str, args))
        assert proc.returncode == 2 and expect in proc.stderr and "Traceback" not in proc.stderr, proc.stderr

    fails("--object", "bolt", "--skill", library, expect="unknown object 'bolt'")
    fails("--object", "nut", "--skill", tmp_path / "nowhere", expect="no grasp skill for 'nut'")
    mismatched = tmp_path / "library"
    (mismatched / "cup").mkdir(parents=True)
    (mismatched / "cup" / "gpn.pt").write_bytes((library / "nut" / "gpn.pt").read_bytes())
    fails("--object", "cup", "--skill", mismatched, expect="is the grasp skill for 'nut', not 'cup'")
    (mismatched / "nut").mkdir()
    (mismatched / "nut" / "gpn.pt").write_bytes(b"not a checkpoint")
    fails("--object", "nut", "--skill", mismatched, expect="gpn.pt")
    corrupt = tmp_path / "piles.h5"
    corrupt.write_bytes(b"\x89HDF\r\n garbage")
    fails("--object", "nut", "--skill", library, "--piles", corrupt, expect="not a readable HDF5 pile dataset")
    fails("--object", "nut", "--skill", library, "--methods", "gpn,psychic", expect="--methods")
    fails("--object", "nut", "--skill", library, "--methods", "random", expect="random is now called random_object")
    fails("--object", "nut", "--methods", "gpn,oracle", expect="--skill is needed for the gpn method")
    fails("--object", "nut", "--skill", library, "--num-piles", 0, expect="--num-piles")


def test_evaluate_grasping_resumes_a_stopped_run(tmp_path, tiny_nut_skill):
    import json

    library, _ = tiny_nut_skill
    common = ["--object", "nut", "--skill", library, "--num-piles", 2, "--seed", 900010, "--methods", "oracle",
              "--scenario", _small_pick_scenario(tmp_path)]
    whole = tmp_path / "whole.json"
    run_script("evaluate_grasping.py", *common, "--out", whole, check=True)
    stopped = tmp_path / "stopped.json"
    _, stderr = stop_after_first(["evaluate_grasping.py", *common, "--out", stopped], stopped, "piles")
    part = json.loads(stopped.read_text())
    assert part["complete"] is False and len(part["piles"]) == 1, stderr
    proc = run_script("evaluate_grasping.py", *common, "--resume", stopped, "--json", check=True)
    assert "1 of 2 piles already finished" in proc.stdout
    resumed = last_json(proc.stdout)
    assert resumed["complete"] is True and resumed == json.loads(stopped.read_text())
    assert without_wall_times(resumed, "piles") == without_wall_times(json.loads(whole.read_text()), "piles")
    proc = run_in_process("evaluate_grasping.py", *common[:-2], "--resume", stopped)  # the full-size piles
    assert proc.returncode == 2 and "another scenario" in proc.stderr and "Traceback" not in proc.stderr
