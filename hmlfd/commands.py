"""`hmlfd <command> [options]`: every hmlfd command from one entry point (pip installs it as the
console command `hmlfd`). Each command is the same as its script in scripts/ (the scripts are
thin callers of the same modules), with the same options: `hmlfd <command> --help`."""

import importlib
import sys

from hmlfd import cli

# command -> (module with main(argv), what it does), in the pipeline's order
COMMANDS = {
    "demo": ("hmlfd.main_job", "the main job: every stage on the default scene (make demo)"),
    "record": ("hmlfd.recording.record", "record scripted demonstrations of a task into HDF5"),
    "plot-demos": ("hmlfd.recording.plots", "plot a demonstration dataset (thesis figures 3.6-3.10)"),
    "open-with-robomimic": ("hmlfd.recording.robomimic_reader", "open datasets with robomimic's own reader"),
    "piles": ("hmlfd.grasping.generate", "generate piles and their labelled grasps"),
    "relabel-piles": ("hmlfd.grasping.relabel", "label existing piles again with the current grasp labels"),
    "train-gpn": ("hmlfd.grasping.train", "train the grasp proposal network (a grasp skill)"),
    "evaluate-grasping": ("hmlfd.grasping.evaluate", "pick from held-out piles with the skill and the baselines"),
    "grasp-curve": ("hmlfd.grasping.curve", "plot a grasp skill's executed success against its training piles"),
    "train-policy": ("hmlfd.learning.train_policy", "train the encoder and the combined LSTM (a policy bundle)"),
    "learn-places": ("hmlfd.learning.places", "learn the hierarchy's place skills from the demonstrations' releases"),
    "segment-baselines": ("hmlfd.learning.segment_baselines", "statistical segmentation baselines for the action types"),
    "replay": ("hmlfd.replay.replay_episode", "one closed-loop episode of a policy, with a MeshCat replay"),
    "evaluate": ("hmlfd.replay.evaluate", "closed-loop evaluation of the modes on held-out seeds"),
    "demonstration-curve": ("hmlfd.replay.demonstration_curve", "the hierarchy's success against its number of demonstrations"),
    "dagger": ("hmlfd.replay.dagger", "DAgger rounds: roll out, label with the teacher, retrain, evaluate"),
    "diagnose-grasps": ("hmlfd.replay.diagnose", "where the learned pick closes, relative to the cup"),
    "export-robomimic": ("hmlfd.peers.commands:export_robomimic_main", "export demonstrations for robomimic's trainer"),
    "export-lerobot": ("hmlfd.peers.commands:export_lerobot_main", "export demonstrations as a LeRobot v3.0 dataset"),
    "train-peer": ("hmlfd.peers.commands:train_main", "train robomimic's BC-RNN or LeRobot's ACT on an export (make peers)"),
}


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = [f"  {name:<{width}}  {what}" for name, (_, what) in COMMANDS.items()]
    return ("usage: hmlfd <command> [options]   (hmlfd <command> --help for its options)\n\ncommands:\n"
            + "\n".join(lines) + "\n")


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage(), end="", file=sys.stdout if argv else sys.stderr)
        sys.exit(0 if argv else 2)
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"hmlfd: error: unknown command {name!r} (choose from {', '.join(COMMANDS)}; see hmlfd --help)",
              file=sys.stderr)
        sys.exit(2)
    module_name, _, function = COMMANDS[name][0].partition(":")  # "module" (its main) or "module:function"
    module = importlib.import_module(module_name)
    prog = f"hmlfd {name}"
    sys.argv[0] = prog  # the one-line errors name the command as the user typed it
    cli.set_command_name(prog)
    cli.run(getattr(module, function or "main"), rest)
