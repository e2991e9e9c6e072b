"""GraspProposalSystem: the GPN as a Drake LeafSystem, and the grasp skill library.

Inputs:  depth (ImageDepth32F from the overhead camera), camera_pose (RigidTransform X_WC).
Outputs: grasp_pose (RigidTransform: tcp pose in the world, approaching straight down),
         grasp_score (1: stage-1 probability of the cell x stage-2 probability of the chosen centre,
         0 if none).
Coarse to fine as in the thesis: stage 1 scores the 15 x 15 cells, and stage 2 refines the best
one (if above the threshold) to a centre, a yaw and a height.
The thesis takes the best product of the two stages' probabilities; stage 2 learns only from
cells that hold a grasp, though, and its confidence on piles it has not seen says little about
whether one does: on 27 validation piles of 279 dense cup piles, stage 1's best cell held a
usable grasp in 12, the best product's in 9 (on the 50 held-out evaluation piles, 26 and 18).
Stage 2's confidence is the probability of its centre, summed over the yaw bins there: a cup
standing upright offers six rim pairs at one centre, and stage 2 learns to spread its probability
over every one the fingers can reach (train.stage2_loss). Where the skill was trained on a camera that
looks straight down on the bin's centre, each stage's answer is the mean over the image and its
three mirrors (the mirrors it was trained on).

The skill library is a folder with one sub-folder per object kind, each what
`train_gpn.py --out <library>/<object>` writes; `load_skill(library, object)` finds one by name.
"""

from pathlib import Path

import numpy as np
import torch
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import LeafSystem, ValueProducer
from pydrake.systems.sensors import ImageDepth32F

from hmlfd.errors import HmlfdError
from hmlfd.grasping.gpn import bin_height_map, cell_map_pixels, crop, floor_height_in_bin, load_gpn
from hmlfd.grasping.labels import GRID, NUM_CLASSES, YAW_BINS, decode_class, mirror_class, mirror_image_axes


def skill_folder(path: Path, object_name: str) -> Path:
    """The skill for `object_name`: `path` itself if it holds a gpn.pt, else `<path>/<object>`
    of a skill library."""
    path = Path(path)
    if (path / "gpn.pt").is_file():
        return path
    folder = path / object_name
    if not folder.is_dir():
        have = sorted(p.name for p in path.iterdir() if (p / "gpn.pt").is_file()) if path.is_dir() else []
        raise HmlfdError(f"no grasp skill for {object_name!r} in {path} (it has: {', '.join(have) or 'none'})")
    return folder


def load_skill(path: Path, object_name: str):
    """(cfg, stage1, stage2, meta) of a skill library's (or a skill folder's) skill."""
    return load_gpn(skill_folder(path, object_name), object_name)


