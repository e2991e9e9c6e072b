"""Fan-out on Ray (hmlfd/parallel.py), driven through generate_piles.py on small real piles: a
worker killed mid-run, the driver stopped with Ctrl-C and resumed with --append, a two-node
cluster on this machine, and no Ray process left behind by any of them; and benchmarks/fanout.py,
which measures Ray against the pool hmlfd had before it."""

import os
import signal
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest

from conftest import REPO_ROOT, SCRIPTS, last_json, lingering, run_script, small_pile_scenario, tagged_processes
from hmlfd.grasping.pile_dataset import load_pile, read_pile_file

TAG = "HMLFD_FANOUT_TEST_TAG"  # marks the processes of one test, so it touches no other test's
SEED, PILES = 5, 5


@pytest.fixture(scope="module")
def small_piles(tmp_path_factory):
    """The small pile scene and its piles made in one process, the reference every run must equal."""
    folder = tmp_path_factory.mktemp("fanout")
    scenario = small_pile_scenario(folder)
    reference = folder / "one_worker.h5"
    run_script("generate_piles.py", *_pile_args(scenario, reference), check=True)
    return scenario, reference


def _pile_args(scenario, out, *more):
    return ("--object", "nut", "--num-piles", PILES, "--seed", SEED, "--scenario", scenario, "--out", out, *more)


def _tagged(tag: str) -> dict[int, str]:
    return tagged_processes(TAG, tag)


def _no_ray_left(tag: str) -> None:
    left = lingering(TAG, tag)
    assert not left, f"processes left behind: {left}"


