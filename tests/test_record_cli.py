"""scripts/record_demonstrations.py end to end: the dataset it writes, determinism, a kill in
the middle, and bad input."""

import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from hmlfd.recording.dataset import OBS_KEYS, POSE_KEYS, ROLLOUT_ONLY_OBS_KEYS, load_demo, read_dataset_info

from conftest import SCRIPTS, last_json, run_in_process, run_script


def test_summary_json(recorded, scenario):
    s = recorded["summary"]
    assert s["succeeded"] == 1 and s["attempted"] >= 1
    assert sorted(s["step_success"]) == sorted(scenario.task.step_names()) and s["task"] == "task2"
    assert all(v >= 1 for v in s["step_success"].values())
    assert s["wall_s"] > 0


def test_dataset_schema_and_dtypes(recorded, scenario):
    with h5py.File(recorded["h5"], "r") as f:
        data = f["data"]
        assert "scenario" in data.attrs and int(data.attrs["total"]) > 0
        assert list(data.keys()) == ["demo_0"]
        demo = data["demo_0"]
        n = int(demo.attrs["num_samples"])
        assert int(demo.attrs["seed"]) == 3 and bool(demo.attrs["success"])
        assert demo.attrs["step_success"].tolist() == [1] * 6
        for key, (shape, dtype) in OBS_KEYS.items():
            if key in ROLLOUT_ONLY_OBS_KEYS:  # who drove: DAgger rollouts only
                assert key not in demo["obs"]
                continue
            ds = demo["obs"][key]
            if key in POSE_KEYS:  # 7 per object (landmark) of the task: task 2's cup and nut, its box
                shape = (7 * {"object_poses": 2, "landmark_poses": 1}[key],)
            assert ds.shape == (n,) + shape and ds.dtype == dtype, key
        assert demo.attrs["source"] == "demonstration"
        assert demo["obs"]["rgb_left"].compression == "gzip"
        assert demo["actions"].shape == (n, 7) and demo["actions"].dtype == np.float64
        assert demo["dones"].shape == (n,) and demo["dones"][-1] == 1 and demo["dones"][:-1].sum() == 0
        assert [m.decode() for m in f["mask/train"][()]] == ["demo_0"]
        # actions are the next sample's joint targets: they lead the measured joints
        act, q = demo["actions"][:, :6], demo["obs"]["joints"][()]
        assert np.abs(act[:-1] - q[1:]).mean() < np.abs(act[:-1] - q[:-1]).mean() + 1e-3
        depth = demo["obs"]["depth"][()]
        assert np.all(np.isfinite(depth)) and depth.max() <= scenario.recorder.max_depth


