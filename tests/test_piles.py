"""Random piles (Algorithm 2) in the real physics: settling, removal, reproducibility, images."""

import numpy as np
import pytest

from hmlfd import DIAGRAMS_DIR
from hmlfd.errors import HmlfdError
from hmlfd.grasping.piles import build_pile_diagram, generate_pile, load_pile_scenario
from conftest import small_pile_scenario


def test_pile_settles_inside_the_bin_and_is_imaged(small_nut_piles):
    pile = generate_pile(small_nut_piles, 1)
    assert pile.settled and pile.settle_time < small_nut_piles.scenario.pile.max_time
    assert pile.in_bin.all() and pile.poses.shape == (5, 7)
    assert np.all(pile.poses[:, 2] < 0.1)  # resting on the floor of the bin, not in the air
    depth, label = pile.images["depth"], pile.images["label"]
    assert depth.shape == (128, 128, 1) and depth.dtype == np.float32
    assert label.shape == (128, 128, 1)
    seen = set(np.unique(label).tolist())
    assert set(pile.body_labels.tolist()) <= seen  # every nut is visible in the label image


def test_same_seed_same_pile(small_nut_piles):
    a, b = generate_pile(small_nut_piles, 7), generate_pile(small_nut_piles, 7)
    assert np.array_equal(a.poses, b.poses) and np.array_equal(a.images["depth"], b.images["depth"])
    c = generate_pile(small_nut_piles, 8)
    assert not np.allclose(a.poses, c.poses)


def test_fall_in_point_contact_then_settle_keeps_the_pile_a_pile(small_nut_piles):
    """The default scenario drops in point contact for fall_time, then settles in hydroelastic; the
    old path (hydroelastic all the way, per-coordinate stillness) makes the same kind of pile."""
    import copy

    assert small_nut_piles.scenario.pile.fall_time > 0 and small_nut_piles.fall is not None
    old_scenario = copy.deepcopy(small_nut_piles.scenario)
    old_scenario.pile.fall_time, old_scenario.pile.settle_measure, old_scenario.pile.settle_speed = 0.0, "generalized", 0.03
    old = build_pile_diagram(old_scenario, "nut")
    assert old.fall is None
    for seed in (1, 2):
        new_pile, old_pile = generate_pile(small_nut_piles, seed), generate_pile(old, seed)
        for pile in (new_pile, old_pile):
            assert pile.settled and pile.in_bin.all() and np.all(pile.poses[:, 2] < 0.1)
        assert new_pile.settle_time >= small_nut_piles.scenario.pile.fall_time
        assert not np.allclose(new_pile.poses, old_pile.poses)  # another path, another pile
    # the object's reach, for the point-speed measure: the nut's corners, 29 mm from its origin
    assert small_nut_piles.radius == pytest.approx(0.029, abs=0.001)


