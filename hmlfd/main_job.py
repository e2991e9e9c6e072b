"""The main job (`make demo`): the whole pipeline on the embedded default scene, into one report
folder (default runs/demo/).

  demos      record the demonstrations of the task (task 2, or --task FILE; + MeshCat HTML of the first)
  plots      plot them
  nut_piles  generate nut piles (Algorithm 2) and their grasp labels, on the sparse scene the
             task shows its grasp skills (diagrams/piles_sparse.yaml)
  cup_piles  the same for cups
  skills     train the two grasp skills (GPN) into the skill library
  places     learn the hierarchy's task from the demonstrations (which object each grasp takes,
             where it goes, what comes next) into the same library
  policy     train the encoder and the combined LSTM (Algorithm 3) on the vision recipe
             (learning/recipe.py; the bundle keeps it in training.yaml)
  privileged the same learner on the objects' true poses, the privileged recipe: the
             diagnostic upper bound
  evaluate   closed-loop episodes from held-out seeds: scripted, lstm, hierarchical (the learned
             task controller), fixed_order (its hand-written stand-in), privileged
  replay     MeshCat HTML of one hierarchical episode

A task with a landmark drawn anew per episode (the moving box) has no fixed box frame for the
LSTM's features: the policy and privileged stages are left out, and the evaluation runs the
scripted teacher and the hierarchy.
  diagrams   pictures of the record, station and replay diagrams
  summary    summary.json: every stage's figures and wall time

Each stage runs one of our scripts, its output in logs/<stage>.log, and marks itself done in
stages/<stage>.json only when it succeeded. Run it again after a crash or Ctrl-C and it goes on
from the first unfinished stage (--fresh starts over).
"""

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from hmlfd import REPO_ROOT
from hmlfd.cli import ArgumentParser, print_json, run
from hmlfd.errors import HmlfdError
from hmlfd.files import write_text_atomically
from hmlfd.parallel import add_fanout_arguments
from hmlfd.world.task import load_task

SCRIPTS = REPO_ROOT / "scripts"


@dataclass(frozen=True)
class Size:
    demos: int
    nut_piles: int
    cup_piles: int
    gpn_epochs: int
    encoder_epochs: int | None  # None: the preset's
    sequence_epochs: int | None
    episodes: int


SIZES = {
    "default": Size(demos=20, nut_piles=40, cup_piles=60, gpn_epochs=40, encoder_epochs=None, sequence_epochs=None,
                    episodes=10),
    "quick": Size(demos=3, nut_piles=6, cup_piles=4, gpn_epochs=8, encoder_epochs=3, sequence_epochs=30, episodes=2),
}
# The teacher the policy learns from: one wrist branch and the cheapest grasp, so that no choice
# it makes is invisible in the images, DART-style perturbations in free space and slanted
# descents, so that the data shows how it steers back and in, and a cup knocked 1.5-3 cm once the
# nut is in, so that step 5 is seen to follow the cup (see record_demonstrations.py --help).
TEACHER = ["--joint-limit-set", "wrist_down", "--grasp-choices", "1", "--command-noise", "0.03",
           "--approach-jitter", "0.03", "--container-shift", "0.03"]
EVAL_SEED = 100_000
# The hierarchy's grasp skills learn from the scene task 2 shows them: a cup or a nut standing
# apart on a flat floor. Trained on the dense default piles (task 1's benchmark, 20 cup piles),
# the main job's cup skill proposed no grasp for the upright cup in 10 of 10 episodes and the
# hierarchy finished 10-20 %; on 60 sparse cup and 40 sparse nut piles it finished 90 % of 50
# held-out seeds (docs/closed_loop.md), and these piles take a third of the dense ones' time.
TASK_PILES = ["--scenario", str(REPO_ROOT / "diagrams" / "piles_sparse.yaml")]


def make_parser() -> ArgumentParser:
    p = ArgumentParser(prog="main_job.py", description=__doc__.split("\n\n")[0],
                       epilog="Stages: " + ", ".join(STAGE_NAMES) + ". Example: main_job.py --out runs/demo --quick")
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="report folder (default runs/demo)")
    p.add_argument("--quick", action="store_true", help="a small size for a first look in minutes "
                   "(3 demonstrations, a few piles, short training, 2 episodes per mode)")
    p.add_argument("--fresh", action="store_true", help="start over: redo every stage")
    p.add_argument("--task", type=Path, metavar="FILE", help="the task file (docs/tasks.md; default diagrams/tasks/"
                   "task2.yaml); a report folder holds one task's run")
    add_fanout_arguments(p, default=2, what="simulation worker processes of each stage")  # the stages inherit RAY_ADDRESS
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line at the end")
    return p


