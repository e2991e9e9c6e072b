"""Scores of a trained policy on held-out demonstrations (frames and boundaries)."""

import numpy as np

from hmlfd.learning.action_types import ACTION_TYPE_NAMES, transitions


def macro_f1(truth: np.ndarray, predicted: np.ndarray, classes: int = len(ACTION_TYPE_NAMES)) -> float:
    """Mean over classes of the per-frame F1 (a class absent from both counts as 1)."""
    scores = []
    for k in range(classes):
        tp = np.sum((predicted == k) & (truth == k))
        fp = np.sum((predicted == k) & (truth != k))
        fn = np.sum((predicted != k) & (truth == k))
        scores.append(1.0 if tp + fp + fn == 0 else 2 * tp / (2 * tp + fp + fn))
    return float(np.mean(scores))


def near_transitions(labels: np.ndarray, radius: int) -> np.ndarray:
    """(T,) bool: within `radius` samples of a change of action type."""
    mask = np.zeros(len(labels), dtype=bool)
    for index, _, _ in transitions(labels):
        mask[max(index - radius, 0):index + radius] = True
    return mask


def rmse(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(errors)))) if errors.size else float("nan")


def transition_timing(truth: np.ndarray, predicted: np.ndarray) -> tuple[list[int], int, int]:
    """For each true change of action type, the distance in samples to the nearest predicted
    change between the same two types; plus the counts of true and predicted changes."""
    true_changes, predicted_changes = transitions(truth), transitions(predicted)
    errors = []
    for index, before, after in true_changes:
        same = [abs(i - index) for i, b, a in predicted_changes if (b, a) == (before, after)]
        if same:
            errors.append(min(same))
    return errors, len(true_changes), len(predicted_changes)


def boundary_scores(true_boundaries, predicted_boundaries, tolerance: int) -> dict:
    """Precision, recall and F1 of boundaries (sample indices) matched one to one within
    +-tolerance samples, greedily by distance."""
    true_b, pred_b = sorted(true_boundaries), sorted(predicted_boundaries)
    pairs = sorted((abs(t - p), i, j) for i, t in enumerate(true_b) for j, p in enumerate(pred_b) if abs(t - p) <= tolerance)
    used_t, used_p = set(), set()
    for _, i, j in pairs:
        if i not in used_t and j not in used_p:
            used_t.add(i)
            used_p.add(j)
    matched = len(used_t)
    precision = matched / len(pred_b) if pred_b else 0.0
    recall = matched / len(true_b) if true_b else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"precision": precision, "recall": recall, "f1": f1, "matched": matched,
            "true": len(true_b), "predicted": len(pred_b)}
