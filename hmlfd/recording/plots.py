"""Figures of a demonstration dataset, like the thesis' figures 3.6-3.9: end-effector paths in
3D for several demonstrations, and the pose, joints and gripper of one over time."""

from pathlib import Path

import h5py
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hmlfd.errors import HmlfdError  # noqa: E402
from hmlfd.recording.dataset import load_demo, read_dataset_info, recorded_scenario  # noqa: E402

JOINT_NAMES = ("shoulder pan", "shoulder lift", "elbow", "wrist 1", "wrist 2", "wrist 3")
KEYS = ("ee_pose", "joints", "gripper", "time", "step_index")


def _shade_steps(ax, t, steps):
    """Alternate light bands for the demonstrator's steps."""
    for k in range(int(steps.max()) + 1 if steps.size else 0):
        inside = np.flatnonzero(steps == k)
        if inside.size and k % 2 == 0:
            ax.axvspan(t[inside[0]], t[inside[-1]], color="0.92", zorder=0)


def plot_dataset(path: Path, out_dir: Path, num_paths: int = 5, demo: str | None = None) -> list[Path]:
    info = read_dataset_info(path)
    names = info["demos"]
    if not names:
        raise HmlfdError(f"{path} holds no demonstrations")
    demo = demo or names[0]
    if demo not in names:
        raise HmlfdError(f"{path} has no demo {demo!r} (it has {names[0]} .. {names[-1]})")
    task = recorded_scenario(path).task
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []

    # Figure 3.6 / 3.7: end-effector paths of several demonstrations.
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    for name in names[:num_paths]:
        p = load_demo(path, name, ["ee_pose"])["obs"]["ee_pose"][:, :3]
        ax.plot(p[:, 0], p[:, 1], p[:, 2], lw=1.2, label=name)
        ax.scatter(*p[0], marker="o", s=15)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(f"End-effector paths (tcp), task {task.name}")
    ax.legend(fontsize=7, loc="upper left")
    written.append(_save(fig, out_dir / "ee_paths_3d.png"))

    d = load_demo(path, demo, list(KEYS))["obs"]
    t, steps = d["time"][:, 0], np.round(d["step_index"][:, 0]).astype(int)

    # Figure 3.8: the full pose over time.
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for i, label in enumerate("xyz"):
        axes[0].plot(t, d["ee_pose"][:, i], label=label)
    for i, label in enumerate(("qw", "qx", "qy", "qz")):
        axes[1].plot(t, d["ee_pose"][:, 3 + i], label=label)
    axes[0].set_ylabel("position (m)")
    axes[1].set_ylabel("quaternion")
    axes[1].set_xlabel("time (s)")
    for ax in axes:
        _shade_steps(ax, t, steps)
        ax.legend(fontsize=8, ncol=4)
    axes[0].set_title(f"End-effector pose, {demo}, task {task.name} (grey bands: steps 1, 3, 5, ...)")
    written.append(_save(fig, out_dir / "ee_pose.png"))

    # Figure 3.9: joint values over time.
    fig, ax = plt.subplots(figsize=(9, 4))
    for i, label in enumerate(JOINT_NAMES):
        ax.plot(t, d["joints"][:, i], label=label)
    _shade_steps(ax, t, steps)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("joint angle (rad)")
    ax.set_title(f"UR10 joints, {demo}")
    ax.legend(fontsize=8, ncol=3)
    written.append(_save(fig, out_dir / "joints.png"))

    fig, ax = plt.subplots(figsize=(9, 3))
    ax.plot(t, d["gripper"][:, 0] * 1000, color="k")
    _shade_steps(ax, t, steps)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("opening (mm)")
    ax.set_title(f"RG2 opening, {demo}")
    written.append(_save(fig, out_dir / "gripper.png"))

    with h5py.File(path, "r") as f:
        g = f["data"][demo]["obs"]
        frames = np.linspace(0, g["rgb_left"].shape[0] - 1, 4).astype(int)
        fig, axes = plt.subplots(3, 4, figsize=(9, 7))
        for col, k in enumerate(frames):
            axes[0, col].imshow(g["rgb_left"][k])
            axes[1, col].imshow(g["rgb_right"][k])
            axes[2, col].imshow(g["depth"][k][:, :, 0], cmap="viridis_r", vmin=0.0, vmax=0.8)
            axes[0, col].set_title(f"t = {t[k]:.1f} s", fontsize=9)
        for row, label in enumerate(("rgb_left", "rgb_right", "depth")):
            axes[row, 0].set_ylabel(label)
        for ax in axes.ravel():
            ax.set_xticks([])
            ax.set_yticks([])
        fig.suptitle(f"Wrist cameras, {demo} (thesis fig. 3.10)")
        written.append(_save(fig, out_dir / "cameras.png"))
    return written


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None):
    """plot_demonstrations.py / hmlfd plot-demos: the dataset's figures as PNG files."""
    from hmlfd.cli import ArgumentParser, positive_int

    p = ArgumentParser(prog="plot_demonstrations.py",
                       description="Plot a demonstration dataset (thesis figures 3.6-3.10) as PNG files.")
    p.add_argument("--data", type=Path, required=True, help="dataset from record_demonstrations.py")
    p.add_argument("--out", type=Path, default=Path("runs/plots"), help="folder for the PNGs (default runs/plots)")
    p.add_argument("--num-paths", type=positive_int, default=5, help="demos drawn in the 3D path plot (default 5)")
    p.add_argument("--demo", help="demo for the time plots (default: the first)")
    args = p.parse_args(argv)
    if not args.data.is_file():
        p.error(f"--data {args.data}: no such file")
    for path in plot_dataset(args.data, args.out, args.num_paths, args.demo):
        print(path)


def cli() -> None:
    from hmlfd.cli import run

    run(main)