class GraspProposal:
    """The GPN's inference on one depth image, outside any diagram (the system wraps it)."""

    def __init__(self, cfg, stage1, stage2, meta, mirrors: bool = True):
        self.cfg, self.stage1, self.stage2, self.meta = cfg, stage1, stage2, meta
        # (flip grid rows, flip grid columns) of each view averaged; the image axis each flips
        self.flips = dict(meta.get("mirror_flips") or {}) if mirrors else {}
        self.views = ([(False, False), (True, False), (False, True), (True, True)] if self.flips
                      else [(False, False)])
        self.class_of_mirror = [torch.from_numpy(mirror_class(np.arange(NUM_CLASSES), *view)) for view in self.views]
        for key in ("bin_pose", "bin_inner_half_size", "camera_X_WC", "camera_K", "floor_distance", "opening"):
            if key not in meta:
                raise HmlfdError(f"grasp skill for {meta.get('object')!r} lacks {key!r}; retrain it with train_gpn.py")
        # The camera is fixed to the bin: wherever the bin stands, it sits where it did in training.
        self.X_CBin = RigidTransform(np.asarray(meta["camera_X_WC"])).inverse() @ RigidTransform(np.asarray(meta["bin_pose"]))
        self.half = np.asarray(meta["bin_inner_half_size"])
        self.K = np.asarray(meta["camera_K"])
        self.cell_pixels = cell_map_pixels(self.half, cfg)

    @torch.no_grad()
    def propose(self, depth: np.ndarray, X_WC: RigidTransform):
        """(X_WTcp, score) of the best grasp, or (None, 0.0)."""
        if depth.shape[:2] != (self.cfg.image_size, self.cfg.image_size):
            raise HmlfdError(f"depth image is {depth.shape[:2]}, the skill expects {self.cfg.image_size}^2")
        X_WBin = X_WC @ self.X_CBin
        X_WC4, X_WBin4 = X_WC.GetAsMatrix4(), X_WBin.GetAsMatrix4()
        floor_distance = float(self.meta["floor_distance"])
        floor_in_bin = floor_height_in_bin(X_WC4, X_WBin4, floor_distance)
        heights = bin_height_map(depth, X_WC4, self.K, X_WBin4, self.half, floor_in_bin, self.cfg)
        p1 = self._cell_probabilities(torch.from_numpy(heights[None]))
        r, c = divmod(int(np.argmax(p1)), GRID)  # stage 1's best cell (see the module's docstring)
        if p1[r, c] < self.cfg.threshold:
            return None, 0.0
        floor_z = X_WC.translation()[2] - floor_distance
        p2, heights2 = self._refine(torch.from_numpy(crop(heights, self.cell_pixels[r, c], self.cfg.crop_size)[None]))
        per_offset = p2[0].reshape(-1, YAW_BINS)  # (81 offsets, 6 yaw bins)
        offset = int(per_offset.sum(axis=1).argmax())
        cls = offset * YAW_BINS + int(per_offset[offset].argmax())
        xy, yaw = decode_class(cls, r, c, self.half)
        z_bin = float(heights2[0]) * self.cfg.height_scale  # the grasp centre above the floor
        p_W = np.ravel(X_WBin @ np.array([xy[0], xy[1], 0.0]))
        p_W[2] = floor_z + max(z_bin, 0.005)
        yaw_W = yaw + float(X_WBin.rotation().ToRollPitchYaw().yaw_angle())
        R = RotationMatrix.MakeZRotation(yaw_W) @ RotationMatrix.MakeXRotation(np.pi)  # z down, x along the grasp
        return RigidTransform(R, p_W), float(p1[r, c] * per_offset[offset].sum())

    def _image_axes(self, view, offset: int) -> list[int]:
        return mirror_image_axes(self.flips, *view, offset=offset)

    @torch.no_grad()
    def _cell_probabilities(self, images):
        """(15, 15) stage-1 probabilities of one image (1, 1, H, W), the mean over its views."""
        views = torch.cat([torch.flip(images, self._image_axes(view, 2)) for view in self.views])
        grids = torch.sigmoid(self.stage1(views)).reshape(-1, GRID, GRID)
        back = [torch.flip(grid, [k for k, on in enumerate(view) if on]) for grid, view in zip(grids, self.views)]
        return torch.stack(back).mean(dim=0).numpy()

    @torch.no_grad()
    def _refine(self, crops):
        """Stage 2 on crops (B, 1, c, c): class probabilities (B, 486) and heights (B,), the means
        over the crops' views (a mirrored crop's class c is the original's mirror_class(c))."""
        probabilities, heights = [], []
        for view, classes in zip(self.views, self.class_of_mirror):
            logits, height = self.stage2(torch.flip(crops, self._image_axes(view, 2)))
            probabilities.append(torch.softmax(logits, dim=1)[:, classes])
            heights.append(height)
        return torch.stack(probabilities).mean(dim=0).numpy(), torch.stack(heights).mean(dim=0).numpy()

    def virtual_view(self, points_W: np.ndarray, centre_xy, floor_z: float):
        """(depth (H, W, 1), X_WC): the depth image the skill's overhead camera would take if its
        bin's floor were at height `floor_z`, centred on `centre_xy` and turned like the world,
        rendered from world points (M, 3) seen by another camera (a z-buffer; pixels that no
        point reaches read as floor). This is how a skill trained on bin piles looks at an
        object that lies anywhere: through the wrist camera."""
        floor_distance = float(self.meta["floor_distance"])
        X_BinC = self.X_CBin.inverse()
        p_floor_bin = X_BinC.translation() + X_BinC.rotation().matrix()[:, 2] * floor_distance  # under the camera (its z looks down)
        X_WBin = RigidTransform([centre_xy[0] - p_floor_bin[0], centre_xy[1] - p_floor_bin[1], floor_z - p_floor_bin[2]])
        X_WC = X_WBin @ X_BinC
        size = self.cfg.image_size
        depth = np.full(size * size, np.inf, dtype=np.float32)
        X_CW = X_WC.inverse().GetAsMatrix4()
        p_C = points_W @ X_CW[:3, :3].T + X_CW[:3, 3]
        ahead = p_C[:, 2] > 1e-3
        uvw = p_C[ahead] @ self.K.T
        u, v = (uvw[:, :2] / uvw[:, 2:3]).T
        inside = (u >= -0.5) & (u < size - 0.5) & (v >= -0.5) & (v < size - 0.5)
        pixel = np.round(v[inside]).astype(int) * size + np.round(u[inside]).astype(int)
        np.minimum.at(depth, pixel, p_C[ahead][inside, 2].astype(np.float32))
        depth = depth.reshape(size, size)
        # A coarser source leaves single-pixel gaps: fill each from its nearest (3 x 3) neighbours.
        padded = np.pad(depth, 1, constant_values=np.inf)
        neighbours = np.min([padded[1 + dv:1 + dv + size, 1 + du:1 + du + size]
                             for dv in (-1, 0, 1) for du in (-1, 0, 1)], axis=0)
        depth = np.where(np.isfinite(depth), depth, neighbours)
        depth = np.where(np.isfinite(depth), depth, floor_distance).astype(np.float32)
        return depth[..., None], X_WC

    def search(self, points_W: np.ndarray, centre_xy, floor_z: float, reach: float):
        """(X_WTcp, score) of the best grasp over virtual views centred on a grid around
        `centre_xy` that covers +-`reach` m (view spacing: the bin's inner half size), or (None, 0)."""
        best = (None, 0.0)
        offsets = [np.arange(-reach, reach + 1e-9, h) if reach >= h else np.zeros(1) for h in self.half[:2]]
        for dx in offsets[0]:
            for dy in offsets[1]:
                image, X_WC = self.virtual_view(points_W, np.asarray(centre_xy) + [dx, dy], floor_z)
                X, score = self.propose(image, X_WC)
                if X is not None and score > best[1]:
                    best = (X, score)
        return best


