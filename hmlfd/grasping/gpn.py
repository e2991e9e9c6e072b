"""GPN, the two-stage grasp proposal network of the thesis (§4.3), in torch.

Both stages read the overhead depth image as an orthographic height map of the bin (our
change, `bin_height_map`): each pixel a fixed 4 x 4 mm square of the bin's floor, its value the
highest point seen above it. In the camera's own image a cup's rim 10 cm up near the bin's end
appears a whole grid cell further out than it stands (parallax, 0.2 m x 0.1 / 0.65), so the
same filters could not say which cell it stands in; on the map every cell is the same pixels,
and the mirrors are exact. Stage 1's best cell held a usable cup grasp in 12 of 27 validation piles
instead of 6, and the skill lifted a cup from 48 of 50 held-out dense piles instead of 36
(docs/grasping.md).
Stage 1: the height map -> 225 logits, one per cell of the 15 x 15 grid over the bin;
multi-label, sigmoid cross-entropy; ELU activations. It is fully convolutional: a score map read
at each cell's centre pixel, so every cell is judged by the same filters (with a dense head per cell, 216 piles were memorised: train P/R 0.90/1.00, valid 0.37/0.41).
Stage 2: a square crop of the height map centred on one cell -> 486 logits (9 x 9 centre
offsets x 6 yaw bins, see labels.py); softmax cross-entropy towards every usable grasp of the
cell (labels.cell_class_targets; the thesis has one label); ELU. Our addition: a second head regresses the grasp centre's height above the floor (L1). A rule read off the
depth image (the highest surface near the centre, less a learned depth) was more than 8 mm too
high for a third of the usable nut grasps: where a neighbour leans over the nut, or it is tilted.
The thesis' figures 4.7 and 4.8 (the layer tables) are lost, so both presets are ours:
`default` trains in minutes on a CPU, `thesis` is wider and deeper.

A checkpoint is {"config": dict, "stage1": state_dict, "stage2": state_dict, "meta": dict},
plain tensors and primitives only, and is loaded with torch.load(weights_only=True).
"""

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from hmlfd.errors import HmlfdError
from hmlfd.grasping.labels import GRID, NUM_CLASSES

CHECKPOINT_NAME = "gpn.pt"
FORMAT_VERSION = 4  # 2: fully convolutional stage 1; 3: stage 2 regresses the grasp height; 4: the bin's height map


@dataclass
class GpnConfig:
    preset: str = "default"
    image_size: int = 128  # the overhead camera's depth image, pixels a side
    map_resolution: float = 0.004  # m: a pixel of the bin's height map
    map_margin: float = 0.02  # m the map reaches beyond the bin's inside (onto its walls)
    crop_size: int = 32
    # stage 1: two stride-2 convolutions, then dilated ones (receptive field 55 px, about 23 cm)
    stage1_channels: list[int] = field(default_factory=lambda: [16, 32, 32, 32, 32])
    stage2_channels: list[int] = field(default_factory=lambda: [32, 64, 64])
    stage2_hidden: int = 256
    height_scale: float = 0.1  # m: heights are divided by this before the network
    threshold: float = 0.5  # stage-1 probability above which a cell is cropped for stage 2


PRESETS = {
    "default": GpnConfig(),
    "thesis": GpnConfig(preset="thesis", stage1_channels=[32, 64, 128, 128, 128, 256],
                        stage2_channels=[64, 128, 128, 256], stage2_hidden=1024),
}


def conv_tower(channels: list[int], in_channels: int = 1) -> nn.Sequential:
    layers, c = [], in_channels
    for out in channels:
        layers += [nn.Conv2d(c, out, 3, stride=2, padding=1), nn.ELU()]
        c = out
    return nn.Sequential(*layers)


