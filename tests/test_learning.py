"""Learning the task: action types, the stereo-to-depth encoder, the recurrent models, Algorithm 3
(scripts/train_policy.py) and the policy bundle, on a real recorded demonstration."""

import shutil

import h5py
import numpy as np
import pytest
import torch

from conftest import last_json, run_in_process, run_script
from hmlfd.errors import HmlfdError
from hmlfd.learning.action_types import (
    GRASP, NON_GRIPPER, RELEASE, ActionTypeConfig, action_types, segments, transitions)
from hmlfd.learning.bundle import PolicyConfig, load_bundle, load_encoder
from hmlfd.learning.demo_data import load_demonstrations
from hmlfd.learning.encoder import (
    ENCODER_PRESETS, FEATURES, EncoderConfig, StereoDepthEncoder, depth_targets, project, random_shift, rmse_loss,
    triangulate)
from hmlfd.learning.metrics import boundary_scores, macro_f1
from hmlfd.learning.recurrent import RecurrentConfig, RecurrentPolicy, sequence_loss

def synthetic_gripper():
    """Open 0.10 m; closes to 0.05 over samples 51-55; opens again over 121-125; 200 samples."""
    g = np.full(200, 0.10)
    g[51:56] = np.linspace(0.09, 0.05, 5)
    g[56:121] = 0.05
    g[121:126] = np.linspace(0.06, 0.10, 5)
    return g


def test_action_types_on_known_change_points():
    cfg = ActionTypeConfig(window=5, threshold=1e-4, grasp_offset=3, release_offset=4)
    labels = action_types(synthetic_gripper(), cfg)
    # the trailing average moves from the first changed sample until `window` samples after the
    # last one; each action starts its offset earlier
    assert [(s, e, k) for s, e, k in segments(labels) if k != NON_GRIPPER] == [(48, 60, GRASP), (117, 130, RELEASE)]
    assert transitions(labels) == [(48, NON_GRIPPER, GRASP), (60, GRASP, NON_GRIPPER),
                                   (117, NON_GRIPPER, RELEASE), (130, RELEASE, NON_GRIPPER)]
    # windows and offsets are settings
    longer = action_types(synthetic_gripper(), ActionTypeConfig(window=30, threshold=1e-4, grasp_offset=0, release_offset=0))
    assert [(s, e) for s, e, k in segments(longer) if k] == [(51, 85), (121, 155)]
    # (T, 1) as recorded is accepted; a still gripper has no action at all
    assert np.array_equal(action_types(synthetic_gripper()[:, None], cfg), labels)
    assert not action_types(np.full(50, 0.08)).any()


@pytest.mark.parametrize("signal", [np.zeros(0), np.array([0.1, np.nan, 0.1]), np.zeros((4, 2))])
def test_action_types_refuse_bad_signals(signal):
    with pytest.raises(HmlfdError):
        action_types(signal)


def test_metrics_on_known_cases():
    truth = np.array([0, 0, 1, 1, 2, 2])
    assert macro_f1(truth, truth) == 1.0
    assert macro_f1(truth, np.array([0, 0, 1, 2, 2, 2])) == pytest.approx((1 + 2 / 3 + 0.8) / 3)
    scores = boundary_scores([10, 50], [12, 30, 49], tolerance=3)
    assert (scores["matched"], scores["precision"], scores["recall"]) == (2, 2 / 3, 1.0)


@pytest.mark.parametrize("preset,channels", [("default", 1), ("thesis", 3)])
def test_encoder_shapes(preset, channels):
    cfg = ENCODER_PRESETS[preset]
    encoder = StereoDepthEncoder(cfg).eval()
    stereo = torch.randint(0, 256, (2, 2, 128, 128, 3), dtype=torch.uint8)
    with torch.no_grad():
        assert encoder.features(stereo[:, 0], stereo[:, 1]).shape == (2, FEATURES)
        assert encoder(stereo).shape == (2, channels, 64, 64)
    assert depth_targets(np.ones((2, 128, 128, 1), np.float32), cfg).shape == (2, channels, 64, 64)
    if preset == "thesis":  # Table 5.1: 2x(conv 32, 64, 64, pool, 128, 128, pool, pool), fc 256, 2048, 12288
        assert sum(p.numel() for p in encoder.parameters()) == 42_759_680
    with pytest.raises(HmlfdError, match="expects RGB images"):
        encoder.features(stereo[:, 0, :64], stereo[:, 1, :64])


