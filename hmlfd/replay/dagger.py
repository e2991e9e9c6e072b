"""DAgger (Ross, Gordon, Bagnell 2011) with the teacher that answers from any state.

Each round rolls out the current policy from fresh seeds. The teacher (`ScriptedDemonstrator`
with expert=True) runs beside the learner in the same diagram and labels every state the arm
reaches; `CommandMixer` lets the teacher drive instead, in one-second windows drawn with
probability beta, which decays to 0 over the rounds. The recorder stores the learner's own
observations (images and true object poses included) with the teacher's commands as the
actions, in the demonstrations' layout, each episode marked with its round, mode and beta
(`source: dagger`). The policy is then retrained on the demonstrations and every round's
rollouts, and evaluated on held-out seeds.

Files in --out: dagger.h5 (every rollout), round_<r>/policy (each round's bundle), dagger.json
(the rounds so far) and success_by_round.png. Each is written atomically, so a run killed
mid-round keeps every finished rollout and the last finished policy.
"""

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from pydrake.systems.framework import DiagramBuilder, LeafSystem

from hmlfd.errors import HmlfdError
from hmlfd.files import write_text_atomically
from hmlfd.recording.episode import add_recorder, add_task_monitor, add_teacher
from hmlfd.replay.episode import ReplayDiagram, add_policy
from hmlfd.world.scenario import Scenario
from hmlfd.world.station import build_station

ROLLOUT_MODES = ("lstm", "privileged")  # the learners DAgger retrains (the hierarchy has no LSTM to aggregate for)
SWITCH_PERIOD = 1.0  # s: who drives (teacher or learner) is drawn anew this often
INTERVENE_DEVIATION = 0.08  # rad off the teacher's path at which it takes the arm for a window
ARM_DOF = 6


class CommandMixer(LeafSystem):
    """learner_joint_command, learner_gripper_command, expert_joint_command,
    expert_gripper_command, expert_deviation -> joint_command, gripper_command, expert_driving
    (1 or 0). Every `period` seconds the teacher takes the arm with probability beta, drawn from
    the episode's seed and the window's index; and it steps in for a window whenever the arm is
    more than `intervene` rad off its path (HG-DAgger's gate, with the teacher as the gatekeeper),
    so a rollout goes on past the learner's mistakes instead of ending in a knocked-over cup. The
    choice lives in the context's discrete state, beta and the seed in its numeric parameters
    (`set_episode`)."""

    def __init__(self, period: float = SWITCH_PERIOD, intervene: float = INTERVENE_DEVIATION, rate_hz: float = 10.0):
        super().__init__()
        self._period, self._intervene = float(period), float(intervene)
        for who in ("learner", "expert"):
            self.DeclareVectorInputPort(f"{who}_joint_command", ARM_DOF)
            self.DeclareVectorInputPort(f"{who}_gripper_command", 1)
        self.DeclareVectorInputPort("expert_deviation", 1)
        self._episode = self.DeclareNumericParameter(_vector([0.0, 0.0]))  # seed, beta
        self._driving = self.DeclareDiscreteState(1)
        self._intervened_until = self.DeclareDiscreteState(1)  # s
        self._drawn = self.DeclareDiscreteState(1)  # this window's draw
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, 0.0, self._draw)
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / rate_hz, 0.0, self._gate)
        self.DeclareInitializationDiscreteUpdateEvent(self._draw)
        tickets = {self.discrete_state_ticket(self._driving), self.all_input_ports_ticket()}
        self.DeclareVectorOutputPort("joint_command", ARM_DOF, lambda c, o: o.SetFromVector(self._pick(c, "joint")),
                                     prerequisites_of_calc=tickets)
        self.DeclareVectorOutputPort("gripper_command", 1, lambda c, o: o.SetFromVector(self._pick(c, "gripper")),
                                     prerequisites_of_calc=tickets)
        self.DeclareVectorOutputPort("expert_driving", 1, lambda c, o: o.SetFromVector(c.get_discrete_state(self._driving).get_value()),
                                     prerequisites_of_calc={self.discrete_state_ticket(self._driving)})

    def set_episode(self, context, seed: int, beta: float) -> None:
        if not 0.0 <= beta <= 1.0:
            raise HmlfdError(f"beta must be in [0, 1], got {beta}")
        context.get_mutable_numeric_parameter(self._episode).SetFromVector([float(seed), float(beta)])

    def _draw(self, context, discrete_state):
        seed, beta = context.get_numeric_parameter(self._episode).get_value()
        window = int(round(context.get_time() / self._period))
        teacher = np.random.default_rng([int(seed), 3, window]).random() < beta
        discrete_state.get_mutable_vector(self._drawn).SetFromVector([1.0 if teacher else 0.0])
        self._decide(context, discrete_state, teacher)

    def _gate(self, context, discrete_state):
        self._decide(context, discrete_state, context.get_discrete_state(self._drawn).get_value()[0] > 0.5)

    def _decide(self, context, discrete_state, drawn: bool):
        t = context.get_time()
        until = context.get_discrete_state(self._intervened_until).get_value()[0]
        if self._intervene > 0 and self.GetInputPort("expert_deviation").Eval(context)[0] > self._intervene:
            until = t + self._period
        discrete_state.get_mutable_vector(self._intervened_until).SetFromVector([until])
        discrete_state.get_mutable_vector(self._driving).SetFromVector([1.0 if drawn or t < until else 0.0])

    def _pick(self, context, what: str) -> np.ndarray:
        who = "expert" if context.get_discrete_state(self._driving).get_value()[0] > 0.5 else "learner"
        return self.GetInputPort(f"{who}_{what}_command").Eval(context)


