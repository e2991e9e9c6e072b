"""evaluate_policy: closed-loop episodes of a task (task 2 by default, any task file with --task)
from held-out initial states, for the modes measured in the same run on the same seeds:

  scripted      the demonstrator that taught the policy (the upper bound)
  lstm          the combined LSTM alone, on camera images and the robot's own state
  hierarchical  the task controller learned from the demonstrations chooses each grasp and place
                skill from the task state it perceives (--skills: grasp skills + places.json)
  fixed_order   the same skills in the hand-written stand-in's order and time: the demonstrated
                order, each grasp next_grasp_wait after the last skill, no retry
  privileged    a diagnostic: the same learner fed the objects' true poses (--privileged-policy),
                the learner's upper bound; never a vision result
  bc_rnn, act   the peer learners on the same true poses (diagnostics too): robomimic's BC-RNN
                (--bc-rnn) and LeRobot's ACT (--act), trained by their own code (train_peer.py)

Episode i uses seed S + i (object placement as in recording, so seeds the demonstrations never
used are initial states the policy never saw). The same task predicates judge every mode.
"""

import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hmlfd.cli import ArgumentParser, non_negative_float, non_negative_int, positive_float, positive_int, print_json, run
from hmlfd.errors import HmlfdError
from hmlfd.files import check_writable
from hmlfd.world.geometry import NEAR_RANGE_M
from hmlfd.parallel import add_fanout_arguments, worker_pool
from hmlfd.replay.episode import (
    HIERARCHY_MODES, MODES, PEER_MODES, ReplayResult, build_replay_diagram, run_replay_episode)
from hmlfd.replay.perturb import PERTURBATIONS
from hmlfd.replay.pose_error import PoseError
from hmlfd.resume import ResumableRun, fingerprint, text_fingerprint
from hmlfd.world.scenario import add_scenario_arguments, scenario_from_args, scenario_from_yaml, scenario_to_yaml

DEFAULT_SEED = 100_000  # far from the demonstrations' seeds (0 and up)
DEFAULT_MODES = ("scripted", "lstm", "hierarchical")
DIAGNOSTIC_MODES = ("privileged", *PEER_MODES)
PEER_OPTIONS = {mode: f"--{mode.replace('_', '-')}" for mode in PEER_MODES}  # bc_rnn: --bc-rnn