def _ctrl_c_as_in_a_terminal():
    # a shell starts background jobs (a CI runner's, a nohup'd suite) with SIGINT ignored, and
    # children inherit that: give the command the handler it has when a user runs it
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(scenario, out, tag, *more):
    env = {**os.environ, TAG: tag}
    return subprocess.Popen([sys.executable, str(SCRIPTS / "generate_piles.py"), *map(str, _pile_args(scenario, out)),
                             *map(str, more)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_ctrl_c_as_in_a_terminal)


def _piles_in(path) -> int:
    try:
        return len(read_pile_file(path)["piles"])
    except Exception:  # noqa: BLE001 - not written yet
        return 0


def _wait_for_piles(path, count, proc, timeout=300.0) -> None:
    deadline = time.time() + timeout
    while _piles_in(path) < count:
        assert proc.poll() is None, f"the run ended early: {proc.communicate()}"
        assert time.time() < deadline, "no piles written in time"
        time.sleep(0.2)


def _assert_same_piles(path, reference, count=PILES) -> None:
    assert read_pile_file(path)["seeds"] == read_pile_file(reference)["seeds"][:count] == list(range(SEED, SEED + count))
    for name in read_pile_file(path)["piles"]:
        a, b = load_pile(path, name), load_pile(reference, name)
        for key in ("poses", "free", "usable", "grid", "cells", "classes", "grasp_of_cell"):
            assert np.array_equal(a[key], b[key]), (name, key)
        assert np.allclose(a["depth"], b["depth"], atol=1e-5)  # VTK's last float bit may differ by process


def _run_disturbed(scenario, out, tag, after_piles: int, disturb) -> subprocess.Popen:
    """The command on 2 workers, `disturb(proc)` once the file holds `after_piles` piles, then
    waited for to its end; returns the finished process (its stderr in .stderr_text)."""
    proc = _start(scenario, out, tag, "--workers", 2)
    try:
        _wait_for_piles(out, after_piles, proc)
        disturb(proc)
        _, proc.stderr_text = proc.communicate(timeout=600)
    finally:
        proc.kill()
    return proc


def _kill_one_worker(tag):
    def disturb(proc):
        workers = [pid for pid, cmd in _tagged(tag).items() if cmd.startswith("ray::_Worker")]
        assert len(workers) == 2, _tagged(tag)
        os.kill(workers[0], signal.SIGKILL)
    return disturb


def test_killed_worker_is_restarted_and_the_file_is_complete(small_piles, tmp_path):
    scenario, reference = small_piles
    out, tag = tmp_path / "killed_worker.h5", uuid.uuid4().hex
    proc = _run_disturbed(scenario, out, tag, 1, _kill_one_worker(tag))
    assert proc.returncode == 0, proc.stderr_text
    assert "Ray: 2 workers on 1 node (a local Ray)" in proc.stderr_text
    _assert_same_piles(out, reference)
    _no_ray_left(tag)


def test_ctrl_c_keeps_finished_piles_and_append_finishes_them(small_piles, tmp_path):
    scenario, reference = small_piles
    out, tag = tmp_path / "interrupted.h5", uuid.uuid4().hex
    proc = _run_disturbed(scenario, out, tag, 2, lambda p: p.send_signal(signal.SIGINT))
    stderr = proc.stderr_text
    assert proc.returncode == 130 and "interrupted" in stderr and "Traceback" not in stderr, stderr[-3000:]
    kept = _piles_in(out)
    assert 2 <= kept < PILES
    _assert_same_piles(out, reference, kept)
    _no_ray_left(tag)

    resumed = run_script("generate_piles.py", *_pile_args(scenario, out, "--append", "--workers", 2), check=True)
    assert f"has {kept} of these {PILES} piles" in resumed.stdout
    _assert_same_piles(out, reference)


def test_two_node_cluster_gives_the_same_piles(small_piles, tmp_path, monkeypatch):
    """A head and a second node started on localhost; the command joins with --ray-address and
    its two workers land one on each node, running the installed hmlfd as a cluster's nodes would."""
    from ray.cluster_utils import Cluster

    scenario, reference = small_piles
    tag = uuid.uuid4().hex
    monkeypatch.setenv(TAG, tag)  # the nodes' processes inherit it
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        out = tmp_path / "cluster.h5"
        proc = run_script("generate_piles.py", *_pile_args(scenario, out, "--workers", 2, "--ray-address",
                                                           cluster.address), check=True)
        assert f"Ray: 2 workers on 2 nodes (the cluster at {cluster.address})" in proc.stderr
        _assert_same_piles(out, reference)
    finally:
        cluster.shutdown()
    _no_ray_left(tag)


def _join_fails(scenario, tmp_path, address) -> str:
    """generate_piles.py told to join `address`: it fails at once, with one line, and writes nothing."""
    proc = run_script("generate_piles.py", *_pile_args(scenario, tmp_path / "x.h5", "--workers", 2,
                                                       "--ray-address", address), timeout=300)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert not (tmp_path / "x.h5").exists()
    return proc.stderr.strip().splitlines()[-1]


def test_an_unreachable_cluster_is_one_line(small_piles, tmp_path):
    scenario, _ = small_piles
    assert "could not join the Ray cluster at 127.0.0.1:9: nothing answers there" in _join_fails(
        scenario, tmp_path, "127.0.0.1:9")


def test_a_web_server_is_not_taken_for_a_ray_head(small_piles, tmp_path):
    """The dashboard's port, or any web server, given as the head: one line, not minutes of
    ray.init's retries."""
    import http.server
    import threading

    scenario, _ = small_piles
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.BaseHTTPRequestHandler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    address = f"127.0.0.1:{server.server_address[1]}"
    try:
        line = _join_fails(scenario, tmp_path, address)
    finally:
        server.shutdown()
        server.server_close()
    assert f"could not join the Ray cluster at {address}: what listens there is not a Ray head" in line
    assert "6379" in line


def test_fanout_benchmark_reports_every_engine(small_piles):
    """benchmarks/fanout.py --quick on the small piles: the commands' own worker functions on 1
    worker, 2 Ray actors, the old pool and a joined Ray, and the figures the README quotes."""
    scenario, _ = small_piles
    proc = subprocess.run([sys.executable, str(REPO_ROOT / "benchmarks" / "fanout.py"), "--quick", "--pile-scenario",
                           str(scenario), "--json"], capture_output=True, text=True, timeout=900, cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = last_json(proc.stdout)
    assert out["piles"] == 2 and out["demos"] == 2 and out["repeats"] == 1
    for kind in ("piles", "demos"):
        rate, old = out[f"{kind}_per_minute"], out[f"{kind}_per_minute_old_pool"]["2"]
        assert rate["1"] > 0 and rate["2"] > 0 and old > 0
        assert out[f"{kind}_ray_over_old_pool_2"] == pytest.approx(rate["2"] / old, rel=0.01)
        assert out[f"{kind}_ray_over_old_pool_2_each_turn"] == [pytest.approx(out[f"{kind}_ray_over_old_pool_2"],
                                                                               abs=0.002)]  # one turn: the same run
        for engine in ("2", "old_pool_2", "joined_2"):
            seconds = out[f"{kind}_seconds"][engine]
            assert seconds["start_s"] > 0 and seconds["run_s"] > 0
            assert seconds["total_s"] == pytest.approx(seconds["start_s"] + seconds["run_s"] + seconds["stop_s"], abs=0.05)
    assert 0 < out["overhead_ms_per_task"] and 0 < out["overhead_fraction_of_pile"] < 0.05
    assert "Ray's cost per task" in proc.stdout