def _vector(values):
    from pydrake.systems.framework import BasicVector

    return BasicVector(np.asarray(values, dtype=float))


def build_dagger_diagram(scenario: Scenario, mode: str, bundle, intervene: float = INTERVENE_DEVIATION) -> ReplayDiagram:
    """One function wires a DAgger rollout: station, the learned controller of `mode`, the
    teacher in expert mode beside it, the mixer between them and the station (`intervene` rad
    off the path hands the arm to the teacher; 0: never), the recorder of observations + the
    teacher's labels, and the task monitor."""
    if mode not in ROLLOUT_MODES:
        raise HmlfdError(f"DAgger rolls out {', '.join(ROLLOUT_MODES)}, not {mode!r}")
    builder = DiagramBuilder()
    station = builder.AddSystem(build_station(scenario))
    policy = add_policy(builder, station, scenario, mode, bundle)
    expert = add_teacher(builder, station, scenario, name="expert", expert=True)
    mixer = builder.AddNamedSystem("command_mixer", CommandMixer(intervene=intervene, rate_hz=scenario.recorder.rate_hz))
    builder.Connect(expert.GetOutputPort("deviation"), mixer.GetInputPort("expert_deviation"))
    builder.Connect(policy.joint_command, mixer.GetInputPort("learner_joint_command"))
    builder.Connect(policy.gripper_command, mixer.GetInputPort("learner_gripper_command"))
    builder.Connect(expert.GetOutputPort("joint_command"), mixer.GetInputPort("expert_joint_command"))
    builder.Connect(expert.GetOutputPort("gripper_command"), mixer.GetInputPort("expert_gripper_command"))
    builder.Connect(mixer.GetOutputPort("joint_command"), station.GetInputPort("joint_command"))
    builder.Connect(mixer.GetOutputPort("gripper_command"), station.GetInputPort("gripper_command"))
    # the labels are the teacher's commands, whoever drove
    # and its plan ahead, which labels a chunk's later actions where the learner drove
    recorder = add_recorder(builder, station, expert, scenario, name="rollout_recorder",
                            extra_inputs={"expert_driving": 1, "plan_ahead": expert.GetOutputPort("plan_ahead").size()})
    builder.Connect(mixer.GetOutputPort("expert_driving"), recorder.GetInputPort("expert_driving"))
    builder.Connect(expert.GetOutputPort("plan_ahead"), recorder.GetInputPort("plan_ahead"))
    monitor = add_task_monitor(builder, station, scenario)
    diagram = builder.Build()
    diagram.set_name(f"dagger_{mode}")
    return ReplayDiagram(scenario, mode, diagram, station, policy.controller, monitor,
                         expert=expert, mixer=mixer, recorder=recorder)


def beta_schedule(rounds: int, beta0: float) -> list[float]:
    """beta per round: beta0 in the first, decaying linearly to 0 in the last."""
    if rounds == 1:
        return [0.0]
    return [beta0 * (rounds - 1 - r) / (rounds - 1) for r in range(rounds)]


