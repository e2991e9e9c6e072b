"""Figures of policy training, like the thesis' figures 5.4 and 5.6-5.13."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hmlfd.learning.action_types import (  # noqa: E402
    ACTION_TYPE_NAMES, ActionTypeConfig, action_types, gripper_derivative, moving_average, segments)
from hmlfd.recording.plots import JOINT_NAMES  # noqa: E402

TYPE_COLOURS = ("0.85", "tab:green", "tab:orange")


def _shade_types(ax, t, labels):
    for start, end, kind in segments(labels):
        if kind:
            ax.axvspan(t[start], t[min(end, len(t) - 1)], color=TYPE_COLOURS[kind], alpha=0.25, lw=0)


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_action_types(gripper: np.ndarray, rate_hz: float, config: ActionTypeConfig, path: Path, title: str = "") -> Path:
    """Figures 5.6-5.9 in one: the raw gripper opening, its moving average, and the derivative
    with the threshold, each shaded by action type (green grasp, orange release)."""
    g = np.asarray(gripper, dtype=float).reshape(-1)
    t = np.arange(len(g)) / rate_hz
    labels = action_types(g, config)
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    axes[0].plot(t, 1000 * g, color="k", lw=1)
    axes[0].set_ylabel("opening (mm)")
    axes[0].set_title(f"gripper signal{' - ' + title if title else ''} (fig. 5.6)")
    axes[1].plot(t, 1000 * moving_average(g, config.window), color="tab:blue", lw=1.5)
    axes[1].set_ylabel("mm")
    axes[1].set_title(f"moving average, window {config.window} (fig. 5.7)")
    axes[2].plot(t, 1000 * gripper_derivative(g, config), color="tab:purple", lw=1.2)
    for sign in (-1, 1):
        axes[2].axhline(sign * 1000 * config.threshold, color="0.4", ls="--", lw=0.8)
    axes[2].set_ylabel("mm / sample")
    axes[2].set_title(f"derivative and action types (figs. 5.8-5.9): offsets {config.grasp_offset} / "
                      f"{config.release_offset} samples")
    axes[2].set_xlabel("time (s)")
    for ax in axes:
        _shade_types(ax, t, labels)
    handles = [plt.Rectangle((0, 0), 1, 1, color=c, alpha=0.4) for c in TYPE_COLOURS[1:]]
    axes[0].legend(handles, ACTION_TYPE_NAMES[1:], loc="upper right", fontsize=8)
    return _save(fig, path)


def plot_depth_reconstructions(rgb_left, truth, reconstruction, path: Path, depth_range: float) -> Path:
    """Figure 5.4: left wrist image, ground-truth depth and reconstruction for held-out frames."""
    n = len(truth)
    low, high = depth_range * float(np.min(truth)), depth_range * float(np.max(truth))
    fig, axes = plt.subplots(n, 3, figsize=(7.5, 2.5 * n), squeeze=False)
    for i in range(n):
        axes[i, 0].imshow(rgb_left[i])
        for ax, img in ((axes[i, 1], truth[i]), (axes[i, 2], reconstruction[i])):
            ax.imshow(depth_range * img[0], cmap="viridis_r", vmin=low, vmax=high)
        rmse_cm = 100 * depth_range * float(np.sqrt(np.mean((truth[i] - reconstruction[i]) ** 2)))
        axes[i, 2].set_title(f"RMSE {rmse_cm:.1f} cm", fontsize=8)
    for ax, name in zip(axes[0], ("left RGB", "depth (truth)", "reconstruction")):
        ax.set_title(name if ax is not axes[0, 2] else f"{name}\n{ax.get_title()}", fontsize=9)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    return _save(fig, path)


def plot_action_type_prediction(truth, predicted: dict, rate_hz: float, path: Path, title: str = "") -> Path:
    """Figure 5.11: the action type over time, ground truth against each model's prediction."""
    t = np.arange(len(truth)) / rate_hz
    fig, ax = plt.subplots(figsize=(9, 3))
    ax.step(t, truth, where="post", color="tab:green", lw=3, alpha=0.6, label="ground truth")
    for (name, labels), colour in zip(predicted.items(), ("tab:blue", "tab:red")):
        ax.step(t, labels, where="post", color=colour, lw=1.2, label=name)
    ax.set_yticks(range(len(ACTION_TYPE_NAMES)), ACTION_TYPE_NAMES)
    ax.set_xlabel("time (s)")
    ax.set_title(f"action types on a held-out demonstration{' - ' + title if title else ''}")
    ax.legend(fontsize=8, loc="upper right")
    return _save(fig, path)


def plot_joint_prediction(demonstrated, predicted: dict, labels, rate_hz: float, path: Path, title: str = "") -> Path:
    """Figure 5.13: demonstrated next joint targets against each model's prediction, per joint."""
    t = np.arange(len(demonstrated)) / rate_hz
    fig, axes = plt.subplots(3, 2, figsize=(10, 7), sharex=True)
    for j, ax in enumerate(axes.T.ravel()):
        _shade_types(ax, t, labels)
        ax.plot(t, demonstrated[:, j], color="k", lw=2.5, alpha=0.5, label="demonstrated")
        for (name, values), colour in zip(predicted.items(), ("tab:blue", "tab:red")):
            ax.plot(t, values[:, j], color=colour, lw=1, label=name)
        ax.set_title(JOINT_NAMES[j], fontsize=9)
        ax.set_ylabel("rad")
    axes[0, 0].legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    fig.suptitle(f"next joint targets on a held-out demonstration{' - ' + title if title else ''}", fontsize=10)
    return _save(fig, path)