def test_keypoint_locator_triangulates_what_it_sees(scenario):
    """The stereo pair's geometry from the scenario: a point projected into both wrist images
    and triangulated back is the point (to 0.1 mm within a metre); the keypoint encoder's last 8
    features are its keypoints, and what it locates is their triangulation."""
    from dataclasses import replace

    from hmlfd.world.geometry import stereo_geometry

    stereo = stereo_geometry(scenario)
    fx, fy, cx, cy = stereo[:4]
    assert fx == pytest.approx(64 / np.tan(np.radians(37.5))) and (cx, cy) == (63.5, 63.5)
    # the right camera sits 10 cm from the left, along the left camera's y axis (task2.yaml)
    assert np.allclose(np.reshape(stereo[4:], (4, 4))[:3, 3], [0.0, -0.1, 0.0])
    points = torch.tensor([[0.02, -0.03, 0.12], [0.1, 0.05, 0.6], [-0.2, 0.15, 0.95]])
    keypoints, depth = project(points, stereo)
    # vertical stereo: the same column in both images, a disparity of f b / z in the rows
    assert torch.allclose(keypoints[:, 0], keypoints[:, 2])
    assert torch.allclose((keypoints[:, 3] - keypoints[:, 1]) * fy, fy * 0.1 / points[:, 2], rtol=1e-4)
    assert torch.allclose(depth, points[:, 2:].repeat(1, 2))
    assert torch.allclose(triangulate(keypoints, stereo), points, atol=1e-4)
    cfg = replace(ENCODER_PRESETS["default"], locate_objects=2, locator="keypoints", stereo=stereo)
    encoder = StereoDepthEncoder(cfg).eval()
    stereo_pair = torch.randint(0, 256, (3, 2, 128, 128, 3), dtype=torch.uint8)
    with torch.no_grad():
        features = encoder.features(stereo_pair[:, 0], stereo_pair[:, 1])
        located = encoder.locate(features)
    assert features.shape == (3, FEATURES) and located.shape == (3, 2, 4)
    keypoints = features[:, -8:].reshape(3, 2, 4)
    assert torch.equal(encoder.keypoints_of(features), keypoints)
    assert torch.all(keypoints.abs() <= 64 / fx)  # a spatial-softmax mean lies in the image
    assert torch.allclose(located[..., :3], triangulate(keypoints, stereo))
    # random shifts say how far each image's content moved, which its keypoint target moves by
    dot = torch.zeros(4, 2, 16, 16, 3, dtype=torch.uint8)
    dot[:, :, 5, 7] = 255
    shifted, moved = random_shift(dot, 3, torch.Generator().manual_seed(0), with_shifts=True)
    for b in range(4):
        for k in range(2):
            row, column = (shifted[b, k, :, :, 0] == 255).nonzero()[0].tolist()
            assert moved[b, k].tolist() == [column - 7, row - 5]
    with pytest.raises(HmlfdError, match="stereo pair's geometry"):
        EncoderConfig("default", locate_objects=2, locator="keypoints")
    with pytest.raises(HmlfdError, match="locator must be one of"):
        EncoderConfig("default", locator="ransac")


@pytest.mark.parametrize("mode,heads", [("segmentation", {"action_type": 3}), ("controller", {"action": 7}),
                                        ("combined", {"action_type": 3, "action": 7})])