@dataclass(frozen=True)
class DaggerSettings:
    data: tuple  # demonstration files
    policy: Path  # the starting bundle (round 0 rolls it out)
    rounds: int
    episodes: int  # rollouts per round and mode
    seed: int  # rollout seeds: seed + round * episodes + i
    out: Path
    modes: tuple = ("lstm",)
    beta0: float = 0.5
    eval_episodes: int = 10
    eval_seed: int = 100_000
    workers: int = 1
    sequence_epochs: int | None = None
    encoder_epochs: int | None = None
    intervene: float = INTERVENE_DEVIATION
    seconds: float | None = None  # simulate each rollout and evaluation at most this long (None: the scenario's)


_WORKER = {}


def _init_rollout_worker(scenario_yaml: str, intervene: float, seconds: float | None = None) -> None:
    import torch

    from hmlfd.world.scenario import scenario_from_yaml

    torch.set_num_threads(1)
    _WORKER.clear()
    _WORKER.update(scenario=scenario_from_yaml(scenario_yaml), diagrams={}, intervene=intervene,
                   seconds=seconds)


def _rollout(job):
    from hmlfd.learning.bundle import load_bundle
    from hmlfd.replay.episode import run_replay_episode

    mode, policy, seed, beta = job
    key = (mode, str(policy))
    if key not in _WORKER["diagrams"]:
        _WORKER["diagrams"] = {key: build_dagger_diagram(_WORKER["scenario"], mode, load_bundle(policy),
                                                         _WORKER["intervene"])}
    return run_replay_episode(_WORKER["diagrams"][key], seed, until=_WORKER["seconds"], beta=beta)


def roll_out(scenario: Scenario, jobs: list, workers: int, on_result, intervene: float = INTERVENE_DEVIATION,
             seconds: float | None = None) -> None:
    """Runs (mode, policy, seed, beta) rollouts, in order, calling on_result(job, result) as each ends."""
    from hmlfd.parallel import worker_pool
    from hmlfd.world.scenario import scenario_to_yaml

    if workers > 1:
        with worker_pool(workers, _init_rollout_worker,
                         (scenario_to_yaml(scenario), intervene, seconds)) as pool:
            for job, result in zip(jobs, pool.imap(_rollout, jobs)):
                on_result(job, result)
    else:
        _init_rollout_worker(scenario_to_yaml(scenario), intervene, seconds)
        for job in jobs:
            on_result(job, _rollout(job))


