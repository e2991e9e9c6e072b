"""The peers' commands: export_robomimic.py, export_lerobot.py and train_peer.py (scripts/)."""

import json
from pathlib import Path

from hmlfd.cli import ArgumentParser, positive_int, run

EXAMPLES = """examples:
  export_robomimic.py --data demos.h5 --out peers/robomimic.h5
  export_lerobot.py --data demos.h5 --out peers/lerobot
  train_peer.py --library robomimic --data peers/robomimic.h5 --out peers/bc_rnn
  train_peer.py --library lerobot --data peers/lerobot --out peers/act
  evaluate_policy.py --modes scripted,privileged,bc_rnn,act --privileged-policy P --bc-rnn peers/bc_rnn --act peers/act"""


def export_main(library: str, argv=None) -> int:
    from hmlfd.peers import export

    what = {"robomimic": "an HDF5 that robomimic's trainer takes", "lerobot": "a LeRobot v3.0 dataset (a new folder)"}
    p = ArgumentParser(prog=f"export_{library}.py", epilog=EXAMPLES,
                       description=f"Export a demonstration dataset as {what[library]}: the privileged object "
                                   "features, the robot state, the wrist's stereo images and the actions in the "
                                   "library's native form, with each demonstration's name and the train/valid "
                                   "split kept (hmlfd/peers/export.py says what is where). Needs `make peers` for LeRobot.")
    p.add_argument("--data", type=Path, required=True, help="demonstrations (record_demonstrations.py --out)")
    p.add_argument("--out", type=Path, required=True, help="the export to write (replaced atomically for robomimic; "
                   "a new folder for LeRobot)")
    p.add_argument("--max-demos", type=positive_int,
                   help="export only the file's first N demonstrations (as train_policy.py --max-demos takes them, "
                        "with the same split)")
    args = p.parse_args(argv)
    export_file = export.export_robomimic if library == "robomimic" else export.export_lerobot
    summary = export_file(args.data, args.out, max_demos=args.max_demos)
    print(json.dumps({"library": library, **summary}), flush=True)
    return 0


def train_main(argv=None) -> int:
    from hmlfd.peers import train

    p = ArgumentParser(prog="train_peer.py", epilog=EXAMPLES,
                       description="Train a peer learner with its library's own trainer and recipe on an export: "
                                   "robomimic's BC-RNN (its paper's low-dim settings) or LeRobot's ACT (its defaults, "
                                   "with temporal ensembling). Writes the library's checkpoint and training.json (the "
                                   "library and version, the full config, the demonstrations, gradient steps, wall "
                                   "seconds, losses) into --out, and prints that record's summary as one JSON line. "
                                   "The last checkpoint is kept; none is chosen by success. Needs `make peers`.")
    p.add_argument("--library", choices=train.LIBRARIES, required=True)
    p.add_argument("--data", type=Path, required=True,
                   help="robomimic: export_robomimic.py's HDF5; lerobot: export_lerobot.py's folder")
    p.add_argument("--out", type=Path, required=True, help="a new (or empty) folder for the checkpoint and its record")
    p.add_argument("--epochs", type=positive_int, default=200,
                   help="robomimic: epochs of 100 gradient steps (default 200, about 30 min on 2 cores; the paper "
                        "trains 2000)")
    p.add_argument("--steps", type=positive_int, default=2000,
                   help="lerobot: gradient steps of batches of 8 (default 2000, about 70 min on 2 cores; "
                        "LeRobot's default is 100000)")
    p.add_argument("--steps-per-epoch", type=positive_int, default=100, help="robomimic: gradient steps an epoch (default 100)")
    p.add_argument("--seed", type=int, default=1, help="the trainer's seed (default 1)")
    args = p.parse_args(argv)
    if args.library == "robomimic":
        record = train.train_robomimic(args.data, args.out, args.epochs, args.steps_per_epoch, args.seed)
    else:
        record = train.train_lerobot(args.data, args.out, args.steps, seed=args.seed)
    summary = {k: record[k] for k in ("library", "version", "algorithm", "gradient_steps", "wall_s", "parameters")}
    losses = record["losses"]["train"]
    print(json.dumps({**summary, "out": str(args.out), "demos": len(record["demos"]["train"]),
                      "first_loss": losses[0] if losses else None, "last_loss": losses[-1] if losses else None}), flush=True)
    return 0


def export_robomimic_main(argv=None) -> int:
    return export_main("robomimic", argv)


def export_lerobot_main(argv=None) -> int:
    return export_main("lerobot", argv)


def export_robomimic_cli() -> None:
    run(export_robomimic_main)


def export_lerobot_cli() -> None:
    run(export_lerobot_main)


def train_cli() -> None:
    run(train_main)