def test_killed_run_keeps_finished_episodes(tmp_path):
    out = tmp_path / "killed.h5"
    proc = subprocess.Popen([sys.executable, str(SCRIPTS / "record_demonstrations.py"), "--num-demos", "5",
                             "--seed", "20", "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and not out.exists():
            time.sleep(0.5)
        assert out.exists(), "no episode finished in time"
        time.sleep(8.0)  # well into the next episode
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    info = read_dataset_info(out)
    assert 1 <= len(info["demos"]) < 5
    for name in info["demos"]:
        demo = load_demo(out, name)
        assert demo["obs"]["rgb_left"].shape[0] == demo["actions"].shape[0] > 100


def _one_line_error(proc):
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


@pytest.mark.parametrize("value", ["-3", "0", "many"])
def test_bad_num_demos(tmp_path, value):
    out = tmp_path / "demos.h5"
    line = _one_line_error(run_in_process("record_demonstrations.py", "--num-demos", value, "--out", out))
    assert "--num-demos" in line
    assert not out.exists()


def test_unwritable_out(tmp_path):
    line = _one_line_error(run_in_process("record_demonstrations.py", "--num-demos", 1, "--out", tmp_path / "no" / "x.h5"))
    assert "does not exist" in line
    line = _one_line_error(run_in_process("record_demonstrations.py", "--num-demos", 1, "--out", tmp_path))
    assert "directory" in line
    line = _one_line_error(run_in_process("record_demonstrations.py", "--num-demos", 1, "--out", "/proc/hmlfd.h5"))
    assert "cannot write" in line


def test_corrupt_or_existing_out_is_left_untouched(tmp_path, recorded):
    corrupt = tmp_path / "corrupt.h5"
    corrupt.write_bytes(b"\x89HDF\r\n\x1a\n" + os.urandom(4000))
    before = corrupt.read_bytes()
    line = _one_line_error(run_in_process("record_demonstrations.py", "--num-demos", 1, "--out", corrupt, "--append"))
    assert "not a readable HDF5" in line
    line = _one_line_error(run_in_process("record_demonstrations.py", "--num-demos", 1, "--out", corrupt))
    assert "already exists" in line
    assert corrupt.read_bytes() == before
    existing = recorded["h5"].read_bytes()
    _one_line_error(run_in_process("record_demonstrations.py", "--num-demos", -1, "--out", recorded["h5"]))
    assert recorded["h5"].read_bytes() == existing


def test_meshcat_port_in_use(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        line = _one_line_error(run_script("record_demonstrations.py", "--num-demos", 1, "--out", tmp_path / "x.h5",
                                          "--meshcat", "--meshcat-port", port))
    assert "MeshCat" in line and str(port) in line
    assert not (tmp_path / "x.h5").exists()


def test_workers_give_the_same_dataset(recorded, tmp_path):
    """The fixture's command run again, with 2 workers and one more episode: episode 0 is the
    same to the bit (a rerun is deterministic, and so is the pool), episode 1 has the next seed."""
    out = tmp_path / "pooled.h5"
    proc = run_script("record_demonstrations.py", "--num-demos", 2, "--seed", 3, "--out", out, "--workers", 2,
                      "--json", check=True)
    assert last_json(proc.stdout)["attempted"] == 2
    a = load_demo(recorded["h5"], "demo_0")
    b = load_demo(out, "demo_0")
    for key in ("joints", "ee_pose", "rgb_left", "depth"):
        assert np.array_equal(a["obs"][key], b["obs"][key]), key
    assert np.array_equal(a["actions"], b["actions"])
    assert int(load_demo(out, "demo_1")["attrs"]["seed"]) == 4
    # the same command for 3 with --append goes on after seed 4: one more episode, none twice
    proc = run_script("record_demonstrations.py", "--num-demos", 3, "--seed", 3, "--out", out, "--append", "--json",
                      check=True)
    assert "has 2 of these 3 demonstrations" in proc.stdout and last_json(proc.stdout)["succeeded"] == 1
    assert read_dataset_info(out)["seeds"] == [3, 4, 5]


def test_failed_attempts_are_reported_and_retried(tmp_path):
    from hmlfd import DEFAULT_SCENARIO

    # the teacher's joint limits turn the shoulder away from the table: no grasp is reachable
    unreachable = tmp_path / "backwards.yaml"
    unreachable.write_text(DEFAULT_SCENARIO.read_text().replace("    lower: [-3.1416,", "    lower: [2.5,"))
    out = tmp_path / "old.h5"
    out.write_bytes(b"an older file that --overwrite replaces only once an episode is ready")
    before = out.read_bytes()
    proc = run_script("record_demonstrations.py", "--num-demos", 1, "--seed", 0, "--out", out, "--scenario",
                      unreachable, "--max-attempts", 3, "--overwrite", "--json")
    assert proc.returncode == 1
    summary = last_json(proc.stdout)
    assert summary["attempted"] == 3 and summary["succeeded"] == 0
    assert [f["seed"] for f in summary["failed"]] == [0, 1, 2]
    assert all("no reachable grasp of the cup" in f["message"] for f in summary["failed"])
    assert "retrying with seed 1" in proc.stdout and "Traceback" not in proc.stderr
    assert out.read_bytes() == before
    assert not list(tmp_path.glob(".*partial"))