def test_recurrent_shapes_and_state(mode, heads):
    model = RecurrentPolicy(RecurrentConfig(mode=mode)).eval()
    x = torch.randn(2, 9, model.cfg.input_dim)
    with torch.no_grad():
        out, state = model(x)
        assert {k: v.shape for k, v in out.items()} == {k: (2, 9, n) for k, n in heads.items()}
        # stepping one sample at a time with the carried state gives the same outputs (how replay runs it)
        steps, s = [], None
        for t in range(9):
            o, s = model(x[:, t:t + 1], s)
            steps.append(o[next(iter(heads))])
        assert torch.allclose(torch.cat(steps, dim=1), out[next(iter(heads))], atol=1e-5)
    with pytest.raises(HmlfdError, match="expects"):
        model(torch.randn(2, 9, 5))


def _steps_lower_loss(model, loss_fn, steps=15):
    torch.manual_seed(0)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    model.train()
    losses = []
    for _ in range(steps):
        optimizer.zero_grad()
        loss = loss_fn()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    return losses


def test_training_steps_lower_the_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    encoder = StereoDepthEncoder(ENCODER_PRESETS["default"])
    stereo = torch.randint(0, 256, (4, 2, 128, 128, 3), dtype=torch.uint8)
    target = torch.rand(4, 1, 64, 64)
    losses = _steps_lower_loss(encoder, lambda: rmse_loss(encoder(stereo), target))
    assert losses[-1] < 0.8 * losses[0]
    model = RecurrentPolicy(RecurrentConfig(mode="combined", input_dropout=0.0))
    batch = {"action": torch.randn(2, 12, 7), "action_type": torch.randint(0, 3, (2, 12)), "mask": torch.ones(2, 12)}
    x = torch.randn(2, 12, model.cfg.input_dim)
    losses = _steps_lower_loss(model, lambda: sequence_loss(model, model(x)[0], batch), steps=30)
    assert losses[-1] < 0.8 * losses[0]


def test_train_policy_writes_bundle_metrics_and_figures(tiny_policy, two_demos):
    out, metrics = tiny_policy
    with h5py.File(two_demos, "r") as f:  # the held-out demonstration is another episode, not a copy
        train, valid = (f[f"data/{name}/obs/object_poses"][0] for name in ("demo_0", "demo_1"))
        assert f["mask/valid"][:].tolist() == [b"demo_1"] and np.abs(train - valid).max() > 0.01
    assert metrics["joint_rmse"]["combined"] != metrics["joint_rmse_train"]["combined"]
    for key in ("action_type_macro_f1", "train_s"):
        assert np.isfinite(metrics[key])
    for key in ("combined", "controller", "hold"):
        assert np.isfinite(metrics["joint_rmse"][key])
    for key in ("combined", "controller"):
        assert np.isfinite(metrics["joint_rmse_near_transitions"][key])
    assert metrics["demos"] == {"train": 1, "valid": 1}
    assert (out / "metrics.json").is_file()
    assert {p.rsplit("/", 1)[-1] for p in metrics["figures"]} == {
        "action_types.png", "depth_reconstruction.png", "action_type_prediction.png", "joint_prediction.png"}
    bundle = load_bundle(out)
    assert bundle.config.preset == "default" and bundle.config.recurrent.mode == "combined"
    assert bundle.normalization.input_mean.shape == (bundle.config.recurrent.input_dim,)