def make_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="evaluate_policy.py",
        description="Run a task (task 2 unless --task) in closed loop from held-out initial states for the scripted teacher, the LSTM "
        "alone, the hierarchy (its learned task controller, grasp and place skills) and its hand-written stand-in, and report "
        "full-task and per-step success rates.",
        epilog="Episode i uses seed S + i for every mode. An interrupted run (Ctrl-C, kill) reports the episodes "
        "it finished, and --resume goes on with it. Example: evaluate_policy.py --policy runs/demo/policy --skills runs/demo/skills "
        "--episodes 50 --seed 100000 --workers 2 --json",
    )
    p.add_argument("--policy", type=Path, help="policy bundle folder (train_policy.py --out); needed by lstm")
    p.add_argument("--privileged-policy", type=Path, help="bundle trained with --observation privileged; needed by "
                   "privileged (the diagnostic)")
    p.add_argument("--bc-rnn", type=Path, metavar="DIR", help="robomimic BC-RNN folder (train_peer.py --library "
                   "robomimic --out); needed by bc_rnn (a diagnostic: true poses)")
    p.add_argument("--act", type=Path, metavar="DIR", help="LeRobot ACT folder (train_peer.py --library lerobot "
                   "--out); needed by act (a diagnostic: true poses)")
    p.add_argument("--skills", type=Path, help="skill library (<library>/<object>/gpn.pt, and places.json from learn_places.py); "
                   "needed by hierarchical and fixed_order")
    p.add_argument("--episodes", type=positive_int, default=50, help="episodes per mode (default 50)")
    p.add_argument("--seed", type=non_negative_int, default=DEFAULT_SEED,
                   help=f"seed of the first episode (default {DEFAULT_SEED}); use seeds no demonstration used")
    p.add_argument("--modes", default=",".join(DEFAULT_MODES),
                   help=f"comma-separated subset of {','.join(MODES)} (default {','.join(DEFAULT_MODES)})")
    add_scenario_arguments(p)
    p.add_argument("--seconds", type=positive_float, help="simulate each episode at most this long (default: the scenario's "
                   "max_episode_time; a learned episode also ends after hierarchy.stall_time without progress)")
    add_fanout_arguments(p)
    p.add_argument("--out", type=Path, help="also write the JSON summary to this file, rewritten after every finished "
                   "episode (complete: false until the last), so that a stopped run can go on with --resume")
    p.add_argument("--pose-bias", type=non_negative_float, default=0.0, metavar="M",
                   help="privileged mode: move each object's position by an error drawn once per episode (std per "
                   "axis, m), as a perception stage that is off the same way all episode would (default 0)")
    p.add_argument("--pose-noise", type=non_negative_float, default=0.0, metavar="M",
                   help="privileged mode: and by an error drawn anew every control tick (std per axis, m), as a "
                   "perception stage that jitters (default 0); with both, how well objects must be located")
    p.add_argument("--perturb", choices=PERTURBATIONS, help="change the world once in each episode, at a moment drawn from "
                   "its seed (the same for every mode): take_held takes the held object out of the gripper during a "
                   "carry and sets it down in its start region; move_back moves a placed object back into its start "
                   "region (replay/perturb.py). The scripted teacher is then the one that answers from any state")
    p.add_argument("--resume", type=Path, metavar="FILE", help="go on with the stopped run whose --out this was: its "
                   "finished episodes are kept, the rest are run, and FILE (or --out) gets the whole; refused if "
                   "the arguments, scenario, policy or skills differ")
    p.add_argument("--figure", type=Path, help="save a bar chart of per-step success by mode (PNG)")
    p.add_argument("--json", action="store_true", help="print one JSON summary as the last line of stdout")
    return p


def parse_modes(text: str) -> list[str]:
    modes = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in modes if m not in MODES]
    if unknown or not modes:
        raise HmlfdError(f"--modes: unknown {', '.join(unknown) or '(none given)'} (choose from {', '.join(MODES)})")
    return list(dict.fromkeys(modes))


class EpisodeRunner:
    """The diagrams of one process, built once per mode on first use."""

    def __init__(self, scenario, policy: Path | None, skills: Path | None, seconds: float | None = None,
                 privileged_policy: Path | None = None, pose_error: PoseError = PoseError(), perturb: str | None = None,
                 peers: dict | None = None):
        self.scenario, self.policy, self.skills, self.seconds = scenario, policy, skills, seconds
        self.privileged_policy, self.pose_error, self.perturb = privileged_policy, pose_error, perturb
        self.peers = dict(peers or {})  # peer mode -> its training folder
        self._bundles = {}
        self._diagrams = {}

    def bundle(self, mode: str):
        path = self.privileged_policy if mode == "privileged" else self.policy
        if mode == "scripted" or mode in HIERARCHY_MODES or mode in PEER_MODES:
            return None
        if path not in self._bundles:
            from hmlfd.learning.bundle import load_bundle

            self._bundles[path] = load_bundle(path)
        return self._bundles[path]

    def diagram(self, mode: str):
        if mode not in self._diagrams:
            peer = None
            if mode in PEER_MODES:
                from hmlfd.peers.policies import load_peer_policy

                peer = load_peer_policy(mode, self.peers.get(mode))
            self._diagrams[mode] = build_replay_diagram(self.scenario, mode, self.bundle(mode), self.skills,
                                                        pose_error=self.pose_error if mode == "privileged" else None,
                                                        reactive_teacher=self.perturb is not None, peer=peer)
        return self._diagrams[mode]

    def __call__(self, mode: str, seed: int) -> ReplayResult:
        return run_replay_episode(self.diagram(mode), seed, until=self.seconds, perturb=self.perturb)


_WORKER_RUNNER = None


def _init_worker(scenario_yaml: str, policy, skills, seconds, privileged_policy, pose_error, perturb, peers) -> None:
    import torch

    torch.set_num_threads(1)  # one simulation per core; torch's own threads would thrash
    global _WORKER_RUNNER
    _WORKER_RUNNER = EpisodeRunner(scenario_from_yaml(scenario_yaml), policy, skills, seconds, privileged_policy, pose_error,
                                   perturb, peers)


