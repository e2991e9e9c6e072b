#!/usr/bin/env python3
"""Closed-loop replay speed on this machine: the learned controller (encoder + combined LSTM)
drives the station at 10 Hz with its wrist stereo cameras rendering, from the initial state of
one episode seed. Prints the real-time factor (simulated / wall seconds) and the milliseconds of
one 10 Hz step split into rendering (both stereo images), encoder, LSTM step (its action-chunk
head included), temporal ensembling of the chunks, a tcp-frame policy's poses and IK solves
(tcp_ik), and physics (the station alone, same command
rate, no cameras), each measured on its own in the same run.

With --skills the hierarchical mode (grasp and place skills on the wrist depth image) is timed too, on
the same seed and length.

Without --policy the weights are random with identity normalization: speed depends only on the
preset, not on the weights. Measure on otherwise idle cores."""

import argparse
import json
import time

import numpy as np
import torch

from hmlfd import DEFAULT_SCENARIO
from hmlfd.learning.bundle import PolicyBundle, PolicyConfig, load_bundle
from hmlfd.learning.encoder import ENCODER_PRESETS, StereoDepthEncoder
from hmlfd.learning.recurrent import PolicyNormalization, RecurrentConfig, RecurrentPolicy
from hmlfd.replay.controller import temporal_ensemble
from hmlfd.replay.episode import build_replay_diagram, run_replay_episode
from hmlfd.world.scenario import load_scenario
from hmlfd.world.episodes import sample_episode
from hmlfd.world.station import set_robot_configuration
from record import physics_only_rtf  # benchmarks/record.py, beside this file


def random_bundle(preset: str, chunk: int) -> PolicyBundle:
    recurrent = RecurrentConfig(chunk=chunk)
    cfg = PolicyConfig(preset=preset, encoder=ENCODER_PRESETS[preset], recurrent=recurrent,
                       filter_window=PolicyConfig.filter_window if chunk == 1 else 1)
    n, m = recurrent.input_dim, recurrent.output_dim
    norm = PolicyNormalization(np.zeros(n), np.ones(n), np.zeros(m), np.full(m, 1e-3))
    return PolicyBundle(cfg, StereoDepthEncoder(cfg.encoder).eval(), RecurrentPolicy(recurrent).eval(), norm)


def ensemble_ms(chunk: int, repeats: int) -> float:
    """ACT's temporal ensembling of `chunk` stored chunks, once per 10 Hz step."""
    chunks = np.random.default_rng(0).normal(size=(chunk, chunk, 7))
    start = time.perf_counter()
    for _ in range(repeats):
        temporal_ensemble(chunks, chunk, 0.1)
    return 1e3 * (time.perf_counter() - start) / repeats


def tcp_ms(bundle: PolicyBundle, home, repeats: int) -> float:
    """A tcp-frame policy's own work per step: its chunks seen from the tcp now, and two
    closed-form IK solves (this tick's target and the next's); 0 for a joint-space policy."""
    if bundle.config.recurrent.joint_target != "tcp":
        return 0.0
    from hmlfd.kinematics.poses import relative_poses, vector_poses
    from hmlfd.kinematics.ur10_ik import Ur10Kinematics

    kinematics = Ur10Kinematics.from_vector(bundle.config.kinematics)
    k = bundle.config.recurrent.chunk
    joints = np.asarray(home, dtype=float)[None]
    stored = np.zeros((k, k, 6))
    target = np.array([[0.01, 0.0, 0.01, 0.0, 0.0, 0.02]])
    start = time.perf_counter()
    for _ in range(repeats):
        now = kinematics.tcp_matrices(joints)[0]
        relative_poses(now, vector_poses(stored))
        kinematics.solve_relative(joints, target)
        kinematics.solve_relative(joints, target)
    return 1e3 * (time.perf_counter() - start) / repeats


def render_ms_per_step(rd, seed: int, repeats: int) -> float:
    """Both stereo images rendered anew (the arm moved between renders)."""
    context = rd.diagram.CreateDefaultContext()
    station_context = rd.station.GetMyMutableContextFromRoot(context)
    rng = np.random.default_rng(seed)
    ports = [rd.station.GetOutputPort(n) for n in ("rgb_left", "rgb_right")]
    home = np.asarray(rd.scenario.station.arm.home, float)
    total = 0.0
    for k in range(repeats + 1):
        set_robot_configuration(rd.station, station_context, rd.scenario, home + rng.uniform(-0.05, 0.05, 6),
                                rd.scenario.station.gripper.max_opening)
        start = time.perf_counter()
        for port in ports:
            port.Eval(station_context)
        if k:  # the first render builds the renderer's pipelines
            total += time.perf_counter() - start
    return 1e3 * total / repeats


