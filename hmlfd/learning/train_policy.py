"""train_policy: Algorithm 3 of the thesis in one command, from demonstrations to a policy bundle,
on one recipe (recipe.py's TrainingConfig, saved whole in the bundle).

1. update the stereo-to-depth encoder on the images of the training demonstrations (continuing
   from `--encoder DIR` when given: pass the old files with --data too, so it sees old and new);
2. extract the visual features of every frame;
3. compute the action types from the gripper signal;
4. train the recurrent models on features + the robot's own state: the combined LSTM (the
   policy) and, with `comparison`, the segmentation-only and controller-only LSTMs beside it, with
   the same data, seed and schedule;
and write the bundle (encoder + combined LSTM + normalization + config + recipe), metrics.json and
the figures. Validation: whole held-out demonstrations (each file's mask/valid), never trained on.
"""

import json
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import torch

from hmlfd.cli import ArgumentParser, non_negative_float, non_negative_int, positive_float, positive_int, print_json, run
from hmlfd.errors import HmlfdError
from hmlfd.files import write_text_atomically
from hmlfd.kinematics.ur10_ik import Ur10Kinematics
from hmlfd.learning.action_targets import action_targets, chunk_labels
from hmlfd.learning.action_types import action_types
from hmlfd.learning.bundle import PolicyBundle, PolicyConfig, load_encoder, save_bundle, training_cameras
from hmlfd.learning.demo_data import load_demonstrations
from hmlfd.learning.encoder import ENCODER_PRESETS, StereoDepthEncoder
from hmlfd.learning.encoder_training import location_errors, reconstruction_rmse_m, train_encoder
from hmlfd.learning.object_memory import ObjectMemory
from hmlfd.learning.offline_evaluation import evaluate, summary_lines, write_figures
from hmlfd.world.geometry import box_position, left_camera_in_tcp, stereo_geometry
from hmlfd.learning.recipe import CHOICES, RECIPES, TrainingConfig, load_training_config, with_overrides
from hmlfd.learning.recurrent import PolicyEnsemble, PolicyNormalization, RecurrentConfig
from hmlfd.learning.sequences import policy_inputs, sequence_batch, train_recurrent
from hmlfd.recording.dataset import recorded_scenario


def _require_object_poses(demos, what: str) -> None:
    missing = [d.source for d in demos if "object_poses" not in d.obs]
    if missing:
        raise HmlfdError(f"{what} needs obs/object_poses, which {missing[0]} lacks "
                         "(record the demonstrations again with this version)")


def _part(items: list, is_train: list[bool], train_part: bool) -> list:
    """The items of the training (or the held-out) demonstrations, in order."""
    return [v for v, k in zip(items, is_train) if k == train_part]


def recurrent_config(config: TrainingConfig) -> RecurrentConfig:
    """The combined LSTM's config that the recipe asks for (training fills in the box, the camera
    and the object memory from the scenario and the data)."""
    return RecurrentConfig(state_inputs=config.state_inputs, joint_target=config.joint_target,
                           observation=config.observation, chunk=config.chunk,
                           hidden=config.hidden, input_dropout=config.input_dropout, anchors=config.anchors,
                           members=config.members)