def _worker_episode(job):
    return _WORKER_RUNNER(*job)


def summarize(records: list[dict], modes: list[str], num_steps: int, pose_error: PoseError = PoseError()) -> dict:
    """Per mode: n, full-task success rate, per-step success, the mean simulated time of every
    episode and of the successful ones (how long the task takes when it is done), from
    `episode_record`s of a task of `num_steps` steps."""
    summary = {}
    for mode in modes:
        mine = [r for r in records if r["mode"] == mode]
        n = len(mine)
        steps = np.array([r["step_success"] for r in mine]).reshape(n, num_steps) if n else np.zeros((0, num_steps))
        summary[mode] = {
            "n": n,
            "success_rate": float(np.mean([r["success"] for r in mine])) if n else None,
            "step_success": [float(v) for v in (steps == 1).mean(axis=0)] if n else [None] * num_steps,
            "mean_sim_time": float(np.mean([r["sim_time"] for r in mine])) if n else None,
            "mean_success_sim_time": _mean_or_none([r["sim_time"] for r in mine if r["success"]]),
            "perturbed": sum(bool(r.get("perturbation")) for r in mine),
        }
        if mode in PEER_MODES and n:  # the peer's policy alone, a tick, in the evaluation's process
            summary[mode]["policy_latency_ms"] = _mean_or_none([1000 * r["policy_latency_s"] for r in mine
                                                                if r.get("policy_latency_s") is not None])
        located = [r["locating"] for r in mine if r.get("locating")]
        if located:  # the locating head in closed loop: means over the episodes that saw each object
            summary[mode]["locating"] = {
                name: {key: _mean_or_none([e[name][key] for e in located]) for key in LOCATING_KEYS}
                for name in located[0]}
        if mode in DIAGNOSTIC_MODES:
            summary[mode]["diagnostic"] = "true object poses in place of camera features; not a vision result"
            if mode == "privileged" and pose_error.any:
                summary[mode]["diagnostic"] = (f"object poses with a located error (bias {pose_error.bias} m, noise "
                                               f"{pose_error.noise} m per axis) in place of camera features; not a vision result")
    return summary


LOCATING_KEYS = ("error_cm", "near_error_cm", "near_bias_cm")


def _mean_or_none(values) -> float | None:
    values = [v for v in values if v is not None]
    return round(float(np.mean(values)), 2) if values else None


def print_table(summary: dict, step_names) -> None:
    head = f"{'mode':<13} {'task':>7} " + " ".join(f"{i + 1}:{name[:10]:>10}" for i, name in enumerate(step_names))
    print(head)
    for mode, s in summary.items():
        if not s["n"]:
            continue
        steps = " ".join(f"{v * 100:>12.0f}%" for v in s["step_success"])
        print(f"{mode + ('*' if mode in DIAGNOSTIC_MODES else ''):<13} {s['success_rate'] * 100:>6.0f}% {steps}   (n={s['n']})")
    done = [f"{mode} {s['mean_success_sim_time']:.1f} s" for mode, s in summary.items()
            if s["n"] and s.get("mean_success_sim_time") is not None]
    if done:
        print("mean simulated time of a successful episode: " + ", ".join(done))
    if any(m in DIAGNOSTIC_MODES and s["n"] for m, s in summary.items()):
        print("* a diagnostic, not a vision result: the learner fed the objects' true poses")
    for mode, s in summary.items():
        if s.get("locating"):
            print(f"{mode}: locating head in closed loop, where each object was in view (within "
                  f"{100 * NEAR_RANGE_M:.0f} cm of the camera; per-episode bias there): " + ", ".join(
                      f"{name} {_cm(v['error_cm'])} ({_cm(v['near_error_cm'])}; {_cm(v['near_bias_cm'])})"
                      for name, v in s["locating"].items()))


def _cm(value) -> str:
    return "-" if value is None else f"{value:.1f} cm"