def run_dagger(settings: DaggerSettings, scenario: Scenario, progress=print) -> dict:
    """The rounds (see the module's docstring); returns the summary also written to dagger.json."""
    from hmlfd.learning.bundle import load_bundle
    from hmlfd.learning.recipe import with_overrides
    from hmlfd.learning.train_policy import train_policy
    from hmlfd.recording.dataset import append_episode
    from hmlfd.replay.evaluate import episode_record, evaluate_episodes, summarize
    from hmlfd.world.scenario import scenario_to_yaml

    out = Path(settings.out)
    out.mkdir(parents=True, exist_ok=True)
    rollouts = out / "dagger.h5"
    start_bundle = load_bundle(settings.policy)  # fails in one line before any rollout
    privileged = start_bundle.config.recurrent.observation == "privileged"
    modes = tuple(settings.modes)
    if privileged != (modes == ("privileged",)):
        raise HmlfdError("a privileged bundle rolls out --modes privileged, a vision bundle lstm")
    if start_bundle.training is None:
        raise HmlfdError(f"{settings.policy} keeps no training recipe (a bundle from before recipes were saved): "
                         "train it again with scripts/train_policy.py, so that DAgger retrains on its recipe")
    # the rounds retrain on the start bundle's own recipe
    recipe = with_overrides(start_bundle.training, sequence_epochs=settings.sequence_epochs,
                            encoder_epochs=settings.encoder_epochs)
    summary = {"data": [str(p) for p in settings.data], "start_policy": str(settings.policy), "modes": list(modes),
               "betas": beta_schedule(settings.rounds, settings.beta0), "intervene": settings.intervene,
               "seconds": settings.seconds, "recipe": recipe.to_dict(), "rounds": [],
               "demonstrations": None, "eval_seed": settings.eval_seed, "eval_episodes": settings.eval_episodes}
    policy = Path(settings.policy)
    yaml = scenario_to_yaml(scenario)
    for r, beta in enumerate(summary["betas"]):
        t0 = time.perf_counter()
        jobs = [(mode, policy, settings.seed + r * settings.episodes + i, beta)
                for i in range(settings.episodes) for mode in modes]
        labelled = {"episodes": 0, "steps": 0}

        def store(job, result):
            mode, _, seed, b = job
            n = len(result.data["time"])
            append_episode(rollouts, yaml, scenario.recorder.rate_hz, result, task=scenario.task,
                           attrs={"source": "dagger", "round": r, "mode": mode, "beta": b,
                                  "teacher_message": result.expert_message})
            labelled["episodes"] += 1
            labelled["steps"] += n
            progress(f"round {r} {mode} seed {seed}: {int(np.sum(result.step_success == 1))}/{len(result.step_success)} steps, {n} labelled "
                     f"steps{'; teacher: ' + result.expert_message if result.expert_message else ''}")

        roll_out(scenario, jobs, settings.workers, store, settings.intervene, settings.seconds)
        rollout_s = time.perf_counter() - t0
        policy = out / f"round_{r}" / "policy"
        t1 = time.perf_counter()
        # a vision policy's encoder goes on from the last round's (the images of its rollouts added)
        encoder = None if privileged else (settings.policy if r == 0 else out / f"round_{r - 1}" / "policy")
        metrics = train_policy([*settings.data, rollouts], policy, replace(recipe, comparison=False), encoder,
                               make_figures=False)
        train_s = time.perf_counter() - t1
        results, interrupted = evaluate_episodes(scenario, modes, settings.eval_seed, settings.eval_episodes,
                                                 settings.workers, policy=None if privileged else policy,
                                                 privileged_policy=policy if privileged else None,
                                                 seconds=settings.seconds)
        evaluation = summarize([episode_record(r) for r in results], list(modes), scenario.task.num_steps)
        summary["demonstrations"] = metrics["demos"]
        summary["rounds"].append({
            "round": r, "beta": beta, "policy": str(policy), "episodes": labelled["episodes"],
            "labelled_steps": labelled["steps"],
            "success_rate": {m: evaluation[m]["success_rate"] for m in modes},
            "step_success": {m: evaluation[m]["step_success"] for m in modes},
            "train_frames": metrics["frames"], "rollout_s": round(rollout_s, 1), "train_s": round(train_s, 1),
            "evaluate_s": round(time.perf_counter() - t1 - train_s, 1),
            "evaluated_episodes": len(results),
        })
        write_text_atomically(out / "dagger.json", json.dumps(summary, indent=1) + "\n")
        save_round_figure(summary, out / "success_by_round.png")
        if interrupted:  # stopped while evaluating: the round's policy and partial figures are kept, no next round
            raise KeyboardInterrupt
        progress(f"round {r} (beta {beta:.2f}): " + ", ".join(
            f"{m} {100 * evaluation[m]['success_rate']:.0f} %" for m in modes) + f" over {settings.eval_episodes} held-out seeds")
    return summary


def save_round_figure(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    rounds = [r["round"] for r in summary["rounds"]]
    def percent(value):  # a round whose evaluation was stopped before any episode has no figure
        return np.nan if value is None else 100 * value

    for mode in summary["modes"]:
        ax.plot(rounds, [percent(r["success_rate"][mode]) for r in summary["rounds"]], "o-", label=f"{mode}: full task")
        ax.plot(rounds, [percent(r["step_success"][mode][0]) for r in summary["rounds"]], "--", alpha=0.5,
                label=f"{mode}: step 1")
    ax.set_xlabel("DAgger round")
    ax.set_ylabel(f"success over {summary['eval_episodes']} held-out seeds (%)")
    ax.set_ylim(-5, 105)
    ax.set_xticks(rounds)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)