def test_pile_throughput_benchmark_quick():
    import subprocess
    import sys

    from conftest import REPO_ROOT, last_json

    proc = subprocess.run([sys.executable, str(REPO_ROOT / "benchmarks" / "piles.py"), "--quick", "--drift", "1", "--json"],
                          capture_output=True, text=True, timeout=600, cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr
    out = last_json(proc.stdout)
    assert out["piles"] == 2 and out["objects_per_pile"] == 4 and out["fall_time"] > 0
    assert out["piles_per_minute"]["1"] > 0 and out["grasps_per_minute"]["1"] > 0 and out["speedup"]["1"] > 0
    for path in ("scenario", "baseline"):  # both paths made whole, settled piles, measured the same way
        run = out[path]["1"]
        assert run["piles"] == 2 and run["settled_fraction"] == 1.0 and run["in_bin_fraction"] == 1.0
        grasps = 4 * 3 * 2  # 4 nuts x 3 grasps, 2 piles; wall_s is rounded to 0.1 s
        assert 60 * grasps / (run["wall_s"] + 0.05) <= run["grasps_per_minute"] <= 60 * grasps / max(run["wall_s"] - 0.05, 1e-3)
        assert 0 <= out[path]["drift"]["mean_mm"] <= out[path]["drift"]["max_mm"] < 10
    assert "piles/min" in proc.stdout and "old path" in proc.stdout


def test_default_dense_nut_pile_settles_into_a_pile():
    """The default scene's 40 nuts settle in the bin, many leaning on their neighbours."""
    from hmlfd.grasping.piles import pile_shape

    pd = build_pile_diagram(load_pile_scenario(DIAGRAMS_DIR / "piles.yaml"), "nut")
    assert len(pd.objects) == 40
    pile = generate_pile(pd, 70000)
    assert pile.settled and pile.in_bin.mean() >= 0.9
    stacked, tilted = pile_shape(pd, pile.poses[pile.in_bin])
    assert tilted > 0.3 and stacked > 0.0  # not one flat layer
    assert pile.free.any()


def test_bad_settle_settings_are_clear_errors(tmp_path):
    text = (DIAGRAMS_DIR / "piles.yaml").read_text()
    for old, new, expect in (("settle_measure: point_speed", "settle_measure: fastest", "settle_measure must be one of"),
                             ("fall_time: 1.0", "fall_time: -1.0", "fall_time must be in")):
        assert old in text
        (tmp_path / "bad.yaml").write_text(text.replace(old, new))
        with pytest.raises(HmlfdError, match=expect):
            load_pile_scenario(tmp_path / "bad.yaml")


def test_unknown_object_is_a_clear_error():
    scenario = load_pile_scenario(DIAGRAMS_DIR / "piles.yaml")
    with pytest.raises(HmlfdError, match="unknown object 'bolt'.*cup, nut"):
        build_pile_diagram(scenario, "bolt")


def test_fingertip_cube_labels(small_nut_piles):
    from pydrake.math import RigidTransform

    from hmlfd.grasping.piles import free_grasps

    pd = small_nut_piles
    context = pd.diagram.CreateDefaultContext()
    plant_context = pd.plant.GetMyMutableContextFromRoot(context)
    far = [RigidTransform([0.5 * (k + 1), 1.0, 0.01]) for k in range(len(pd.objects))]
    for body, X in zip(pd.objects, far):
        pd.plant.SetFreeBodyPose(plant_context, body, X)
    a, b = pd.objects[0], pd.objects[1]
    pd.plant.SetFreeBodyPose(plant_context, a, RigidTransform([0.0, 0.0, 0.01]))
    free = free_grasps(pd, context)
    assert free[0].all(), "an isolated nut lying flat: every grasp is free"
    # a neighbour whose flat sits inside the +x fingertip cube of grasp 0 blocks that grasp only
    pd.plant.SetFreeBodyPose(plant_context, b, RigidTransform([0.04, 0.0, 0.01]))
    free = free_grasps(pd, context)
    assert free[0].tolist() == [False, True, True]
    assert not free[1][0], "and the neighbour's own grasp facing back is blocked too"
    # a nut standing on its edge: the cubes reach into the bin floor
    from pydrake.math import RotationMatrix

    pd.plant.SetFreeBodyPose(plant_context, a, RigidTransform(RotationMatrix.MakeYRotation(np.pi / 2), [0.0, 0.0, 0.03]))
    pd.plant.SetFreeBodyPose(plant_context, b, far[1])
    assert not free_grasps(pd, context)[0].all()


def test_open_fingers_need_a_clear_way_down(small_nut_piles):
    """Fingertip cubes free, yet a neighbour or the bin wall under an open finger blocks the grasp."""
    from pydrake.math import RigidTransform

    from hmlfd.grasping.labels import label_pile
    from hmlfd.grasping.piles import free_grasps, image_pile

    pd = small_nut_piles
    context = pd.diagram.CreateDefaultContext()
    plant_context = pd.plant.GetMyMutableContextFromRoot(context)

    def place(xs):
        for k, body in enumerate(pd.objects):
            p = [xs[k], 0.0, 0.01] if k < len(xs) else [0.5 * (k + 1), 1.0, 0.01]  # the rest out of sight
            pd.plant.SetFreeBodyPose(plant_context, body, RigidTransform(p))
        free = free_grasps(pd, context)
        images, cameras = image_pile(pd, context)
        poses = np.array([np.concatenate([X.translation(), X.rotation().ToQuaternion().wxyz()])
                          for X in (pd.plant.EvalBodyPoseInWorld(plant_context, b) for b in pd.objects)])
        camera = cameras[pd.scenario.cameras[0].config.name]
        _, ok, _ = label_pile(poses, free, images["depth"], camera["X_WC"], camera["K"], pd.grasp_points.pairs(),
                              pd.bin_pose, pd.scenario.bin_inner_half_size, pd.scenario.fingers)
        return free, ok

    free, ok = place([0.0])
    assert free[0].all() and ok[0].all(), "an isolated flat nut: every grasp usable"
    # a neighbour 55 mm away along x: clear of the fingertip cubes (they end 31 mm out) but under
    # the +x open finger (32-44 mm out); the grasps at +-60 degrees pass beside it
    free, ok = place([0.0, 0.055])
    assert free[0].all() and ok[0].tolist() == [False, True, True]
    # 40 mm from the bin's +x wall: the cubes are free, the outer finger comes down on the wall
    free, ok = place([0.16])
    assert free[0, 0] and not ok[0, 0] and ok[0, 1:].all()


def test_stage_labels_of_a_known_grasp():
    from pydrake.math import RigidTransform, RotationMatrix

    from hmlfd.grasping.labels import (GRID, NUM_CLASSES, cell_of, decode_class, grasp_geometry, pile_labels,
                                       stage2_class, usable)

    assert NUM_CLASSES == 486
    half = (0.20, 0.15)
    pairs = np.array([[[0.026, 0.0, 0.012], [-0.026, 0.0, 0.012]]])  # one grasp along the object's x
    X_WBin = RigidTransform()
    flat = np.array([[0.05, -0.03, 0.01, *RotationMatrix.MakeZRotation(np.pi / 4).ToQuaternion().wxyz()]])
    geo = grasp_geometry(flat, pairs, X_WBin)
    assert np.allclose(geo.centres[0, 0], [0.05, -0.03, 0.022]) and abs(geo.yaws[0, 0] - np.pi / 4) < 1e-9
    free = np.array([[True]])
    labels = pile_labels(usable(free, geo), geo, half)
    row, col, frac = cell_of(np.array([0.05, -0.03]), half)
    assert labels.grid.shape == (GRID, GRID) and labels.grid.sum() == 1 and labels.grid[row, col] == 1
    assert labels.classes.tolist() == [stage2_class(frac, np.pi / 4)]
    xy, yaw = decode_class(labels.classes[0], row, col, half)
    assert np.linalg.norm(xy - [0.05, -0.03]) < 0.003 and abs(yaw - np.pi / 4) <= np.pi / 12
    # the same grasp turned by 180 degrees is the same class; a blocked one gives no label
    assert stage2_class(frac, np.pi / 4 + np.pi) == labels.classes[0]
    assert pile_labels(usable(np.array([[False]]), geo), geo, half).grid.sum() == 0
    # a nut standing on its edge: the fingertip axis is vertical, not a top-down grasp
    edge = np.array([[0.0, 0.0, 0.03, *RotationMatrix.MakeYRotation(np.pi / 2).ToQuaternion().wxyz()]])
    assert not usable(free, grasp_geometry(edge, pairs, X_WBin))[0, 0]


def test_stage2_targets_share_a_cell_among_its_usable_grasps():
    """An upright cup's rim pairs share one centre: the cell's stage-2 target spreads over the
    yaws the fingers can reach, not one picked among them; a blocked pair gets no share."""
    from pydrake.math import RigidTransform

    from hmlfd.grasping.labels import cell_class_targets, cell_of, grasp_geometry, pile_labels, stage2_class

    half = (0.20, 0.15)
    angles = np.radians([15, 45, 75, 105, 135, 165])  # mid-bin yaws, 30 degrees apart
    pairs = np.array([[[0.05 * np.cos(a), 0.05 * np.sin(a), 0.06], [-0.05 * np.cos(a), -0.05 * np.sin(a), 0.06]]
                      for a in angles])
    upright = np.array([[0.031, 0.017, 0.01, 1.0, 0.0, 0.0, 0.0]])
    geo = grasp_geometry(upright, pairs, RigidTransform())
    ok = np.array([[True, True, False, True, False, False]])  # three reachable pairs
    labels = pile_labels(ok, geo, half)
    targets = cell_class_targets(ok, geo, half, labels.cells)
    row, col, frac = cell_of(np.array([0.031, 0.017]), half)
    assert labels.cells.tolist() == [[row, col]] and targets.shape == (1, 486)
    expected = {stage2_class(frac, a) for a in angles[[0, 1, 3]]}
    assert set(np.flatnonzero(targets[0])) == expected and np.isclose(targets[0].sum(), 1.0)
    assert labels.classes[0] in expected  # the single label is one of them
    with pytest.raises(ValueError, match="no usable grasp"):  # cells that disagree with the flags
        cell_class_targets(np.zeros_like(ok), geo, half, labels.cells)


def test_generate_piles_command(tmp_path):
    import h5py

    from conftest import last_json, run_in_process, run_script
    from hmlfd.grasping.pile_dataset import load_pile, read_pile_file

    scenario = small_pile_scenario(tmp_path)
    one, two = tmp_path / "one.h5", tmp_path / "two.h5"
    proc = run_script("generate_piles.py", "--object", "nut", "--num-piles", 3, "--seed", 5, "--out", one,
                      "--scenario", scenario, "--flush-every", 2, "--figure", tmp_path / "labels.png", "--json",
                      check=True)
    summary = last_json(proc.stdout)
    assert summary["num_piles"] == 3 and summary["settled_fraction"] == 1.0 and summary["piles_per_minute"] > 0
    kept = round(summary["in_bin_fraction"] * 3 * 4)  # nuts in the bin over 3 piles of 4, 3 grasps each
    assert summary["labelled_grasps"] == 3 * kept and summary["grasps_per_minute"] > summary["piles_per_minute"]
    assert (tmp_path / "labels.png").stat().st_size > 10_000
    run_script("generate_piles.py", "--object", "nut", "--num-piles", 3, "--seed", 5, "--out", two,
               "--scenario", scenario, "--workers", 2, check=True)
    info = read_pile_file(one)
    assert info["piles"] == ["pile_0", "pile_1", "pile_2"] and info["attrs"]["object"] == "nut"
    for name in info["piles"]:
        a, b = load_pile(one, name), load_pile(two, name)
        assert a["seed"] == b["seed"]
        for key in ("poses", "free", "usable", "grid", "cells", "classes"):
            assert np.array_equal(a[key], b[key]), key
        # VTK's depth may differ in the last float bit between processes
        assert np.allclose(a["depth"], b["depth"], atol=1e-5)
        assert a["grid"].shape == (15, 15) and a["depth"].shape == (128, 128, 1)
        assert np.all((a["classes"] >= 0) & (a["classes"] < 486))
        assert a["grid"].sum() == len(a["cells"])
    with h5py.File(one, "r") as f:
        assert f["piles/pile_0/depth"].compression == "gzip"

    # the same files train a grasp skill end to end (a smoke run: two epochs)
    from hmlfd.grasping.gpn import load_gpn

    proc = run_script("train_gpn.py", "--data", one, "--out", tmp_path / "skills" / "nut", "--epochs", 2, "--json",
                      check=True)
    metrics = last_json(proc.stdout)
    assert metrics["object"] == "nut" and metrics["train_piles"] == 2 and metrics["valid_piles"] == 1
    assert {"stage1_precision", "stage1_recall", "stage1_top_cell_positive"} <= set(metrics["valid"])
    assert 0.0 <= metrics["valid"]["stage1_top_cell_positive"] <= 1.0
    assert (tmp_path / "skills" / "nut" / "metrics.json").is_file()
    cfg, stage1, stage2, meta = load_gpn(tmp_path / "skills" / "nut", "nut")
    assert meta["object"] == "nut" and cfg.preset == "default"
    # the skill keeps the opening its grasps were labelled with (the hierarchy opens as far; it
    # reads no pile scenario of its own)
    from hmlfd.world.models import load_grasp_points

    fingers = load_pile_scenario(scenario).fingers
    assert meta["opening"] == pytest.approx(fingers.opening(load_grasp_points("nut").pairs()))
    # a learning curve's point: the first 2 piles of the file only
    proc = run_in_process("train_gpn.py", "--data", one, "--out", tmp_path / "skills" / "two", "--epochs", 1,
                          "--max-piles", 2, "--json")
    assert proc.returncode == 0, proc.stderr
    metrics = last_json(proc.stdout)
    assert metrics["train_piles"] == 1 and metrics["valid_piles"] == 1
    proc = run_in_process("train_gpn.py", "--data", tmp_path / "labels.png", "--out", tmp_path / "skills" / "x")
    assert proc.returncode == 2 and "not a readable HDF5 pile dataset" in proc.stderr and "Traceback" not in proc.stderr


def test_relabel_restores_the_labels_of_older_rules(tmp_path):
    """A file labelled by older rules is refused for training with the fix named; relabelling
    it (no simulation) gives exactly the labels the generator writes today."""
    import shutil

    import h5py

    from conftest import last_json, run_in_process, run_script
    from hmlfd.grasping.pile_dataset import LABEL_VERSION, load_pile, read_pile_file

    fresh, old = tmp_path / "fresh.h5", tmp_path / "old.h5"
    run_script("generate_piles.py", "--object", "nut", "--num-piles", 2, "--seed", 11, "--out", fresh,
               "--scenario", small_pile_scenario(tmp_path), check=True)
    shutil.copyfile(fresh, old)
    with h5py.File(old, "a") as f:  # other rules' labels: every grasp usable, no positive cell
        f.attrs["label_version"] = 1
        for name in f["piles"]:
            f[f"piles/{name}/usable"][...] = True
            f[f"piles/{name}/grid"][...] = 0
    proc = run_in_process("train_gpn.py", "--data", old, "--out", tmp_path / "skill")
    assert proc.returncode == 2 and "relabel_piles.py --data" in proc.stderr and "Traceback" not in proc.stderr
    summary = last_json(run_script("relabel_piles.py", "--data", old, "--json", check=True).stdout)
    assert summary["label_version"] == LABEL_VERSION and summary["files"][0]["num_piles"] == 2
    assert read_pile_file(old)["attrs"]["label_version"] == LABEL_VERSION
    for name in ("pile_0", "pile_1"):
        a, b = load_pile(fresh, name), load_pile(old, name)
        for key in ("usable", "grid", "cells", "classes", "grasp_of_cell"):
            assert np.array_equal(a[key], b[key]), key
    proc = run_in_process("relabel_piles.py", "--data", tmp_path / "missing.h5")
    assert proc.returncode == 2 and "no such file" in proc.stderr


def test_generate_piles_bad_input(tmp_path):
    from conftest import run_in_process

    proc = run_in_process("generate_piles.py", "--object", "bolt", "--num-piles", 1, "--out", tmp_path / "x.h5")
    assert proc.returncode == 2 and "unknown object 'bolt'" in proc.stderr and "Traceback" not in proc.stderr
    existing = tmp_path / "existing.h5"
    existing.write_bytes(b"keep me")
    proc = run_in_process("generate_piles.py", "--object", "nut", "--num-piles", 1, "--out", existing)
    assert proc.returncode == 2 and "already exists" in proc.stderr and existing.read_bytes() == b"keep me"
    proc = run_in_process("generate_piles.py", "--object", "nut", "--num-piles", "-2", "--out", tmp_path / "y.h5")
    assert proc.returncode == 2 and "--num-piles" in proc.stderr


def test_grasp_proposal_system_in_a_diagram(small_nut_piles, tiny_nut_skill):
    from pydrake.systems.framework import DiagramBuilder

    from hmlfd.grasping.proposal import GraspProposalSystem

    library, _ = tiny_nut_skill
    pd = small_nut_piles
    builder = DiagramBuilder()
    world = builder.AddSystem(pd.diagram)
    gpn = builder.AddSystem(GraspProposalSystem(library, "nut"))
    gpn.set_name("grasp_proposal")
    builder.Connect(world.GetOutputPort("depth"), gpn.GetInputPort("depth"))
    builder.Connect(world.GetOutputPort("overhead_pose"), gpn.GetInputPort("camera_pose"))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant_context = pd.plant.GetMyMutableContextFromRoot(context)
    from pydrake.math import RigidTransform

    for k, body in enumerate(pd.objects):
        pd.plant.SetFreeBodyPose(plant_context, body, RigidTransform([-0.12 + 0.06 * k, 0.0, 0.01]))
    score = gpn.GetOutputPort("grasp_score").Eval(gpn.GetMyContextFromRoot(context))[0]
    X = gpn.GetOutputPort("grasp_pose").Eval(gpn.GetMyContextFromRoot(context))
    assert 0.0 <= score <= 1.0 and np.all(np.isfinite(X.GetAsMatrix4()))
    if score > 0:  # a proposal lies in the bin, gripper pointing down
        p = X.translation()
        assert abs(p[0]) < 0.2 and abs(p[1]) < 0.15 and 0.0 < p[2] < 0.15
        assert X.rotation().matrix()[2, 2] < -0.99


def test_skill_library_finds_skills_by_name(tiny_nut_skill):
    from hmlfd.grasping.proposal import load_skill

    library, _ = tiny_nut_skill
    cfg, _, _, meta = load_skill(library, "nut")
    assert meta["object"] == "nut" and "floor_distance" in meta
    with pytest.raises(HmlfdError, match=r"no grasp skill for 'cup' in .* \(it has: nut\)"):
        load_skill(library, "cup")


def test_terminated_generator_keeps_every_finished_pile(tmp_path):
    """SIGTERM (what `kill` sends) mid-run: the piles finished so far are written, the file is valid."""
    import signal
    import subprocess
    import sys
    import time

    from hmlfd import REPO_ROOT
    from hmlfd.grasping.pile_dataset import read_pile_file

    out = tmp_path / "piles.h5"
    cmd = [sys.executable, str(REPO_ROOT / "scripts" / "generate_piles.py"), "--object", "nut", "--num-piles", 50,
           "--seed", 40, "--out", out, "--scenario", small_pile_scenario(tmp_path), "--flush-every", 100]
    proc = subprocess.Popen(list(map(str, cmd)), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 300
        stderr = ""
        while "| 2/50" not in stderr and time.time() < deadline:  # two piles done (tqdm on stderr)
            stderr += proc.stderr.read(16)
        proc.send_signal(signal.SIGTERM)
        _, rest = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and "interrupted" in rest
    assert len(read_pile_file(out)["piles"]) >= 2  # one batch of 100 never filled: the partial one was flushed
