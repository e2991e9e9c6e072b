"""Every benchmark in benchmarks/ runs at its small size (--quick), so that a format change
cannot leave one behind (piles.py and fanout.py have their own tests in test_piles.py and
test_fanout.py); and `make bench` runs every one of them."""

import json
import re
import subprocess
import sys

import pytest

from conftest import REPO_ROOT

BENCHMARKS = REPO_ROOT / "benchmarks"
TESTED_ELSEWHERE = {"piles.py": "test_piles.py", "fanout.py": "test_fanout.py"}


def _quick(name: str) -> tuple[dict, str]:
    proc = subprocess.run([sys.executable, str(BENCHMARKS / name), "--quick", "--json"], capture_output=True, text=True,
                          timeout=600, cwd=REPO_ROOT)
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stdout


def test_every_benchmark_is_run_by_make_bench_and_by_a_test():
    on_disk = {p.name for p in BENCHMARKS.glob("*.py")}
    in_make = set(re.findall(r"benchmarks/(\w+\.py)", (REPO_ROOT / "Makefile").read_text()))
    assert on_disk == in_make
    here = set(re.findall(r'"(\w+\.py)"', (REPO_ROOT / "tests" / "test_benchmarks.py").read_text())) & on_disk
    assert on_disk == here | set(TESTED_ELSEWHERE)
    for name, test in TESTED_ELSEWHERE.items():
        assert f"benchmarks\" / \"{name}\"" in (REPO_ROOT / "tests" / test).read_text()


def test_ik_benchmark_quick():
    out, _ = _quick("ik.py")
    assert out["num_poses"] == 200
    solvers = out["solvers"]
    assert solvers["ur_analytic"]["solve_rate"] == 1.0 and solvers["ur_analytic"]["mean_time_vs_ur_analytic"] == 1.0
    assert all(0.0 < s["solve_rate"] <= 1.0 and s["mean_ms"] > 0 for s in solvers.values())


def test_record_benchmark_quick():
    out, _ = _quick("record.py")
    assert set(out["ms_per_camera_frame"]) == {"wrist_left", "wrist_right", "wrist_depth"}
    assert out["real_time_factor"] > 0 and out["physics_only_real_time_factor"] > out["real_time_factor"]
    assert out["ratio_vs_physics_only"] == pytest.approx(out["real_time_factor"] / out["physics_only_real_time_factor"])


def test_gpn_benchmark_quick():
    """Builds a grasp proposal from a real pile's header the way training does (the skill's
    opening and mirrors included) and times it on random weights of each preset."""
    out, stdout = _quick("gpn.py")
    assert set(out["ms_per_image_by_preset"]) == {"default", "thesis"}
    assert all(ms > 0 for ms in out["ms_per_image_by_preset"].values()) and out["piles_per_minute"] > 0
    assert "ms per depth image" in stdout


def test_train_benchmark_quick():
    out, _ = _quick("train.py")
    default = out["presets"]["default"]
    assert default["encoder_samples_per_s"] > 0 and default["lstm_samples_per_s"] > 0 and default["step_ms"] > 0
    assert default["parameters"] > 1e6


def test_replay_benchmark_quick():
    out, _ = _quick("replay.py")
    assert out["simulated_s"] == 1.0 and out["chunk"] == 10 and out["real_time_factor"] > 0
    assert set(out["step_ms"]) == {"render", "encoder", "lstm", "ensemble", "tcp_ik", "physics"}
    assert out["loop_ms_per_step"] > out["step_ms"]["encoder"]