def main(argv=None) -> int:
    from hmlfd.cli import ArgumentParser, non_negative_float, non_negative_int, positive_float, positive_int, print_json
    from hmlfd.parallel import add_fanout_arguments
    from hmlfd.recording.dataset import recorded_scenario
    from hmlfd.world.scenario import load_scenario, with_task

    p = ArgumentParser(
        prog="dagger.py",
        description="DAgger: roll out the policy from fresh seeds (the teacher drives one-second windows with "
        "probability beta, decaying to 0 over the rounds), label every state the arm reached with the teacher's "
        "answer from that state, retrain on the demonstrations plus every rollout so far, and evaluate on held-out "
        "seeds after each round.",
        epilog="Round r rolls out seeds S + r*N .. S + r*N + N - 1 in each mode; the evaluation uses --eval-seed "
        "and up, which no rollout uses. Files in --out: dagger.h5, round_<r>/policy, dagger.json, "
        "success_by_round.png, each written atomically (a killed run keeps what it finished). Example: dagger.py "
        "--data runs/demo/demos.h5 --policy runs/demo/policy --rounds 3 --episodes 10 "
        "--seed 200000 --out runs/dagger --workers 2 --json")
    p.add_argument("--data", type=Path, action="append", required=True, help="demonstration file (repeatable)")
    p.add_argument("--policy", type=Path, required=True, help="the bundle to start from (train_policy.py --out); a "
                   "privileged bundle (the diagnostic) goes with --modes privileged")
    p.add_argument("--rounds", type=positive_int, default=3, help="DAgger rounds (default 3)")
    p.add_argument("--episodes", type=positive_int, default=10, help="rollouts per round and mode (default 10)")
    p.add_argument("--seed", type=non_negative_int, default=200_000, help="seed of the first rollout (default 200000)")
    p.add_argument("--out", type=Path, required=True, help="folder for the rollouts, policies and summary")
    p.add_argument("--modes", default="lstm", help="learned mode to roll out: lstm, or privileged (default lstm)")
    p.add_argument("--beta", type=non_negative_float, default=0.5, help="probability that the teacher drives in round 0 "
                   "(default 0.5; 0 in the last round)")
    p.add_argument("--intervene", type=non_negative_float, default=INTERVENE_DEVIATION, metavar="RAD",
                   help="the teacher takes the arm for a window when it is this far off the teacher's path "
                   "(default %(default)s; 0: only beta decides)")
    p.add_argument("--eval-episodes", type=positive_int, default=10, help="held-out episodes per mode after each round")
    p.add_argument("--eval-seed", type=non_negative_int, default=100_000, help="first held-out seed (default 100000)")
    p.add_argument("--seconds", type=positive_float, help="simulate each rollout and held-out episode at most this "
                   "long (default: the scenario's max_episode_time; a short cap labels the task's first steps only)")
    p.add_argument("--sequence-epochs", type=positive_int, help="override the start bundle's recipe's LSTM epochs "
                   "when retraining (each round retrains on that recipe, training.yaml)")
    p.add_argument("--encoder-epochs", type=non_negative_int, help="override its encoder epochs when retraining")
    p.add_argument("--scenario", type=Path,
                   help="scenario YAML (default: the one the first --data file was recorded with, so that the "
                   "teacher who labels the rollouts is the teacher of the demonstrations: the same wrist "
                   "branch, grasp choice and approaches)")
    p.add_argument("--task", type=Path, metavar="FILE", help="the task file (docs/tasks.md; default: the task the "
                   "first --data file was recorded with)")
    add_fanout_arguments(p, what="simulation worker processes")
    p.add_argument("--json", action="store_true", help="print one JSON summary as the last line of stdout")
    args = p.parse_args(argv)
    modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    unknown = [m for m in modes if m not in ROLLOUT_MODES]
    if unknown or not modes:
        raise HmlfdError(f"--modes: unknown {', '.join(unknown) or '(none)'} (choose from {', '.join(ROLLOUT_MODES)})")
    if not args.beta <= 1:
        raise HmlfdError(f"--beta must be in [0, 1], got {args.beta}")
    if args.out.exists() and not args.out.is_dir():
        raise HmlfdError(f"--out {args.out} exists and is not a folder")
    if (args.out / "dagger.h5").exists():
        raise HmlfdError(f"{args.out} holds an earlier DAgger run (dagger.h5); pass another --out")
    for path in args.data:
        if not path.is_file():
            raise HmlfdError(f"--data {path}: no such file")
    settings = DaggerSettings(tuple(args.data), args.policy, args.rounds, args.episodes, args.seed,
                              args.out, modes, args.beta, args.eval_episodes, args.eval_seed, args.workers,
                              args.sequence_epochs, args.encoder_epochs, args.intervene, args.seconds)
    scenario = load_scenario(args.scenario, args.task) if args.scenario else recorded_scenario(args.data[0])
    if args.task and not args.scenario:
        scenario = with_task(scenario, args.task)
    summary = run_dagger(settings, scenario)
    if args.json:
        print_json(summary)
    return 0


def cli() -> None:
    from hmlfd.cli import run

    run(main)