def train_policy(paths, out_dir, config: TrainingConfig = TrainingConfig(), encoder_dir=None,
                 make_figures: bool = True) -> dict:
    """Trains a bundle in `out_dir` from the demonstration (and DAgger rollout) files `paths` on
    the recipe `config`; `encoder_dir` continues that bundle's encoder (its preset must match).
    Returns the metrics, also written to metrics.json."""
    paths = [Path(p) for p in paths]
    if config.encoder_epochs == 0 and encoder_dir is None and config.observation == "vision":
        raise HmlfdError("encoder_epochs 0 keeps an encoder as it is: name one with --encoder DIR")
    if config.observation == "privileged" and encoder_dir is not None:
        raise HmlfdError("--encoder: the privileged diagnostic has no encoder")
    start = time.perf_counter()
    timings = {}
    demos = load_demonstrations(paths, ENCODER_PRESETS[config.preset].image_size, config.max_demos)
    rate_hz = demos[0].rate_hz
    train, valid = [d for d in demos if not d.valid], [d for d in demos if d.valid]
    print(f"{len(demos)} demonstrations ({sum(len(d) for d in demos)} frames): {len(train)} to train, "
          f"{len(valid)} held out")
    # 1. the encoder (the privileged diagnostic reads true object poses instead: no encoder)
    torch.manual_seed(config.seed)
    privileged = config.observation == "privileged"
    encoder_cfg, encoder, encoder_losses = ENCODER_PRESETS[config.preset], None, []
    scenario = recorded_scenario(paths[0])
    if privileged:
        _require_object_poses(demos, "the privileged diagnostic")
    elif encoder_dir is not None:
        encoder_cfg, encoder = load_encoder(encoder_dir, config.preset)
    else:
        options = {"locate_objects": 2 if config.locate_objects else 0, "random_shift": config.random_shift,
                   "locator": config.locator}
        if config.locator == "keypoints" and config.locate_objects:
            options["stereo"] = stereo_geometry(scenario)  # what the keypoints are triangulated with
        encoder_cfg = replace(encoder_cfg, **options)
        encoder = StereoDepthEncoder(encoder_cfg)
    t = time.perf_counter()
    objects = tuple(scenario.task.model_of(name) for name in scenario.task.object_names)  # object_poses' order
    camera = None
    if encoder is not None and encoder.locator is not None:
        _require_object_poses(demos, "locating objects")
        if encoder_cfg.locate_objects > len(objects):
            raise HmlfdError(f"the encoder locates {encoder_cfg.locate_objects} objects; the task has {len(objects)}")
        camera = (*left_camera_in_tcp(scenario), objects)  # it locates the recording's first objects
    kinematics = Ur10Kinematics.from_scenario(scenario) if config.joint_target == "tcp" else None
    recurrent = replace(recurrent_config(config), box=box_position(scenario), objects=objects)
    if camera is not None:  # the LSTM reads what the locating head finds, in the tcp frame
        recurrent = replace(recurrent, located=encoder_cfg.locate_objects,
                            camera=tuple(camera[0].GetAsMatrix4().ravel()))
    if config.object_memory:
        if camera is None:
            raise HmlfdError("an object memory carries located objects: a vision policy whose encoder locates them "
                             "(locate_objects, or --encoder with a locating head)")
        memory = ObjectMemory.fit(np.stack([d.obs["object_poses"][0] for d in train]), recurrent.located,
                                  recurrent.camera, camera[1], config.memory_process_std, objects)
        recurrent = replace(recurrent, memory=memory.to_vector())
        print("object memory: prior " + ", ".join(
            f"{name} at {np.round(m, 2).tolist()} +- {100 * s:.0f} cm"
            for name, m, s in zip(scenario.task.object_names, memory.prior_mean, memory.prior_std)))
    recurrent.check_sources()
    if encoder is not None and config.encoder_epochs:
        encoder_losses = train_encoder(encoder, train, config, camera)
    timings["encoder"] = time.perf_counter() - t
    # 2. features, 3. action types, robot state
    t = time.perf_counter()
    action_config = config.action_types
    raw_inputs, targets, weights, labels = [], [], [], []
    for d in demos:
        raw_inputs.append(policy_inputs(recurrent, encoder, d.obs, rate_hz))
        rollout = d.kind == "dagger"
        ahead, w = chunk_labels(d.actions, recurrent.chunk,
                                d.obs.get("expert_driving", np.zeros(len(d))) if rollout else None,
                                d.obs.get("plan_ahead") if rollout else None)
        targets.append(action_targets(d.obs, d.actions, recurrent.joint_target, recurrent.chunk, kinematics, ahead))
        weights.append(w)
        labels.append(action_types(d.obs["gripper"], action_config))
    timings["features"] = time.perf_counter() - t
    is_train = [not d.valid for d in demos]
    normalization = PolicyNormalization.fit(_part(raw_inputs, is_train, True), _part(targets, is_train, True))
    inputs = [normalization.inputs(x) for x in raw_inputs]
    # each step's chunk weights ride with its targets (see chunk_labels)
    norm_targets = [np.concatenate([normalization.targets(y), w], axis=1) for y, w in zip(targets, weights)]
    x, y = sequence_batch(*(_part(v, is_train, True) for v in (inputs, norm_targets, labels)))
    # 4. the recurrent models
    t = time.perf_counter()
    models, final_losses = {}, {}
    for mode in ("segmentation", "controller", "combined") if config.comparison else ("combined",):
        # the comparison LSTMs are single; the policy has `members` from seeds seed, seed + 1, ...
        members = recurrent.members if mode == "combined" else 1
        runs = [train_recurrent(replace(recurrent, mode=mode, members=1), x, y, config, config.seed + k, normalization)
                for k in range(members)]
        models[mode] = runs[0][0] if members == 1 else PolicyEnsemble(
            replace(recurrent, mode=mode), [model for model, _ in runs]).eval()
        final_losses[mode] = float(np.mean([losses[-1] for _, losses in runs]))
    timings["recurrent"] = time.perf_counter() - t
    metrics, predictions = evaluate(models, valid, _part(inputs, is_train, False), _part(labels, is_train, False),
                                    normalization, rate_hz, kinematics)
    # the same figure on the training demonstrations: how far the held-out one is from memorizing
    train_metrics, _ = evaluate({"combined": models["combined"]}, train, _part(inputs, is_train, True),
                                _part(labels, is_train, True), normalization, rate_hz, kinematics)
    metrics["joint_rmse_train"] = {"combined": train_metrics["joint_rmse"]["combined"]}
    train_s = time.perf_counter() - start
    metrics.update({
        "preset": config.preset, "seed": config.seed, "data": [str(p) for p in paths], "training": config.to_dict(),
        "demos": {"train": len(train), "valid": len(valid)},
        "frames": {"train": sum(len(d) for d in train), "valid": sum(len(d) for d in valid)},
        "valid_demos": [d.source for d in valid],
        "encoder": {"epochs": config.encoder_epochs, "from": str(encoder_dir) if encoder_dir else None,
                    "final_loss": encoder_losses[-1] if encoder_losses else None,
                    "train_rmse_m": reconstruction_rmse_m(encoder, train[:4]) if encoder else None,
                    "valid_rmse_m": reconstruction_rmse_m(encoder, valid) if encoder else None,
                    "locate_objects": encoder_cfg.locate_objects, "random_shift": encoder_cfg.random_shift,
                    "locator": encoder_cfg.locator,
                    "held_out_locations": location_errors(encoder, valid, camera) if camera else None},
        "final_loss": final_losses, "action_types": vars(action_config),
        "state_inputs": list(recurrent.state_inputs), "joint_target": recurrent.joint_target,
        "observation": recurrent.observation, "chunk": recurrent.chunk,
        "stage_s": {k: round(v, 1) for k, v in timings.items()}, "train_s": round(train_s, 1),
    })
    # a chunked policy is smoothed by temporal ensembling, not by the moving average
    policy_config = PolicyConfig(preset=config.preset, encoder=encoder_cfg, recurrent=models["combined"].cfg,
                                 action_types=action_config, rate_hz=rate_hz,
                                 filter_window=PolicyConfig.filter_window if recurrent.chunk == 1 else 1,
                                 ensemble_decay=config.ensemble_decay,
                                 kinematics=kinematics.to_vector() if kinematics else (),
                                 cameras=training_cameras(scenario) if recurrent.observation == "vision" else ())
    out_dir = Path(out_dir)
    save_bundle(out_dir, PolicyBundle(policy_config, encoder, models["combined"], normalization,
                                      {"metrics": json.loads(json.dumps(metrics)), "hmlfd_data": [str(p) for p in paths]},
                                      {m: models[m] for m in ("segmentation", "controller") if m in models},
                                      training=config))
    if make_figures:
        metrics["figures"] = [str(p) for p in write_figures(out_dir / "figures", encoder, valid,
                                                            _part(labels, is_train, False), predictions, demos[0],
                                                            action_config, rate_hz)]
    write_text_atomically(out_dir / "metrics.json", json.dumps(metrics, indent=2, sort_keys=True))
    return metrics