def save_figure(summary: dict, path: Path, step_names, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4))
    modes = [m for m, s in summary.items() if s["n"]]
    width = 0.8 / max(len(modes), 1)
    x = np.arange(len(step_names) + 1)
    for k, mode in enumerate(modes):
        s = summary[mode]
        ax.bar(x + k * width, [*s["step_success"], s["success_rate"]], width, label=f"{mode}{' (diagnostic)' if mode in DIAGNOSTIC_MODES else ''} (n={s['n']})")
    ax.set_xticks(x + width * (len(modes) - 1) / 2, [f"{i + 1} {n}" for i, n in enumerate(step_names)] + ["full task"],
                  rotation=20, ha="right")
    if title:
        ax.set_title(title, fontsize=9, loc="left")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)  # beside the bars, clear of the title
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    args = make_parser().parse_args(argv)
    modes = parse_modes(args.modes)
    learned = [m for m in modes if m == "lstm"]
    if learned and args.policy is None:
        raise HmlfdError(f"--policy is needed for mode {learned[0]}")
    if "privileged" in modes and args.privileged_policy is None:
        raise HmlfdError("--privileged-policy is needed for mode privileged (train_policy.py --observation privileged)")
    peers = {m: getattr(args, m) for m in PEER_MODES if m in modes}
    for mode, path in peers.items():
        if path is None:
            raise HmlfdError(f"{PEER_OPTIONS[mode]} is needed for mode {mode} (train_peer.py --out)")
    hierarchy = [m for m in modes if m in HIERARCHY_MODES]
    if hierarchy and args.skills is None:
        raise HmlfdError(f"--skills is needed for mode {hierarchy[0]}")
    pose_error = PoseError(args.pose_bias, args.pose_noise)
    if pose_error.any and "privileged" not in modes:
        raise HmlfdError("--pose-bias and --pose-noise are for mode privileged (add it to --modes)")
    scenario = scenario_from_args(args)
    step_names = list(scenario.task.step_names())
    for path, option in ((args.out, "--out"), (args.resume, "--resume"), (args.figure, "--figure")):
        if path:
            check_writable(path, option)
    uses = {"policy": bool(learned), "privileged_policy": "privileged" in modes, "skills": bool(hierarchy),
            **{mode: mode in peers for mode in PEER_MODES}}
    identity = {"modes": modes, "seed": args.seed, "num_episodes": args.episodes, "seconds": args.seconds,
                **({"perturb": args.perturb} if args.perturb else {}),
                **({"pose_error": [pose_error.bias, pose_error.noise]} if pose_error.any else {}),
                "scenario": text_fingerprint(scenario_to_yaml(scenario)),
                **{k: fingerprint(getattr(args, k)) if used else None for k, used in uses.items()}}
    run = ResumableRun(identity, "episodes", lambda e: (e["mode"], e["seed"]), args.out, args.resume)
    jobs = [(mode, args.seed + i) for i in range(args.episodes) for mode in modes]
    if run.finished:
        print(f"resuming {args.resume}: {len(run.records(jobs))} of {len(jobs)} episodes already finished")
    start = time.perf_counter()

    def document(interrupted: bool) -> dict:
        records = run.records(jobs)
        return {
            "num_episodes": args.episodes,
            "seed": args.seed,
            "policy": str(args.policy) if args.policy else None,
            "privileged_policy": str(args.privileged_policy) if args.privileged_policy else None,
            "skills": str(args.skills) if args.skills else None,
            **{mode: str(path) for mode, path in peers.items()},
            "pose_error": {"bias": pose_error.bias, "noise": pose_error.noise},
            "task": scenario.task.name,
            "task_file": scenario.task_file,
            "perturb": args.perturb,
            "modes": summarize(records, modes, len(step_names), pose_error),
            "step_names": step_names,
            "episodes": records,
            "wall_time": round(time.perf_counter() - start, 1),
            "interrupted": interrupted,
            "complete": len(records) == len(jobs),
        }

    def finished(result: ReplayResult) -> None:
        run.add(episode_record(result))
        run.save(document(interrupted=False))

    _, interrupted, wall = evaluate_episodes(scenario, modes, args.seed, args.episodes, args.workers, args.policy,
                                             args.skills, args.privileged_policy, args.seconds, with_wall=True,
                                             skip=set(run.finished), on_result=finished, pose_error=pose_error,
                                             perturb=args.perturb, peers=peers)
    out = run.with_identity(document(interrupted))
    records = out["episodes"]
    print(f"{len(records)} of {len(jobs)} episodes, {wall:.0f} s in this run (seeds {args.seed}..{args.seed + args.episodes - 1})"
          + (" - interrupted" if interrupted else ""))
    print(f"task {scenario.task.name} ({scenario.task_file})" + (f", perturbed: {args.perturb}" if args.perturb else ""))
    print_table(out["modes"], step_names)
    if args.figure and records:
        save_figure(out["modes"], args.figure, step_names, f"task {scenario.task.name}")
        print(f"figure: {args.figure}")
    run.save(out)
    if interrupted and run.out is not None:
        print(f"go on with: evaluate_policy.py ... --resume {run.out} (the same arguments)", file=sys.stderr)
    if args.json:
        print_json(out)
    return 130 if interrupted else 0


