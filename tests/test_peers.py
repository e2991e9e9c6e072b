"""The peer learners' bridges, on two real recorded demonstrations: the exports opened by each
library's own reader, a two-step training by each library's own trainer, their checkpoints
loaded by the libraries' loaders, and short closed-loop episodes of each as an evaluation mode.
The peers are optional (`make peers`): without them these tests skip, except in CI, which
installs them and where a skip would hide a broken install."""

import json

import h5py
import numpy as np
import pytest

from conftest import in_ci, last_json, made_once, run_script
from hmlfd.errors import HmlfdError
from hmlfd.peers.imports import peers_installed


def _need_peers():
    if not peers_installed():
        if in_ci():
            pytest.fail("the peer learners do not import in CI (.ci/run runs `make peers`)")
        pytest.skip("the peer learners are not installed (make peers)")


@pytest.fixture(scope="module")
def exports(two_demos, tmp_path_factory):
    _need_peers()

    def make(root):
        for library, out in (("robomimic", root / "robomimic.h5"), ("lerobot", root / "lerobot")):
            run_script(f"export_{library}.py", "--data", two_demos, "--out", out, check=True)

    root, _ = made_once(tmp_path_factory, "peer_exports", make)
    return root / "robomimic.h5", root / "lerobot"


@pytest.fixture(scope="module")
def trained(exports, tmp_path_factory):
    """Each peer after two gradient steps of its own trainer (and the one-line summaries)."""
    def make(root):
        summaries = {}
        for library, data, size in (("robomimic", exports[0], ["--epochs", 1, "--steps-per-epoch", 2]),
                                    ("lerobot", exports[1], ["--steps", 2])):
            proc = run_script("train_peer.py", "--library", library, "--data", data, "--out", root / library, *size,
                              check=True)
            summaries[library] = last_json(proc.stdout)
        return summaries

    root, summaries = made_once(tmp_path_factory, "peers_trained", make)
    return root / "robomimic", root / "lerobot", summaries


def test_robomimic_export_opens_with_robomimics_reader_and_keeps_the_demonstrations(two_demos, exports):
    from hmlfd.peers.export import unscale_robomimic_action
    from hmlfd.recording.robomimic_reader import robomimic_view

    path = exports[0]
    view = robomimic_view(path, "train", low_dim=("privileged", "robot_state"), rgb=("rgb_left", "rgb_right"),
                          hmlfd_dataset=False)
    assert view["demos"] == 1 and view["obs"]["privileged"][1:] == [18] and view["obs"]["robot_state"][1:] == [11]
    assert view["obs"]["rgb_left"][1:] == [128, 128, 3] and view["actions"][1:] == [7]
    assert robomimic_view(path, "valid", low_dim=("privileged", "robot_state"), rgb=(), hmlfd_dataset=False)["demos"] == 1
    with h5py.File(path, "r") as f, h5py.File(two_demos, "r") as source:
        data = f["data"]
        assert json.loads(data.attrs["env_args"])["env_name"] == "hmlfd-task2"
        low, high = data.attrs["hmlfd_action_low"], data.attrs["hmlfd_action_high"]
        for name in ("demo_0", "demo_1"):
            assert data[name].attrs["seed"] == source[f"data/{name}"].attrs["seed"]
            scaled = data[f"{name}/actions"][()]
            assert scaled.min() >= -1.0 and scaled.max() <= 1.0
            joints = source[f"data/{name}/obs/joints"][()]
            absolute = np.array([unscale_robomimic_action(a, low, high, q) for a, q in zip(scaled, joints)])
            recorded = source[f"data/{name}/actions"][()]
            if name == "demo_0":  # the training demo set the range: the way back is exact
                assert np.allclose(absolute, recorded, atol=1e-9)
        assert [n.decode() for n in f["mask/train"][()]] == ["demo_0"]


def test_lerobot_export_opens_with_lerobots_dataset_and_maps_episodes_to_demonstrations(two_demos, exports):
    from hmlfd.peers.export import lerobot_episode_map
    from hmlfd.peers.imports import import_peer

    LeRobotDataset = import_peer("lerobot.datasets.lerobot_dataset").LeRobotDataset
    ds = LeRobotDataset("hmlfd/task2", root=exports[1])
    with h5py.File(two_demos, "r") as source:
        lengths = [len(source[f"data/demo_{i}/actions"]) for i in range(2)]
        seeds = [int(source[f"data/demo_{i}"].attrs["seed"]) for i in range(2)]
        first = source["data/demo_0/actions"][0]
    assert ds.num_episodes == 2 and ds.num_frames == sum(lengths) and ds.fps == 10
    item = ds[0]
    assert tuple(item["observation.state"].shape) == (11,) and tuple(item["observation.environment_state"].shape) == (18,)
    assert tuple(item["observation.images.left"].shape) == (3, 128, 128) and np.allclose(item["action"].numpy(), first, atol=1e-6)
    episodes = lerobot_episode_map(exports[1])["episodes"]
    assert [(e["demo"], e["seed"], e["split"]) for e in episodes] == [("demo_0", seeds[0], "train"), ("demo_1", seeds[1], "valid")]