# the recipe's options on the command line: what each one is (the field's name is the flag's)
OPTION_HELP = {
    "observation": "vision: the wrist cameras (the policy); privileged: the objects' true poses, a diagnostic of the "
                   "learner's upper bound (replay mode 'privileged' only; without --config: the privileged recipe)",
    "preset": "default: a CPU-sized encoder, minutes; thesis: Table 5.1 exactly (42.8 M parameters, wants a GPU; "
              "without --config: the thesis' schedule too)",
    "seed": "the encoder's and the first LSTM's seed",
    "max_demos": "use only the first N demonstrations of each file (a learning curve over the same file)",
    "window": "action types: moving-average window (samples)",
    "grasp_offset": "action types: samples a grasp starts before the gripper closes",
    "release_offset": "action types: samples a release starts before the gripper opens",
    "locate_objects": "the new encoder's auxiliary head that locates the cup and the nut in the left camera's frame "
                      "(trained from the recorded true poses, which replay never gives the policy)",
    "locator": "how the head locates: linear, a regression from the 256 features; keypoints, a spatial-softmax "
               "keypoint in each image, triangulated",
    "random_shift": "random-shift augmentation of the new encoder's training images (pixels; 0: none)",
    "encoder_epochs": "encoder epochs (0: keep --encoder as it is)",
    "encoder_batch": "encoder minibatch (frames)",
    "encoder_lr": "encoder learning rate",
    "state_inputs": "robot state the LSTMs read beside the observation",
    "object_memory": "the LSTM reads the located objects through a world-frame memory that holds each one where it "
                     "was last seen (a Kalman filter per object, its prior fitted to the training demonstrations)",
    "memory_process_std": "with the object memory: how far (m, one std) an object may move unseen per tick",
    "joint_target": "what the action head predicts for the arm: an offset from the current joints, joint values, or "
                    "(tcp) the tcp pose relative to the current tcp, turned into joints by IK at replay",
    "chunk": "actions predicted per step (ACT's action chunk, executed with temporal ensembling; 1: the next alone)",
    "anchors": "tcp-frame policies: the points the action head aims at (cup and nut: located or true positions; "
               "box: box_in_tcp)",
    "ensemble_decay": "temporal ensembling weight exp(-m i), i = 0 for the oldest chunk's prediction",
    "hidden": "LSTM width",
    "input_dropout": "dropout on the LSTM's inputs in training",
    "members": "train the policy's LSTM N times from seeds seed .. seed + N - 1; replay runs their mean",
    "sequence_epochs": "LSTM epochs",
    "sequence_batch": "LSTM minibatch (demonstrations)",
    "sequence_lr": "LSTM learning rate",
    "comparison": "also train the segmentation-only and controller-only LSTMs (the thesis' comparison)",
}
NUMBER_TYPES = {"seed": int, "max_demos": positive_int, "window": positive_int, "grasp_offset": non_negative_int,
                "release_offset": non_negative_int, "random_shift": non_negative_int, "encoder_epochs": non_negative_int,
                "encoder_batch": positive_int, "encoder_lr": positive_float, "memory_process_std": positive_float,
                "chunk": positive_int, "ensemble_decay": non_negative_float, "hidden": positive_int,
                "input_dropout": non_negative_float, "members": positive_int,
                "sequence_epochs": positive_int, "sequence_batch": positive_int, "sequence_lr": positive_float}


