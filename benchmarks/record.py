#!/usr/bin/env python3
"""Recording speed: wall seconds per demonstration, real-time factor (simulated / wall
seconds), and milliseconds per camera frame for each camera, on this machine. The baseline in
the same run is the physics alone: the same station simulated for the same time with the arm
holding still and no camera evaluated."""

import argparse
import json
import time

import numpy as np
from pydrake.systems.analysis import Simulator

from hmlfd import DEFAULT_SCENARIO
from hmlfd.recording.episode import build_record_diagram, run_episode
from hmlfd.world.episodes import sample_episode, set_episode_world
from hmlfd.world.scenario import load_scenario
from hmlfd.world.station import build_station, set_robot_at_home, station_handles


def camera_ms(scenario, frames):
    station = build_station(scenario)
    context = station.CreateDefaultContext()
    h = station_handles(station, scenario)
    plant_context = station.GetMutableSubsystemContext(h.plant, context)
    q = np.array(scenario.station.arm.home)
    out = {}
    for cam in scenario.station.cameras:
        port = station.GetOutputPort(cam.rgb_port or cam.depth_port)
        h.plant.SetPositions(plant_context, h.arm, q)
        port.Eval(context)  # the first frame sets up the renderer
        t0 = time.perf_counter()
        for k in range(frames):
            h.plant.SetPositions(plant_context, h.arm, q + 0.001 * (k % 7))  # invalidates the image
            port.Eval(context)
        out[cam.config.name] = (time.perf_counter() - t0) / frames * 1e3
    return out


def physics_only_rtf(scenario, spec, sim_time):
    station = build_station(scenario)
    context = station.CreateDefaultContext()
    set_robot_at_home(station, context, scenario)
    h = station_handles(station, scenario)
    plant_context = station.GetMutableSubsystemContext(h.plant, context)
    set_episode_world(h.plant, plant_context, scenario.task, spec)
    station.GetInputPort("joint_command").FixValue(context, scenario.station.arm.home)
    station.GetInputPort("gripper_command").FixValue(context, [scenario.station.gripper.max_opening])
    sim = Simulator(station, context)
    t0 = time.perf_counter()
    sim.AdvanceTo(sim_time)
    return sim_time / (time.perf_counter() - t0)


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--demos", type=int, default=3)
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--quick", action="store_true", help="a small size: 1 demonstration, 20 frames (a test runs it)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    if args.quick:
        args.demos, args.frames = 1, 20
    scenario = load_scenario(DEFAULT_SCENARIO)
    rd = build_record_diagram(scenario)
    walls, sims = [], []
    for seed in range(args.demos):
        r = run_episode(rd, sample_episode(scenario, 1000 + seed))
        walls.append(r.wall_time)
        sims.append(r.sim_time)
        print(f"demo {seed}: {r.sim_time:.1f} s simulated in {r.wall_time:.1f} s wall ({r.message})", flush=True)
    rtf = float(np.sum(sims) / np.sum(walls))
    physics = physics_only_rtf(scenario, sample_episode(scenario, 1000), 10.0)
    cams = camera_ms(scenario, args.frames)
    print(f"wall per demonstration   {np.mean(walls):7.1f} s  (mean of {args.demos})")
    print(f"real-time factor          {rtf:7.2f}   (physics alone: {physics:.2f}; ratio {rtf / physics:.2f})")
    for name, ms in cams.items():
        print(f"camera {name:18s} {ms:7.2f} ms per 128x128 frame")
    if args.json:
        print(json.dumps({
            "wall_s_per_demo": float(np.mean(walls)),
            "sim_s_per_demo": float(np.mean(sims)),
            "real_time_factor": rtf,
            "physics_only_real_time_factor": physics,
            "ratio_vs_physics_only": rtf / physics,
            "ms_per_camera_frame": cams,
        }, sort_keys=True))


if __name__ == "__main__":
    main()
