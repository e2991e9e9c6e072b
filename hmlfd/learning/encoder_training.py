"""Training the stereo-to-depth encoder (thesis Table 5.1) and its object-locating head, and the
figures that say how well it learned: depth RMSE and object position errors on held-out frames."""

import numpy as np
import torch
from torch import nn

from hmlfd.learning.encoder import (LOCATION_SCALE, EncoderConfig, StereoDepthEncoder, depth_targets, project, random_shift,
                                    rmse_loss)
from hmlfd.world.geometry import NEAR_RANGE_M, object_locations
from hmlfd.learning.recipe import TrainingConfig
from hmlfd.training import fit


class EncoderObjective(torch.nn.Module):
    """The encoder as trained: random-shift augmentation in training, then the depth
    reconstruction and, with `locate_objects`, the auxiliary head's object locations."""

    def __init__(self, encoder: StereoDepthEncoder):
        super().__init__()
        self.encoder = encoder

    def forward(self, stereo):
        shifts = torch.zeros(len(stereo), 2, 2)
        if self.training:
            stereo, shifts = random_shift(stereo, self.encoder.cfg.random_shift, with_shifts=True)
        features = self.encoder.features(stereo[:, 0], stereo[:, 1])
        locations = None
        if self.encoder.locator is not None:
            located = self.encoder.locate(features)
            if self.encoder.keypoints:  # the loss reads the keypoints, less the shift the image was given
                fx, fy = self.encoder.cfg.stereo[:2]
                moved = (shifts / torch.tensor([fx, fy])).flatten(1)[:, None]  # (B, 1, 4): left x, y, right x, y
                located = torch.cat([located, self.encoder.keypoints_of(features) - moved], dim=-1)
            locations = located.flatten(1)
        return self.encoder.decoder(features), locations


def location_targets(demo, encoder_cfg, camera) -> np.ndarray:
    """(T, objects * 4): each located object's position in the left camera's frame (m) and whether
    it is in view. `camera`: (X_TcpCamera, tan of half the field of view, the recording's object
    models in order)."""
    n = encoder_cfg.locate_objects
    positions, in_view = object_locations(demo.obs["ee_pose"], demo.obs["object_poses"][:, :7 * n], *camera)
    return np.concatenate([positions, in_view[..., None]], axis=-1).reshape(len(demo), -1)[:, :4 * encoder_cfg.locate_objects]


KEYPOINT_SCALE_PX = 32.0  # a keypoint error of this many pixels weighs as much as a position error of LOCATION_SCALE


def location_loss(predicted: torch.Tensor, target: torch.Tensor, encoder_cfg: EncoderConfig) -> torch.Tensor:
    """The linear locator: position RMSE (in LOCATION_SCALE units) over the objects in view. The
    keypoint locator: the mean pixel distance of each image's keypoint from the true point's
    projection, over the images it lies in. Both plus the in-view cross-entropy."""
    t = target.reshape(len(target), -1, 4)
    seen = t[..., 3]
    if encoder_cfg.locator == "keypoints":
        p = predicted.reshape(len(predicted), -1, 8)
        truth, depth = project(t[..., :3], encoder_cfg.stereo)
        fx, fy = encoder_cfg.stereo[:2]
        scale = torch.tensor([fx, fy, fx, fy], dtype=p.dtype)
        pixels = (p[..., 4:] - truth) * scale  # (B, n, 4)
        half = 0.5 * encoder_cfg.image_size
        inside = [((depth[..., i] > 0.02) & (truth[..., 2 * i:2 * i + 2] * scale[:2]).abs().lt(half).all(-1)).float()
                  for i in range(2)]
        distance = [torch.sqrt((pixels[..., 2 * i:2 * i + 2] ** 2).sum(-1) + 1e-6) for i in range(2)]
        mask = torch.stack(inside, -1) * seen[..., None]  # in the left view (the in-view label) and in this image
        position = (torch.stack(distance, -1) * mask).sum() / mask.sum().clamp(min=1.0) / KEYPOINT_SCALE_PX
    else:
        p = predicted.reshape(len(predicted), -1, 4)
        squared = ((p[..., :3] - t[..., :3]) ** 2).sum(-1) / LOCATION_SCALE ** 2
        position = torch.sqrt((squared * seen).sum() / seen.sum().clamp(min=1.0) + 1e-12)
    return position + 0.1 * nn.functional.binary_cross_entropy_with_logits(p[..., 3], seen)