class Stage1Net(nn.Module):
    """Heights (B, 1, H, W) -> (B, 225) cell logits: a score map at 1/4 resolution, sampled at
    the cells' centre pixels (`cell_uv`, set from the pile data before training, saved with the weights)."""

    def __init__(self, cfg: GpnConfig):
        super().__init__()
        layers, c = [], 1
        for k, out in enumerate(cfg.stage1_channels):
            stride, dilation = (2, 1) if k < 2 else (1, 2)
            layers += [nn.Conv2d(c, out, 3, stride=stride, padding=dilation, dilation=dilation), nn.ELU()]
            c = out
        self.features = nn.Sequential(*layers, nn.Conv2d(c, 1, 1))
        self.register_buffer("cell_uv", torch.zeros(GRID * GRID, 2))

    def set_cell_pixels(self, pixels: np.ndarray) -> None:
        """(15, 15, 2) pixel (u, v) of each cell's centre on the height map (cell_map_pixels)."""
        self.cell_uv.copy_(torch.as_tensor(np.asarray(pixels, dtype=np.float32).reshape(-1, 2)))

    def forward(self, heights):  # (B, 1, H, W) -> (B, 225)
        scores = self.features(heights)
        size = torch.tensor([heights.shape[3], heights.shape[2]], dtype=self.cell_uv.dtype)
        grid = (self.cell_uv + 0.5) / size * 2 - 1  # pixel centres -> [-1, 1], x = u
        grid = grid.expand(heights.shape[0], -1, -1)[:, None]  # (B, 1, 225, 2)
        return nn.functional.grid_sample(scores, grid, align_corners=False)[:, 0, 0]


class Stage2Net(nn.Module):
    def __init__(self, cfg: GpnConfig):
        super().__init__()
        self.features = conv_tower(cfg.stage2_channels)
        side = cfg.crop_size // 2 ** len(cfg.stage2_channels)
        self.hidden = nn.Sequential(nn.Flatten(), nn.Linear(cfg.stage2_channels[-1] * side * side, cfg.stage2_hidden),
                                    nn.ELU())
        self.classes = nn.Linear(cfg.stage2_hidden, NUM_CLASSES)
        self.height = nn.Linear(cfg.stage2_hidden, 1)

    def forward(self, crops):
        """(B, 1, c, c) -> class logits (B, 486) and the grasp centre's height above the floor
        (B,), in the height map's units (m / height_scale)."""
        hidden = self.hidden(self.features(crops))
        return self.classes(hidden), self.height(hidden)[:, 0]


def map_shape(half_size, cfg: GpnConfig) -> tuple[int, int]:
    """(rows along the bin's x, columns along its y) of the bin's height map."""
    return tuple(int(round(2 * (h + cfg.map_margin) / cfg.map_resolution)) for h in np.asarray(half_size)[:2])


def cell_map_pixels(half_size, cfg: GpnConfig) -> np.ndarray:
    """(15, 15, 2) pixel (u = column, v = row) of every grid cell's centre on the height map."""
    half = np.asarray(half_size, dtype=float)[:2]
    centres = (np.arange(GRID) + 0.5) / GRID * 2 * half[:, None] - half[:, None]  # (2, 15): x of rows, y of cols
    v, u = (centres + half[:, None] + cfg.map_margin) / cfg.map_resolution - 0.5
    return np.stack(np.meshgrid(u, v), axis=-1).astype(np.float32)