def test_each_peer_trains_with_its_own_trainer_and_records_how(trained):
    for folder, library, steps in ((trained[0], "robomimic", 2), (trained[1], "lerobot", 2)):
        record = json.loads((folder / "training.json").read_text())
        assert record["library"] == library and record["version"] and record["gradient_steps"] == steps
        assert record["demos"]["train"] == ["demo_0"] and record["wall_s"] > 0 and record["parameters"] > 1e6
        assert record["losses"]["train"] and all(np.isfinite(record["losses"]["train"]))
        assert trained[2][library]["gradient_steps"] == steps
    robomimic = json.loads((trained[0] / "training.json").read_text())["config"]
    assert robomimic["algo"]["rnn"]["hidden_dim"] == 400 and robomimic["algo"]["gmm"]["enabled"]
    act = json.loads((trained[1] / "training.json").read_text())["config"]["policy"]
    assert act["temporal_ensemble_coeff"] == 0.01 and act["n_action_steps"] == 1 and act["chunk_size"] == 100
    assert (trained[1] / "checkpoints/last/pretrained_model/model.safetensors").exists()


def test_peers_run_as_evaluation_modes_with_their_state_in_the_context(scenario, two_demos, trained, tmp_path):
    from pydrake.systems.analysis import InitializeParams, Simulator

    from hmlfd.peers.observation import PeerObservation
    from hmlfd.peers.policies import load_peer_policy
    from hmlfd.peers.system import PeerPolicySystem
    from hmlfd.replay.episode import build_replay_diagram, run_replay_episode

    out = tmp_path / "evaluation.json"
    proc = run_script("evaluate_policy.py", "--modes", "bc_rnn,act", "--bc-rnn", trained[0], "--act", trained[1],
                      "--episodes", 1, "--seconds", 1.0, "--out", out, "--json", check=True)
    document = last_json(proc.stdout)
    for mode in ("bc_rnn", "act"):
        s = document["modes"][mode]
        assert s["n"] == 1 and s["policy_latency_ms"] > 0 and "diagnostic" in s
    assert document["bc_rnn"] == str(trained[0]) and document["run"]["act"]
    proc = run_script("evaluate_policy.py", "--modes", "bc_rnn,act", "--bc-rnn", trained[0], "--act", trained[1],
                      "--episodes", 1, "--seconds", 1.0, "--resume", out, check=True)
    assert "2 of 2 episodes already finished" in proc.stdout
    rd = build_replay_diagram(scenario, "bc_rnn", peer=load_peer_policy("bc_rnn", trained[0]))
    assert run_replay_episode(rd, 100_000, until=0.5).policy_latency_s > 0
    # the episode state lives in the context: a clone taken mid-episode goes on as the original
    # (the peer alone, on a recorded observation: the station's error-controlled integrator
    # would start afresh in a new simulator)
    with h5py.File(two_demos, "r") as f:
        obs = {k: f[f"data/demo_0/obs/{k}"][5] for k in ("object_poses", "ee_pose", "joints", "gripper")}
    for mode, folder in (("bc_rnn", trained[0]), ("act", trained[1])):
        system = PeerPolicySystem(load_peer_policy(mode, folder), PeerObservation(scenario), 10.0)
        context = system.CreateDefaultContext()
        for name, value in obs.items():
            system.GetInputPort(name).FixValue(context, value)
        system.set_episode(context, 7)
        simulator = Simulator(system, context)
        simulator.AdvanceTo(0.45)
        twin = Simulator(system, context.Clone())
        twin.Initialize(InitializeParams(suppress_initialization_events=True))  # it goes on, not starts
        commands = []
        for sim in (simulator, twin):
            sim.AdvanceTo(0.85)
            commands.append(system.GetOutputPort("joint_command").Eval(sim.get_context()))
        assert np.allclose(commands[0], commands[1], atol=1e-12), mode
        assert system.latency(context)[0] == 9 and not np.allclose(commands[0], obs["joints"])


def test_peer_bad_inputs_get_one_line(two_demos, trained, exports, tmp_path):
    import shutil

    from hmlfd.peers.policies import load_peer_policy
    from hmlfd.peers.train import train_robomimic

    proc = run_script("evaluate_policy.py", "--modes", "bc_rnn", "--episodes", 1)
    assert proc.returncode == 2 and "--bc-rnn is needed for mode bc_rnn" in proc.stderr
    proc = run_script("train_peer.py", "--library", "robomimic", "--data", two_demos, "--out", tmp_path / "x")
    assert proc.returncode == 2 and "not a robomimic export" in proc.stderr
    proc = run_script("export_lerobot.py", "--data", two_demos, "--out", exports[1])
    assert proc.returncode == 2 and "exists" in proc.stderr
    proc = run_script("export_robomimic.py", "--data", two_demos, "--out", tmp_path / "one.h5", "--max-demos", 1)
    assert proc.returncode == 2 and "need at least one training and one held-out" in proc.stderr, proc.stderr
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(two_demos.read_bytes()[:4096])
    for library in ("robomimic", "lerobot"):
        proc = run_script(f"export_{library}.py", "--data", truncated, "--out", tmp_path / f"out_{library}")
        assert proc.returncode == 2 and "not a readable HDF5 dataset" in proc.stderr, proc.stderr
        assert not (tmp_path / f"out_{library}").exists()
    proc = run_script("train_peer.py", "--library", "robomimic", "--data", truncated, "--out", tmp_path / "y")
    assert proc.returncode == 2 and "not a readable robomimic export" in proc.stderr
    with pytest.raises(HmlfdError, match="not empty"):
        train_robomimic(exports[0], trained[0])
    broken = tmp_path / "broken"
    shutil.copytree(trained[0], broken)
    data = (broken / "model.pth").read_bytes()
    (broken / "model.pth").write_bytes(data[: len(data) // 2])
    with pytest.raises(HmlfdError, match="not a loadable robomimic checkpoint"):
        load_peer_policy("bc_rnn", broken)
    with pytest.raises(HmlfdError, match="lerobot policy, not robomimic"):
        load_peer_policy("bc_rnn", trained[1])
    with pytest.raises(HmlfdError, match="not a peer's training folder"):
        load_peer_policy("act", tmp_path)