class GraspProposalSystem(LeafSystem):
    def __init__(self, skill: Path, object_name: str):
        """`skill`: a skill library or one skill's folder (see skill_folder)."""
        super().__init__()
        self._gpn = GraspProposal(*load_skill(skill, object_name))
        self.DeclareAbstractInputPort("depth", AbstractValue.Make(ImageDepth32F()))
        self.DeclareAbstractInputPort("camera_pose", AbstractValue.Make(RigidTransform()))
        # One GPN inference per new image, shared by both outputs (a cache entry, not a member).
        self._proposal = self.DeclareCacheEntry(
            "gpn proposal",
            ValueProducer(allocate=lambda: AbstractValue.Make((RigidTransform(), 0.0)), calc=self._calc_proposal),
            {self.all_input_ports_ticket()},
        )
        ticket = {self._proposal.ticket()}
        self.DeclareAbstractOutputPort("grasp_pose", lambda: AbstractValue.Make(RigidTransform()), self._calc_pose, ticket)
        self.DeclareVectorOutputPort("grasp_score", 1, self._calc_score, ticket)

    def _calc_proposal(self, context, value):
        depth = np.array(self.get_input_port(0).Eval(context).data)
        X, score = self._gpn.propose(depth, self.get_input_port(1).Eval(context))
        value.set_value((X if X is not None else RigidTransform(), score))

    def _calc_pose(self, context, output):
        output.set_value(self._proposal.Eval(context)[0])

    def _calc_score(self, context, output):
        output.SetFromVector([self._proposal.Eval(context)[1]])