def train_encoder(encoder: StereoDepthEncoder, demos, config: TrainingConfig, camera=None) -> list[float]:
    """Trains `encoder` on the frames of `demos`; returns the loss of each epoch."""
    stereo = torch.from_numpy(np.concatenate([np.stack([d.obs["rgb_left"], d.obs["rgb_right"]], axis=1) for d in demos]))
    depth = torch.cat([depth_targets(d.obs["depth"], encoder.cfg) for d in demos])
    parts = [depth.flatten(1)]
    if encoder.locator is not None:
        parts.append(torch.from_numpy(np.concatenate([location_targets(d, encoder.cfg, camera) for d in demos])).float())
    targets = torch.cat(parts, dim=1)
    depth_size = depth[0].numel()
    shape = depth.shape[1:]

    def loss(outputs, packed):
        reconstruction, locations = outputs
        total = rmse_loss(reconstruction, packed[:, :depth_size].reshape(-1, *shape))
        if locations is not None:
            total = total + location_loss(locations, packed[:, depth_size:], encoder.cfg)
        return total

    return fit(EncoderObjective(encoder), stereo, targets, loss, config.encoder_epochs, config.encoder_batch,
               config.encoder_lr, "encoder", config.seed)


@torch.no_grad()
def location_errors(encoder: StereoDepthEncoder, demos, camera, batch: int = 128) -> dict:
    """On `demos` (held out): each object's mean position error (cm) over the frames it is in
    view; the same over the frames it is within NEAR_RANGE_M of the camera; its per-episode bias
    there (cm: the length of each demonstration's mean error vector, averaged over the
    demonstrations; the part of the error that time does not average away, which the privileged
    diagnostic tolerates least: evaluate_policy.py --pose-bias); and how often the in-view head is
    right."""
    encoder.eval()
    models = camera[2][:encoder.cfg.locate_objects]  # the located objects' (the recording's first)
    names = [m if models.count(m) == 1 else f"{m}_{k}" for k, m in enumerate(models)]
    errors, near, bias = ({n: [] for n in names} for _ in range(3))
    correct, frames = 0, 0
    for d in demos:
        target = location_targets(d, encoder.cfg, camera).reshape(len(d), -1, 4)
        out = []
        for i in range(0, len(d), batch):
            features = encoder.features(torch.from_numpy(d.obs["rgb_left"][i:i + batch]),
                                        torch.from_numpy(d.obs["rgb_right"][i:i + batch]))
            out.append(encoder.locate(features).numpy())
        predicted = np.concatenate(out)
        for k, name in enumerate(names):
            seen = target[:, k, 3] > 0.5
            error = predicted[:, k, :3] - target[:, k, :3]
            errors[name] += list(100 * np.linalg.norm(error[seen], axis=1))
            close = seen & (np.linalg.norm(target[:, k, :3], axis=1) < NEAR_RANGE_M)
            near[name] += list(100 * np.linalg.norm(error[close], axis=1))
            if close.any():
                bias[name].append(100 * float(np.linalg.norm(error[close].mean(axis=0))))
        correct += int(np.sum((predicted[..., 3] > 0) == (target[..., 3] > 0.5)))
        frames += target[..., 3].size

    def mean(values: dict) -> dict:
        return {n: float(np.mean(e)) if e else None for n, e in values.items()}

    return {"position_error_cm": mean(errors), "near_position_error_cm": mean(near), "near_episode_bias_cm": mean(bias),
            "in_view_accuracy": correct / max(frames, 1)}


@torch.no_grad()
def reconstruction_rmse_m(encoder: StereoDepthEncoder, demos, batch: int = 128) -> float:
    """RMSE (metres) of the reconstructed depth over every frame of `demos`."""
    encoder.eval()
    total, count = 0.0, 0
    for d in demos:
        targets = depth_targets(d.obs["depth"], encoder.cfg)
        for i in range(0, len(d), batch):
            stereo = torch.from_numpy(np.stack([d.obs["rgb_left"][i:i + batch], d.obs["rgb_right"][i:i + batch]], axis=1))
            total += float(((encoder(stereo) - targets[i:i + batch]) ** 2).sum())
            count += targets[i:i + batch].numel()
    return encoder.cfg.depth_range * float(np.sqrt(total / max(count, 1)))
