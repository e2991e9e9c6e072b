"""The offline figures of a trained policy on held-out demonstrations: action-type macro-F1 and
transition timing, joint-action RMSE (beside holding still), and the figures of thesis §5.2."""

from pathlib import Path

import numpy as np
import torch

from hmlfd.learning import figures
from hmlfd.learning.action_types import ACTION_TYPE_NAMES
from hmlfd.learning.encoder import depth_targets
from hmlfd.learning.metrics import macro_f1, near_transitions, rmse, transition_timing
from hmlfd.learning.recurrent import PolicyNormalization, RecurrentPolicy

NEAR_TRANSITION_S = 1.0


@torch.no_grad()
def predict(model: RecurrentPolicy, inputs: np.ndarray) -> dict:
    model.eval()
    out, _ = model(torch.from_numpy(inputs)[None])
    return {k: v[0].numpy() for k, v in out.items()}


def evaluate(models: dict, demos, inputs, labels, normalization: PolicyNormalization, rate_hz: float,
             kinematics=None) -> tuple[dict, dict]:
    """Metrics over the held-out demos, and the per-demo predictions (for the figures). A tcp
    policy's actions are scored as the joints replay would command (`kinematics` solves them)."""
    radius = int(round(NEAR_TRANSITION_S * rate_hz))
    predictions = {name: [] for name in models}
    truth_types, near, errors = [], [], {"hold": []}
    for demo, x, lab in zip(demos, inputs, labels):
        truth_types.append(lab)
        near.append(near_transitions(lab, radius))
        errors["hold"].append(demo.actions[:, :6] - demo.obs["joints"])
        for name, model in models.items():
            out = predict(model, x)
            entry = {}
            if "action_type" in out:
                entry["action_type"] = out["action_type"].argmax(axis=1)
            if "action" in out:
                # the chunk's first action is the next one: the figure a chunk of 1 is scored by
                entry["action"] = normalization.actions(out["action"], demo.obs["joints"], model.cfg.joint_target)[:, 0]
                if model.cfg.joint_target == "tcp":
                    entry["action"][:, :6] = kinematics.solve_relative(demo.obs["joints"], entry["action"][:, :6])[0]
                errors.setdefault(name, []).append(entry["action"][:, :6] - demo.actions[:, :6])
                errors.setdefault(f"{name}_gripper", []).append(entry["action"][:, 6] - demo.actions[:, 6])
            predictions[name].append(entry)
    near_all = np.concatenate(near)
    joint_models = [n for n in ("combined", "controller", "hold") if n in errors]
    metrics = {
        "joint_rmse": {n: rmse(np.concatenate(errors[n])) for n in joint_models},
        "joint_rmse_near_transitions": {n: rmse(np.concatenate(errors[n])[near_all]) for n in joint_models},
        "gripper_rmse_mm": {n: 1000 * rmse(np.concatenate(errors[f"{n}_gripper"])) for n in ("combined", "controller")
                            if f"{n}_gripper" in errors},
        "near_transition_frames": int(near_all.sum()),
    }
    truth_all = np.concatenate(truth_types)
    for name in [n for n in ("combined", "segmentation") if n in models]:
        predicted_all = np.concatenate([p["action_type"] for p in predictions[name]])
        timing, true_count, predicted_count = [], 0, 0
        for p, lab in zip(predictions[name], truth_types):
            e, t, c = transition_timing(lab, p["action_type"])
            timing += e
            true_count += t
            predicted_count += c
        metrics.setdefault("action_type_accuracy", {})[name] = float(np.mean(predicted_all == truth_all))
        metrics.setdefault("action_type_macro_f1_by_model", {})[name] = macro_f1(truth_all, predicted_all)
        metrics.setdefault("transition_timing_error_steps", {})[name] = float(np.mean(timing)) if timing else None
        metrics.setdefault("transitions", {})[name] = {"true": true_count, "predicted": predicted_count,
                                                       "matched": len(timing)}
    metrics["action_type_macro_f1"] = metrics["action_type_macro_f1_by_model"]["combined"]
    return metrics, predictions


def write_figures(folder: Path, encoder, valid, valid_labels, predictions, first_demo, action_config,
                  rate_hz) -> list[Path]:
    """The figures of the first held-out demonstration (and the action types of `first_demo`)."""
    first = valid[0]
    title = first.source.rsplit(":", 1)[-1]
    paths = [figures.plot_action_types(first_demo.obs["gripper"], rate_hz, action_config, folder / "action_types.png",
                                       first_demo.source.rsplit(":", 1)[-1])]
    if encoder is not None:
        frames = np.linspace(0, len(first) - 1, 4).astype(int)
        with torch.no_grad():
            encoder.eval()
            stereo = torch.from_numpy(np.stack([first.obs["rgb_left"][frames], first.obs["rgb_right"][frames]], axis=1))
            reconstruction = encoder(stereo).numpy()
        truth = depth_targets(first.obs["depth"][frames], encoder.cfg).numpy()
        paths.append(figures.plot_depth_reconstructions(first.obs["rgb_left"][frames], truth, reconstruction,
                                                        folder / "depth_reconstruction.png", encoder.cfg.depth_range))
    return paths + [
        figures.plot_action_type_prediction(valid_labels[0], {n: predictions[n][0]["action_type"]
                                                              for n in ("combined", "segmentation") if n in predictions},
                                            rate_hz, folder / "action_type_prediction.png", title),
        figures.plot_joint_prediction(first.actions[:, :6], {n: predictions[n][0]["action"][:, :6]
                                                             for n in ("combined", "controller") if n in predictions},
                                      valid_labels[0], rate_hz, folder / "joint_prediction.png", title),
    ]


def summary_lines(m: dict) -> list[str]:
    jr, jn = m["joint_rmse"], m["joint_rmse_near_transitions"]
    located = m["encoder"].get("held_out_locations")
    return [
        (f"encoder depth RMSE on held-out frames: {100 * m['encoder']['valid_rmse_m']:.1f} cm"
         if m["encoder"]["valid_rmse_m"] is not None else "no encoder: the privileged diagnostic reads true object poses"),
        *([("object position error on held-out frames in view: "
            + ", ".join(f"{n} {v:.1f} cm" if v is not None else f"{n} -" for n, v in located["position_error_cm"].items())
            + f"; in view right in {100 * located['in_view_accuracy']:.0f} %")] if located else []),
        *([("within 30 cm of the camera: " + ", ".join(
            f"{n} {v:.1f} cm (per-episode bias {located['near_episode_bias_cm'][n]:.1f} cm)" if v is not None else f"{n} -"
            for n, v in located["near_position_error_cm"].items()))] if located and "near_position_error_cm" in located else []),
        "action types (" + ", ".join(ACTION_TYPE_NAMES) + "): macro-F1 "
        + ", ".join(f"{n} {v:.3f}" for n, v in m["action_type_macro_f1_by_model"].items())
        + "; timing error " + ", ".join(f"{n} {v:.1f}" if v is not None else f"{n} -"
                                        for n, v in m["transition_timing_error_steps"].items()) + " steps",
        "joint-action RMSE (rad): " + ", ".join(f"{n} {v:.4f}" for n, v in jr.items())
        + (f"; on the training demonstrations: combined {m['joint_rmse_train']['combined']:.4f}" if "joint_rmse_train" in m else ""),
        f"  within +-{NEAR_TRANSITION_S:g} s of transitions: " + ", ".join(f"{n} {v:.4f}" for n, v in jn.items()),
    ]