def stage_commands(out: Path, size: Size, workers: int, task: Path | None = None) -> list[tuple[str, list[list[str]]]]:
    from hmlfd import DIAGRAMS_DIR

    lstm = not any(lm.moves for lm in load_task(task or DIAGRAMS_DIR / "tasks" / "task2.yaml").landmarks)
    w = ["--workers", str(workers)]
    t = ["--task", str(task)] if task is not None else []  # for the stages that build the workcell
    demos, skills, policy, privileged = out / "demos.h5", out / "skills", out / "policy", out / "privileged"
    policy_size = (["--encoder-epochs", str(size.encoder_epochs)] if size.encoder_epochs else []) + (
        ["--sequence-epochs", str(size.sequence_epochs)] if size.sequence_epochs else [])
    stages = [
        ("demos", [["record_demonstrations.py", "--num-demos", str(size.demos), "--seed", "0", "--out", str(demos),
                    "--html", str(out / "demo.html"), "--overwrite", *TEACHER, *t, *w, "--json"]]),
        ("plots", [["plot_demonstrations.py", "--data", str(demos), "--out", str(out / "plots")]]),
        ("nut_piles", [["generate_piles.py", "--object", "nut", "--num-piles", str(size.nut_piles), "--seed", "10000",
                        *TASK_PILES, "--out", str(out / "piles" / "nut.h5"), "--overwrite", "--figure",
                        str(out / "plots" / "nut_pile_labels.png"), *w, "--json"]]),
        ("cup_piles", [["generate_piles.py", "--object", "cup", "--num-piles", str(size.cup_piles), "--seed", "20000",
                        *TASK_PILES, "--out", str(out / "piles" / "cup.h5"), "--overwrite", "--figure",
                        str(out / "plots" / "cup_pile_labels.png"), *w, "--json"]]),
        ("skills", [["train_gpn.py", "--data", str(out / "piles" / f"{o}.h5"), "--out", str(skills / o),
                     "--epochs", str(size.gpn_epochs), "--json"] for o in ("nut", "cup")]),
        ("places", [["learn_places.py", "--data", str(demos), "--out", str(skills), "--json"]]),
        ("policy", [["train_policy.py", "--data", str(demos), "--out", str(policy), *policy_size, "--json"]]),
        ("privileged", [["train_policy.py", "--data", str(demos), "--out", str(privileged), "--observation",
                         "privileged", "--no-figures",
                         *(["--sequence-epochs", str(size.sequence_epochs)] if size.sequence_epochs else []), "--json"]]),
        ("evaluate", [["evaluate_policy.py", "--skills", str(skills), "--modes",
                       "scripted,lstm,hierarchical,fixed_order,privileged" if lstm else "scripted,hierarchical,fixed_order",
                       *(["--policy", str(policy), "--privileged-policy", str(privileged)] if lstm else []),
                       "--episodes", str(size.episodes), "--seed", str(EVAL_SEED), "--out", str(out / "evaluation.json"),
                       "--figure", str(out / "plots" / "evaluation.png"), *t, *w, "--json"]]),
        ("replay", [["replay.py", "--skills", str(skills), "--seed", str(EVAL_SEED),
                     "--html", str(out / "replay.html"), *t, "--json"]]),
        ("diagrams", [["draw_diagrams.py", "--out-dir", str(out / "diagrams"), "--skills", str(skills), *t,
                       "--dot-optional"]]),
    ]
    return stages if lstm else [(name, c) for name, c in stages if name not in ("policy", "privileged")]


STAGE_NAMES = [name for name, _ in stage_commands(Path("."), SIZES["quick"], 1)] + ["summary"]


def run_stage(name: str, commands: list[list[str]], out: Path) -> dict:
    """Runs a stage's commands, streaming their output to the console and logs/<name>.log;
    returns what it measured (each command's last JSON line, when it prints one)."""
    log_path = out / "logs" / f"{name}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    results = []
    start = time.perf_counter()
    with open(log_path, "w") as log:
        for command in commands:
            log.write(f"$ {' '.join(command)}\n")
            log.flush()
            proc = subprocess.Popen([sys.executable, str(SCRIPTS / command[0]), *command[1:]], cwd=REPO_ROOT,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                                    env={**os.environ, "PYTHONUNBUFFERED": "1"})
            last = ""
            for line in proc.stdout:
                sys.stdout.write(line)
                sys.stdout.flush()
                log.write(line)
                if line.strip():
                    last = line.strip()
            code = proc.wait()
            if code != 0:
                raise HmlfdError(f"stage {name} failed ({command[0]} exited {code}); see {log_path}")
            if "--json" not in command:
                results.append(None)
                continue
            try:
                results.append(json.loads(last))
            except json.JSONDecodeError:
                raise HmlfdError(f"stage {name}: {command[0]} exited 0 but its last line is not its JSON summary; "
                                 f"see {log_path}") from None
    return {"wall_s": round(time.perf_counter() - start, 1), "results": results}