def test_bundle_refuses_mismatch_and_damage(tiny_policy, tmp_path):
    out, _ = tiny_policy
    bundle = load_bundle(out)
    other = PolicyConfig(preset="default", encoder=bundle.config.encoder,
                         recurrent=RecurrentConfig(mode="combined", hidden=64),
                         action_types=bundle.config.action_types, rate_hz=bundle.config.rate_hz)
    with pytest.raises(HmlfdError, match="another config .*recurrent"):
        load_bundle(out, expected=other)
    with pytest.raises(HmlfdError, match="'default' encoder, but the 'thesis' preset"):
        load_encoder(out, "thesis")
    with pytest.raises(HmlfdError, match="no policy bundle"):
        load_bundle(tmp_path / "nowhere")
    # weights that do not fit the config they came with
    blob = torch.load(out / "policy.pt", weights_only=True)
    blob["config"]["recurrent"]["hidden"] = 64
    (tmp_path / "bad").mkdir()
    torch.save(blob, tmp_path / "bad" / "policy.pt")
    with pytest.raises(HmlfdError, match="controller weights do not match"):
        load_bundle(tmp_path / "bad")
    (tmp_path / "bad" / "policy.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(HmlfdError, match="not a readable policy bundle"):
        load_bundle(tmp_path / "bad")


def _damaged(two_demos, tmp_path, edit):
    path = tmp_path / "damaged.h5"
    shutil.copyfile(two_demos, path)
    with h5py.File(path, "a") as f:
        edit(f)
    return path


def test_bad_demonstration_files_give_clear_errors(two_demos, tmp_path):
    def empty(f):
        for name in list(f["data"].keys()):
            del f["data"][name]

    def small_images(f):
        del f["data/demo_1/obs/rgb_left"]
        f["data/demo_1/obs"].create_dataset("rgb_left", data=np.zeros((len(f["data/demo_1/actions"]), 64, 64, 3), np.uint8))

    def nan_joints(f):
        f["data/demo_0/obs/joints"][5, 2] = np.nan

    for edit, message in ((empty, "holds no demonstrations"), (small_images, r"rgb_left has shape \(\d+, 64, 64, 3\)"),
                          (nan_joints, "demo_0: obs/joints has NaN")):
        with pytest.raises(HmlfdError, match=message):
            load_demonstrations([_damaged(two_demos, tmp_path, edit)])
    with pytest.raises(HmlfdError, match="no such file"):
        load_demonstrations([tmp_path / "missing.h5"])
    (tmp_path / "junk.h5").write_bytes(b"junk")
    with pytest.raises(HmlfdError, match="not a readable HDF5"):
        load_demonstrations([tmp_path / "junk.h5"])


def test_train_policy_command_line(two_demos, tiny_policy, tmp_path):
    out, _ = tiny_policy
    proc = run_script("train_policy.py", "--data", two_demos, "--out", tmp_path / "p", "--encoder", out,
                      "--encoder-epochs", 0, "--sequence-epochs", 2, "--no-figures", "--joint-target", "absolute",
                      "--anchors", "--state-inputs", "ee_pose", "joints", "gripper", "--json", check=True)
    summary = last_json(proc.stdout)
    assert summary["encoder"]["from"] == str(out) and summary["demos"] == {"train": 1, "valid": 1}
    assert (summary["joint_target"], summary["state_inputs"]) == ("absolute", ["ee_pose", "joints", "gripper"])
    assert load_bundle(tmp_path / "p").config.recurrent.input_dim == 256 + 2 * 4 + 7 + 6 + 1  # the located cup and nut
    assert "joint-action RMSE (rad)" in proc.stdout
    # the encoder came over unchanged: same features as the bundle it was taken from
    a, b = load_bundle(out).encoder, load_bundle(tmp_path / "p").encoder
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    bad = run_in_process("train_policy.py", "--data", tmp_path / "missing.h5", "--out", tmp_path / "q")
    assert bad.returncode == 2 and "no such file" in bad.stderr and "Traceback" not in bad.stderr
    bad = run_in_process("train_policy.py", "--data", two_demos, "--out", tmp_path / "q", "--state-inputs", "ee_pose", "cup_pose")
    assert bad.returncode == 2 and "unknown state input or anchor cup_pose" in bad.stderr
    bad = run_in_process("train_policy.py", "--data", two_demos, "--out", tmp_path / "q", "--encoder", out, "--preset", "thesis")
    assert bad.returncode == 2 and "'default' encoder" in bad.stderr
    bad = run_in_process("train_policy.py", "--data", two_demos, "--out", tmp_path / "q", "--no-locate-objects",
                         "--object-memory")
    assert bad.returncode == 2 and "an object memory carries located objects" in bad.stderr
    bad = run_in_process("train_policy.py", "--data", two_demos, "--out", tmp_path / "q", "--joint-target", "offset")
    assert bad.returncode == 2 and "anchors need tcp-frame actions" in bad.stderr
    bad = run_in_process("train_policy.py", "--data", two_demos, "--out", tmp_path / "q", "--config", tmp_path / "none.yaml")
    assert bad.returncode == 2 and "training config file not found" in bad.stderr
    (tmp_path / "typo.yaml").write_text("chunk: 5\nchunks: 4\n")
    bad = run_in_process("train_policy.py", "--data", two_demos, "--out", tmp_path / "q", "--config", tmp_path / "typo.yaml")
    assert bad.returncode == 2 and "chunks" in bad.stderr and "unknown" in bad.stderr


def test_no_options_train_the_main_jobs_recipe_and_a_bundles_recipe_trains_it_again_byte_for_byte(
        two_demos, tiny_policy, tmp_path):
    """train_policy.py with no recipe options is the vision recipe, the main job's policy stage
    passes none (its privileged stage --observation alone), and a bundle's saved recipe
    (training.yaml) trains the same weights again, byte for byte."""
    from hmlfd.learning.recipe import RECIPES, load_training_config
    from hmlfd.learning.train_policy import make_parser, recipe_from_arguments
    from hmlfd.main_job import SIZES, stage_commands

    def recipe(*argv):
        return recipe_from_arguments(make_parser().parse_args(["--data", "d.h5", "--out", "p", *argv]))

    assert recipe() == RECIPES["vision"] and recipe("--observation", "privileged") == RECIPES["privileged"]
    assert recipe("--chunk", "5").chunk == 5 and recipe("--anchors").anchors == ()
    stages = dict(stage_commands(tmp_path, SIZES["default"], 2))
    assert stages["policy"][0][5:] == ["--json"]  # train_policy.py --data D --out P --json
    assert stages["privileged"][0][5:] == ["--observation", "privileged", "--no-figures", "--json"]
    out, _ = tiny_policy
    saved = load_training_config(out)
    assert saved == load_bundle(out).training and saved.comparison and saved.encoder_epochs == 1
    run_script("train_policy.py", "--data", two_demos, "--out", tmp_path / "again", "--config", out, "--no-figures",
               check=True)
    first, again = load_bundle(out), load_bundle(tmp_path / "again")
    assert again.training == saved
    for part in ("encoder", "controller"):
        a, b = getattr(first, part).state_dict(), getattr(again, part).state_dict()
        assert list(a) == list(b)
        assert all(a[k].numpy().tobytes() == b[k].numpy().tobytes() for k in a), part
    run_script("train_policy.py", "--data", two_demos, "--out", tmp_path / "other", "--config", out, "--seed", 1,
               "--no-comparison", "--no-figures", check=True)
    other = load_bundle(tmp_path / "other")
    assert other.training.seed == 1 and not torch.equal(other.controller.lstm.weight_ih_l0,
                                                        first.controller.lstm.weight_ih_l0)


def test_segment_baselines_score_boundaries(two_demos, tiny_policy):
    out, _ = tiny_policy
    proc = run_script("segment_baselines.py", "--data", two_demos, "--policy", out, "--json", check=True)
    result = last_json(proc.stdout)
    assert set(result["methods"]) == {"ar_hmm/joints+gripper", "ar_hmm/pose", "pelt/joints+gripper", "pelt/pose",
                                      "lstm_combined/features+state", "lstm_segmentation/features+state"}
    for scores in result["methods"].values():
        assert 0 <= scores["precision"] <= 1 and 0 <= scores["recall"] <= 1 and scores["segments_per_demo"] >= 1
    # the statistical methods find change points at all (the demonstration moves and grasps)
    assert result["methods"]["pelt/joints+gripper"]["segments_per_demo"] > 2
    assert result["true_segments_per_demo"] > 6