def make_parser() -> ArgumentParser:
    import argparse

    p = ArgumentParser(prog="train_policy.py",
                       description="Algorithm 3 of the thesis: train the stereo-to-depth encoder, compute action types, "
                       "train the combined LSTM (and the segmentation- and controller-only LSTMs beside it) on "
                       "demonstrations, and write a policy bundle (policy.pt, training.yaml, metrics.json, figures/) "
                       "that replay loads. With no recipe options it trains the main job's recipe; every option "
                       "below overrides one field of the recipe (--config FILE, or the default).",
                       epilog="Examples: train_policy.py --data runs/demo/demos.h5 --out policy; "
                       "train_policy.py --data demos.h5 --out privileged --observation privileged; "
                       "train_policy.py --data demos.h5 --out again --config policy/training.yaml")
    p.add_argument("--data", type=Path, action="append", required=True, help="demonstration file (repeatable)")
    p.add_argument("--out", type=Path, required=True, help="bundle folder to write")
    p.add_argument("--config", type=Path, metavar="YAML",
                   help="the recipe (a training YAML file, or a bundle folder: the recipe it was trained with); "
                   "default: the vision recipe, or the privileged or thesis recipe that --observation or --preset names")
    p.add_argument("--encoder", type=Path, help="continue training the encoder of this bundle instead of a new one")
    p.add_argument("--no-figures", action="store_true", help="write no figures")
    p.add_argument("--json", action="store_true", help="print one JSON summary as the last line of stdout")
    recipe = p.add_argument_group("recipe options (each overrides the recipe's field of the same name)")
    defaults = TrainingConfig()
    for f in fields(TrainingConfig):
        flag, default = "--" + f.name.replace("_", "-"), getattr(defaults, f.name)
        text = f"{OPTION_HELP[f.name]} (recipe default: {' '.join(default) if isinstance(default, tuple) else default})"
        if isinstance(default, bool):
            recipe.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=text)
        elif isinstance(default, tuple):
            recipe.add_argument(flag, nargs="*", default=None, metavar="NAME", help=text)
        elif f.name in CHOICES:
            recipe.add_argument(flag, choices=CHOICES[f.name], default=None, help=text)
        else:
            recipe.add_argument(flag, type=NUMBER_TYPES[f.name], default=None, metavar="N", help=text)
    return p


def recipe_from_arguments(args) -> TrainingConfig:
    """--config (or the recipe --observation / --preset names) with the recipe options over it."""
    if args.config is not None:
        base = load_training_config(args.config)
    else:
        base = RECIPES["privileged" if args.observation == "privileged" else
                       "thesis" if args.preset == "thesis" else "vision"]
    return with_overrides(base, **{f.name: getattr(args, f.name) for f in fields(TrainingConfig)})


def main(argv=None) -> int:
    args = make_parser().parse_args(argv)
    if args.out.exists() and not args.out.is_dir():
        raise HmlfdError(f"--out {args.out} exists and is not a folder")
    config = recipe_from_arguments(args)
    metrics = train_policy(args.data, args.out, config, args.encoder, make_figures=not args.no_figures)
    print(f"policy ({config.observation}, {config.preset}) trained on {metrics['demos']['train']} demonstrations in "
          f"{metrics['train_s']:.0f} s -> {args.out} (recipe: {args.out / 'training.yaml'})")
    for line in summary_lines(metrics):
        print(line)
    if args.json:
        print_json(metrics)
    return 0


def cli() -> None:
    run(main)