def summarize(out: Path, size_name: str, stages: dict) -> dict:
    """summary.json from the stages' JSON summaries; a figure missing from one fails loudly (a
    stage mark from another version of the main job: run it again with --fresh), not a null."""
    def result(name, k=0):
        r = stages.get(name, {}).get("results", [])
        if len(r) <= k or not isinstance(r[k], dict):
            raise HmlfdError(f"stage {name} left no JSON summary (stages/{name}.json); run the main job with --fresh")
        return r[k]

    def pick(name, keys, k=0):
        figures = result(name, k)
        missing = [key for key in keys if key not in figures]
        if missing:
            raise HmlfdError(f"stage {name}'s JSON summary has no {', '.join(missing)} (stages/{name}.json); "
                             "run the main job with --fresh")
        return {key: figures[key] for key in keys}

    policy = result("policy") if "policy" in stages else None
    return {
        "size": size_name,
        "task": result("demos").get("task", "task2"),
        "out": str(out),
        "wall_s": {name: s["wall_s"] for name, s in stages.items()},
        "total_wall_s": round(sum(s["wall_s"] for s in stages.values()), 1),
        "demonstrations": pick("demos", ("succeeded", "attempted", "wall_s")),
        "piles": {o: pick(f"{o}_piles", ("num_piles", "settled_fraction", "mean_positive_cells")) for o in ("nut", "cup")},
        "skills": {o: pick("skills", ("train_piles", "train_s", "valid"), i) for i, o in enumerate(("nut", "cup"))},
        "places": [{key: p[key] for key in ("object", "frame", "offset")} for p in pick("places", ("places",))["places"]],
        "policy": None if policy is None else {
            **pick("policy", ("action_type_macro_f1", "joint_rmse", "gripper_rmse_mm", "train_s", "chunk")),
            "held_out_locations": (policy.get("encoder") or {}).get("held_out_locations")},
        "privileged_policy": pick("privileged", ("joint_rmse", "train_s", "chunk")) if policy is not None else None,
        "evaluation": pick("evaluate", ("modes", "num_episodes", "seed")),
        "files": {
            "demonstrations": "demos.h5", "demonstration_html": "demo.html", "replay_html": "replay.html",
            "evaluation": "evaluation.json", "plots": "plots/", "diagrams": "diagrams/", "policy": "policy/",
            "skills": "skills/", "privileged_policy": "privileged/", "logs": "logs/",
        },
    }


def main(argv=None) -> int:
    args = make_parser().parse_args(argv)
    size_name = "quick" if args.quick else "default"
    size = SIZES[size_name]
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    marks = out / "stages"
    for folder in (marks, out / "piles", out / "plots", out / "skills", out / "diagrams"):
        folder.mkdir(exist_ok=True)  # the scripts write into existing folders only
    size_mark = marks / "size.json"
    before = json.loads(size_mark.read_text()) if size_mark.exists() else {"size": size_name}
    earlier = before.get("size")
    if earlier != size_name and not args.fresh:
        raise HmlfdError(f"{out} holds a {earlier} run; pass --fresh or another --out")
    task = str(args.task.resolve()) if args.task else None
    if args.task:
        load_task(args.task)  # a bad task file fails here, in one line, before any stage or mark is touched
    if before.get("task") != task and (marks / "demos.json").exists() and not args.fresh:
        raise HmlfdError(f"{out} holds a run of another task; pass --fresh or another --out")
    if args.fresh:
        for mark in marks.glob("*.json"):
            mark.unlink()
    write_text_atomically(size_mark, json.dumps({"size": size_name, "task": task}) + "\n")
    stages = {}
    plan = stage_commands(out, size, args.workers, args.task)
    start = time.perf_counter()
    for k, (name, commands) in enumerate(plan):
        mark = marks / f"{name}.json"
        if mark.exists():
            stages[name] = json.loads(mark.read_text())
            print(f"[{k + 1}/{len(plan)}] {name}: done before, skipped", flush=True)
            continue
        print(f"\n[{k + 1}/{len(plan)}] {name} ({(time.perf_counter() - start) / 60:.1f} min so far)", flush=True)
        stages[name] = run_stage(name, commands, out)
        write_text_atomically(mark, json.dumps(stages[name]) + "\n")
    summary = summarize(out, size_name, stages)
    write_text_atomically(out / "summary.json", json.dumps(summary, indent=1) + "\n")
    print(f"\nmain job done in {summary['total_wall_s'] / 60:.1f} min of stage time: {out}/summary.json")
    modes = summary["evaluation"]["modes"] or {}
    for mode, s in modes.items():
        note = " (a diagnostic: true object poses, not a vision result)" if mode == "privileged" else ""
        print(f"  {mode:<13} full task {s['success_rate'] * 100:.0f}% over {s['n']} episodes{note}")
    print(f"  open {out}/replay.html and {out}/demo.html in a browser; plots in {out}/plots/")
    if args.json:
        print_json(summary)
    return 0


def cli() -> None:
    run(main)