def inference_ms(bundle: PolicyBundle, repeats: int) -> tuple[float, float]:
    rgb = torch.randint(0, 256, (1, 128, 128, 3), dtype=torch.uint8)
    x = torch.randn(1, 1, bundle.config.recurrent.input_dim)
    with torch.no_grad():
        bundle.encoder.features(rgb, rgb)
        start = time.perf_counter()
        for _ in range(repeats):
            bundle.encoder.features(rgb, rgb)
        encoder = (time.perf_counter() - start) / repeats
        state = None
        start = time.perf_counter()
        for _ in range(repeats):
            _, state = bundle.controller(x, state)
        lstm = (time.perf_counter() - start) / repeats
    return 1e3 * encoder, 1e3 * lstm


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", help="policy bundle folder (default: random weights of --preset)")
    p.add_argument("--skills", help="skill library (grasp skills, places.json): also time the hierarchical mode")
    p.add_argument("--preset", default="default", choices=sorted(ENCODER_PRESETS))
    p.add_argument("--chunk", type=int, default=10, help="action chunk of the random-weight policy (default 10; "
                   "a --policy brings its own)")
    p.add_argument("--seconds", type=float, default=10.0, help="simulated seconds of closed-loop replay")
    p.add_argument("--seed", type=int, default=100000)
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--quick", action="store_true", help="a small size: 1 s of replay, 5 repeats (a test runs it)")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = p.parse_args()
    if args.quick:
        args.seconds, args.repeats = 1.0, 5
    torch.set_num_threads(2)
    scenario = load_scenario(DEFAULT_SCENARIO)
    bundle = load_bundle(args.policy) if args.policy else random_bundle(args.preset, args.chunk)
    chunk = bundle.config.recurrent.chunk
    rd = build_replay_diagram(scenario, "lstm", bundle)
    run_replay_episode(rd, args.seed, until=0.2)  # warm-up: renderer pipelines, torch kernels
    result = run_replay_episode(rd, args.seed, until=args.seconds)
    rtf = result.sim_time / result.wall_time
    step_ms = {"render": render_ms_per_step(rd, args.seed, args.repeats)}
    step_ms["encoder"], step_ms["lstm"] = inference_ms(bundle, args.repeats)
    step_ms["ensemble"] = ensemble_ms(chunk, args.repeats)
    step_ms["tcp_ik"] = tcp_ms(bundle, scenario.station.arm.home, args.repeats)
    # the station alone, holding still with the objects in place, no camera read
    step_ms["physics"] = 100.0 / physics_only_rtf(scenario, sample_episode(scenario, args.seed), args.seconds)
    total = 1e3 * result.wall_time / (result.sim_time * 10)
    print(f"closed-loop replay ({bundle.config.preset}, chunk {chunk}{', ' + args.policy if args.policy else ', random weights'}): "
          f"{result.sim_time:.1f} s simulated in {result.wall_time:.1f} s, real-time factor {rtf:.2f}")
    print(f"one 10 Hz step: {total:.1f} ms in the loop; measured apart: " +
          ", ".join(f"{k} {v:.2f} ms" for k, v in step_ms.items()) + f" (sum {sum(step_ms.values()):.1f} ms)")
    figures = {"real_time_factor": rtf, "step_ms": step_ms, "loop_ms_per_step": total,
               "preset": bundle.config.preset, "chunk": chunk, "simulated_s": result.sim_time}
    if args.skills:
        rd_h = build_replay_diagram(scenario, "hierarchical", skills=args.skills)
        run_replay_episode(rd_h, args.seed, until=0.2)
        result_h = run_replay_episode(rd_h, args.seed, until=args.seconds)
        figures["hierarchical_real_time_factor"] = result_h.sim_time / result_h.wall_time
        figures["hierarchical_skill_events"] = len(result_h.events)
        print(f"hierarchical: {result_h.sim_time:.1f} s simulated in {result_h.wall_time:.1f} s, real-time factor "
              f"{figures['hierarchical_real_time_factor']:.2f} ({len(result_h.events)} skill events), "
              f"{figures['hierarchical_real_time_factor'] / rtf:.2f}x the LSTM alone's")
    if args.json:
        print(json.dumps(figures, sort_keys=True))


if __name__ == "__main__":
    main()