def episode_record(r: ReplayResult) -> dict:
    """One finished episode as the JSON keeps it (and summarize reads it)."""
    return {"mode": r.mode, "seed": int(r.seed), "success": bool(r.success), "step_success": r.step_success.tolist(),
            "sim_time": round(r.sim_time, 2), "wall_time": round(r.wall_time, 2), "message": r.message,
            "events": [[round(t, 2), m] for t, m in r.events], "final_positions": r.final_positions,
            **({"perturbation": r.perturbation} if r.perturbation else {}),
            **({"locating": r.locating} if r.locating is not None else {}),
            **({"policy_latency_s": round(r.policy_latency_s, 5)} if r.policy_latency_s is not None else {})}


def evaluate_episodes(scenario, modes, seed: int, episodes: int, workers: int = 1, policy: Path | None = None,
                      skills: Path | None = None, privileged_policy: Path | None = None, seconds: float | None = None,
                      with_wall: bool = False, skip: set = frozenset(), on_result=None,
                      pose_error: PoseError = PoseError(), perturb: str | None = None, peers: dict | None = None):
    """Episodes seed .. seed + episodes - 1 of every mode but the (mode, seed) jobs in `skip`,
    with a progress bar: (results, interrupted[, wall seconds]); `on_result(result)` is called
    as each finishes; `perturb` changes each episode's world once (replay/perturb.py). A bad
    bundle or skill library fails in one line before any episode;
    Ctrl-C stops early and keeps the results so far."""
    runner = EpisodeRunner(scenario, policy, skills, seconds, privileged_policy, pose_error, perturb, peers)
    for mode in modes:
        runner.diagram(mode)
    jobs = [(mode, seed + i) for i in range(episodes) for mode in modes if (mode, seed + i) not in skip]
    results: list[ReplayResult] = []
    start = time.perf_counter()
    bar = tqdm(total=len(jobs), desc="episodes", unit="ep", dynamic_ncols=True)
    interrupted = False

    def finished(r: ReplayResult) -> None:
        results.append(r)
        _progress(bar, r)
        if on_result is not None:
            on_result(r)

    try:
        if workers > 1 and jobs:
            with worker_pool(workers, _init_worker, (scenario_to_yaml(scenario), policy, skills, seconds,
                                                     privileged_policy, pose_error, perturb, peers)) as pool:
                for r in pool.imap(_worker_episode, jobs):
                    finished(r)
        else:
            for job in jobs:
                finished(runner(*job))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    wall = time.perf_counter() - start
    return (results, interrupted, wall) if with_wall else (results, interrupted)


def _progress(bar, r: ReplayResult) -> None:
    passed = int(np.sum(r.step_success == 1))
    bar.update(1)
    steps = len(r.step_success)
    bar.set_postfix(mode=r.mode, seed=str(r.seed), steps=f"{passed}/{steps}", sim_s=round(r.sim_time, 1))
    if not r.success:
        tqdm.write(f"{r.mode} seed {r.seed}: {passed}/{steps} steps; {r.message}")


def cli() -> None:
    run(main)