def bin_height_map(depth: np.ndarray, X_WC: np.ndarray, K: np.ndarray, X_WBin: np.ndarray, half_size,
                   floor_z: float, cfg: GpnConfig) -> np.ndarray:
    """Depth (H, W[, 1]) m from the camera at X_WC (4x4) with intrinsics K -> the bin's height map
    (1, rows, cols) float32: the highest point seen over each pixel's square of the bin's floor,
    above the floor (at `floor_z` in the bin's frame), divided by cfg.height_scale. The camera's
    pixels are coarser than the map's on the floor: a pixel no ray reached takes the lowest of its
    8 neighbours that one did, and else reads 0, as the floor does. Those are the shadows of
    objects, which the labels' finger check also counts as free (labels.fingers_clear reads only
    the points seen)."""
    from hmlfd.grasping.labels import depth_points

    rows, cols = map_shape(half_size, cfg)
    half = np.asarray(half_size, dtype=float)[:2]
    points = depth_points(np.where(np.isfinite(depth), depth, np.inf), X_WC, K)
    points = points[np.isfinite(points).all(axis=1)]
    X_BinW = np.linalg.inv(X_WBin)
    p = points @ X_BinW[:3, :3].T + X_BinW[:3, 3]
    i, j = (np.floor((p[:, :2] + half + cfg.map_margin) / cfg.map_resolution).astype(int)).T
    inside = (i >= 0) & (i < rows) & (j >= 0) & (j < cols)
    highest = np.full(rows * cols, -np.inf, dtype=np.float32)
    np.maximum.at(highest, i[inside] * cols + j[inside], np.clip(p[inside, 2] - floor_z, 0.0, None).astype(np.float32))
    heights = np.where(np.isfinite(highest), highest, np.inf).reshape(rows, cols)
    padded = np.pad(heights, 1, constant_values=np.inf)
    lowest = np.min([padded[1 + a:1 + a + rows, 1 + b:1 + b + cols] for a in (-1, 0, 1) for b in (-1, 0, 1)], axis=0)
    heights = np.where(np.isfinite(heights), heights, lowest)
    heights = np.where(np.isfinite(heights), heights, 0.0)
    return (heights / cfg.height_scale)[None].astype(np.float32)


def floor_height_in_bin(X_WC: np.ndarray, X_WBin: np.ndarray, floor_distance: float) -> float:
    """m: the bin floor's height in the bin's frame, `floor_distance` straight down the camera's z."""
    X_BinC = np.linalg.inv(X_WBin) @ X_WC
    return float((X_BinC[:3, 3] + X_BinC[:3, 2] * floor_distance)[2])


def crop(heights: np.ndarray, uv, size: int) -> np.ndarray:
    """A size x size crop of (1, H, W) centred on pixel (u, v) = (column, row), zero-padded."""
    half = size // 2
    padded = np.pad(heights, ((0, 0), (half, half), (half, half)))
    u, v = int(round(uv[0])), int(round(uv[1]))
    return padded[:, v:v + size, u:u + size]


def save_gpn(directory: Path, cfg: GpnConfig, stage1: nn.Module, stage2: nn.Module, meta: dict) -> Path:
    from hmlfd.files import atomic_output

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / CHECKPOINT_NAME
    with atomic_output(path) as tmp:
        torch.save({"format": FORMAT_VERSION, "config": asdict(cfg), "stage1": stage1.state_dict(),
                    "stage2": stage2.state_dict(), "meta": meta}, tmp)
    return path


def load_gpn(directory: Path, object_name: str | None = None):
    """(cfg, stage1, stage2, meta) from `<directory>/gpn.pt`; every problem is a one-line error."""
    path = Path(directory) / CHECKPOINT_NAME if Path(directory).is_dir() else Path(directory)
    if not path.is_file():
        raise HmlfdError(f"no GPN checkpoint at {path} (train one with scripts/train_gpn.py --out {directory})")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise HmlfdError(f"{path} is not a readable GPN checkpoint ({' '.join(str(e).split())[:200]})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT_VERSION or "config" not in blob:
        raise HmlfdError(f"{path} is not a GPN checkpoint of format {FORMAT_VERSION}")
    try:
        cfg = GpnConfig(**blob["config"])
    except TypeError as e:
        raise HmlfdError(f"{path}: config does not match this version of hmlfd ({e})") from None
    meta = blob.get("meta", {})
    if object_name is not None and meta.get("object") != object_name:
        raise HmlfdError(f"{path} is the grasp skill for {meta.get('object')!r}, not {object_name!r}")
    stage1, stage2 = Stage1Net(cfg), Stage2Net(cfg)
    try:
        stage1.load_state_dict(blob["stage1"])
        stage2.load_state_dict(blob["stage2"])
    except (RuntimeError, KeyError) as e:
        raise HmlfdError(f"{path}: weights do not match its config ({' '.join(str(e).split())[:200]})") from None
    stage1.eval()
    stage2.eval()
    return cfg, stage1, stage2, meta
