"""A pile's labels drawn on its depth image, like the thesis' figure 4.2."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from hmlfd.grasping.labels import GRID, PileLabels, cell_centre, decode_class  # noqa: E402
from hmlfd.grasping.piles import project  # noqa: E402


def plot_pile_labels(depth, tips_W, free, usable, labels: PileLabels, camera, X_WBin, half_size, out: Path,
                     title: str = "") -> Path:
    """Left: fingertip cubes of usable grasps (green), of free ones that are still unusable
    (tilted, or an open finger's way down blocked: orange) and of colliding ones (red). Right:
    positive stage-1 cells and each cell's stage-2 grasp (centre and fingertip axis)."""
    X_WC, K = camera["X_WC"], camera["K"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    for ax in axes:
        ax.imshow(depth[:, :, 0], cmap="gray_r", vmin=np.percentile(depth, 1), vmax=np.percentile(depth, 99))
        ax.set_xticks([])
        ax.set_yticks([])
    uv = project(tips_W, X_WC, K)  # (N, G, 2, 2)
    for n in range(uv.shape[0]):
        for g in range(uv.shape[1]):
            colour = "lime" if usable[n, g] else "orange" if free[n, g] else "red"
            axes[0].plot(uv[n, g, :, 0], uv[n, g, :, 1], "s", ms=3, color=colour)
    axes[0].set_title("grasps: usable (green), cubes free but unusable (orange), colliding (red)", fontsize=9)

    hx, hy = half_size
    R, p = X_WBin.rotation().matrix(), X_WBin.translation()

    def to_pixels(xy_bin, z=0.0):
        pts = np.column_stack([xy_bin, np.full(len(xy_bin), z)]) @ R.T + p
        return project(pts, X_WC, K)

    sx, sy = 2 * hx / GRID, 2 * hy / GRID
    for (r, c), cls in zip(labels.cells, labels.classes):
        centre = cell_centre(r, c, half_size)
        corners = centre + np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]) / 2
        axes[1].add_patch(Polygon(to_pixels(corners), fill=False, edgecolor="cyan", lw=1))
        xy, yaw = decode_class(cls, r, c, half_size)
        ends = xy + 0.02 * np.array([[np.cos(yaw), np.sin(yaw)], [-np.cos(yaw), -np.sin(yaw)]])
        line = to_pixels(ends)
        axes[1].plot(line[:, 0], line[:, 1], "-", color="yellow", lw=1.5)
    axes[1].set_title(f"stage 1: {len(labels.cells)} positive cells of {GRID}x{GRID}; stage 2: grasp axis")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return Path(out)
