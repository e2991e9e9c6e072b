"""The stereo-to-depth encoder (thesis §5.1.2, Table 5.1): the visual features of the policy.

One convolutional tower, shared by the left and right wrist RGB images, a fully connected
bottleneck of 256 (the features the recurrent models read), and a decoder to the wrist depth
image, trained with the RMSE of the reconstruction.

Presets:
- `thesis`: Table 5.1 exactly. Tower conv 3x3 32, 64, 64, max-pool, conv 128, 128, max-pool,
  max-pool (128x16x16 per image); fc 256; fc 2048 + dropout; fc 12288 + dropout, read as the
  thesis' 3x64x64 depth output. Our depth camera has one channel, so the target is the depth
  image average-pooled to 64x64 and repeated over the three channels. 42.8 M parameters.
- `default`: four stride-2 convolutions (16, 32, 32, 64 channels) per image, the same 256-wide
  bottleneck, and a small transposed-convolution decoder to one 64x64 depth channel; it trains
  in minutes on a CPU.

Inputs are uint8 RGB images (B, 128, 128, 3) as recorded; depth targets are metres, clipped to
`depth_range` (the wrist camera's far plane) and scaled to [0, 1].

Features that locate things (`locate_objects`): an auxiliary head on the same 256 features
regresses, for the cup and the nut, the position in the left wrist camera's frame (m) and
whether it is in that camera's view, trained beside the depth reconstruction from the objects'
true poses (recorded for training only; replay never gives them to the policy). Training shifts
each image pair at random by up to `random_shift` pixels (robomimic's and DrQ's augmentation).
"""

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from hmlfd.errors import HmlfdError

FEATURES = 256


@dataclass(frozen=True)
class EncoderConfig:
    preset: str
    image_size: int = 128
    output_size: int = 64
    output_channels: int = 1
    depth_range: float = 2.0       # metres; the wrist depth camera's far plane
    dropout: float = 0.0
    locate_objects: int = 0        # objects the auxiliary head locates (0: none; 2: cup and nut)
    random_shift: int = 0          # pixels of random-shift augmentation in training (0: none)


ENCODER_PRESETS = {
    "default": EncoderConfig("default", dropout=0.1),
    "thesis": EncoderConfig("thesis", output_channels=3, dropout=0.5),
}


def _conv(cin, cout, stride=1):
    return [nn.Conv2d(cin, cout, 3, stride=stride, padding=1), nn.ELU()]


class StereoDepthEncoder(nn.Module):
    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        self.cfg = cfg
        if cfg.preset == "thesis":
            self.tower = nn.Sequential(*_conv(3, 32), *_conv(32, 64), *_conv(64, 64), nn.MaxPool2d(2),
                                       *_conv(64, 128), *_conv(128, 128), nn.MaxPool2d(2), nn.MaxPool2d(2))
            tower_out = 128 * (cfg.image_size // 8) ** 2
            self.bottleneck = nn.Sequential(nn.Flatten(), nn.Linear(2 * tower_out, FEATURES), nn.ELU())
            out = cfg.output_channels * cfg.output_size ** 2
            self.decoder = nn.Sequential(nn.Linear(FEATURES, 2048), nn.ELU(), nn.Dropout(cfg.dropout),
                                         nn.Linear(2048, out), nn.Dropout(cfg.dropout),
                                         nn.Unflatten(1, (cfg.output_channels, cfg.output_size, cfg.output_size)))
        elif cfg.preset == "default":
            self.tower = nn.Sequential(*_conv(3, 16, 2), *_conv(16, 32, 2), *_conv(32, 32, 2), *_conv(32, 64, 2))
            tower_out = 64 * (cfg.image_size // 16) ** 2
            self.bottleneck = nn.Sequential(nn.Flatten(), nn.Dropout(cfg.dropout),
                                            nn.Linear(2 * tower_out, FEATURES), nn.ELU())
            side = cfg.output_size // 8
            self.decoder = nn.Sequential(
                nn.Linear(FEATURES, 32 * side * side), nn.ELU(), nn.Unflatten(1, (32, side, side)),
                nn.ConvTranspose2d(32, 32, 4, stride=2, padding=1), nn.ELU(),
                nn.ConvTranspose2d(32, 16, 4, stride=2, padding=1), nn.ELU(),
                nn.ConvTranspose2d(16, cfg.output_channels, 4, stride=2, padding=1))
        else:
            raise HmlfdError(f"unknown encoder preset {cfg.preset!r} (choose from {', '.join(ENCODER_PRESETS)})")
        # per object: position in the left camera's frame (3, in units of LOCATION_SCALE) + in-view logit
        self.locator = nn.Linear(FEATURES, 4 * cfg.locate_objects) if cfg.locate_objects else None

    def _images(self, rgb: torch.Tensor) -> torch.Tensor:
        size = self.cfg.image_size
        if rgb.ndim != 4 or tuple(rgb.shape[1:]) != (size, size, 3):
            raise HmlfdError(f"the encoder expects RGB images (B, {size}, {size}, 3), got {tuple(rgb.shape)}")
        return rgb.permute(0, 3, 1, 2).float() / 255.0 - 0.5

    def features(self, rgb_left: torch.Tensor, rgb_right: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 x 2 -> (B, 256) visual features."""
        towers = [self.tower(self._images(rgb)).flatten(1) for rgb in (rgb_left, rgb_right)]
        return self.bottleneck(torch.cat(towers, dim=1))

    def forward(self, stereo: torch.Tensor) -> torch.Tensor:
        """(B, 2, H, W, 3) uint8 stereo pairs -> (B, C, 64, 64) depth in [0, 1] units of depth_range."""
        return self.decoder(self.features(stereo[:, 0], stereo[:, 1]))

    def locate(self, features: torch.Tensor) -> torch.Tensor:
        """(B, 256) features -> (B, objects, 4): position in the left camera's frame (m) and the in-view logit."""
        out = self.locator(features).reshape(len(features), -1, 4)
        return torch.cat([out[..., :3] * LOCATION_SCALE, out[..., 3:]], dim=-1)


LOCATION_SCALE = 0.5  # m: the locator's outputs are positions in these units


def located_features(encoder: StereoDepthEncoder, features: np.ndarray, X_TcpCamera: np.ndarray) -> np.ndarray:
    """(T, 256) features -> (T, 4 n): the n located objects' positions in the tcp's frame (m, xyz
    each, object after object), then their in-view logits: what a vision policy aims with."""
    with torch.no_grad():
        out = encoder.locate(torch.from_numpy(np.asarray(features, dtype=np.float32))).numpy().astype(np.float64)
    X = np.asarray(X_TcpCamera, dtype=np.float64).reshape(4, 4)
    in_tcp = out[..., :3] @ X[:3, :3].T + X[:3, 3]  # (T, n, 3)
    return np.concatenate([in_tcp.reshape(len(out), -1), out[..., 3]], axis=1)


def random_shift(stereo: torch.Tensor, pixels: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """(B, 2, H, W, 3) uint8 stereo pairs, each image shifted by its own random offset of up to
    `pixels` in x and y (edge pixels repeated), as robomimic's and DrQ's augmentation."""
    if pixels <= 0:
        return stereo
    B, P, H, W, C = stereo.shape
    images = stereo.reshape(B * P, H, W, C).permute(0, 3, 1, 2).float()
    padded = nn.functional.pad(images, (pixels,) * 4, mode="replicate")
    offsets = torch.randint(0, 2 * pixels + 1, (B * P, 2), generator=generator).tolist()
    shifted = torch.stack([padded[i, :, y:y + H, x:x + W] for i, (y, x) in enumerate(offsets)])
    return shifted.to(torch.uint8).permute(0, 2, 3, 1).reshape(B, P, H, W, C)


def depth_targets(depth: np.ndarray, cfg: EncoderConfig) -> torch.Tensor:
    """(B, 128, 128, 1) metres -> (B, C, 64, 64) reconstruction targets in [0, 1]."""
    depth = np.asarray(depth, dtype=np.float32)
    size = cfg.image_size
    if depth.ndim != 4 or depth.shape[1:] != (size, size, 1):
        raise HmlfdError(f"depth images must be (B, {size}, {size}, 1), got {depth.shape}")
    scaled = np.clip(depth, 0.0, cfg.depth_range) / cfg.depth_range
    pooled = nn.functional.adaptive_avg_pool2d(torch.from_numpy(scaled).permute(0, 3, 1, 2), cfg.output_size)
    return pooled.repeat(1, cfg.output_channels, 1, 1)


def rmse_loss(reconstruction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 5.1: the root of the mean squared reconstruction error."""
    return torch.sqrt(nn.functional.mse_loss(reconstruction, target) + 1e-12)


@torch.no_grad()
def encode_frames(encoder: StereoDepthEncoder, rgb_left: np.ndarray, rgb_right: np.ndarray, batch: int = 256) -> np.ndarray:
    """Features (T, 256) float32 of a demonstration's stereo frames, in eval mode."""
    encoder.eval()
    out = [encoder.features(torch.from_numpy(rgb_left[i:i + batch]), torch.from_numpy(rgb_right[i:i + batch]))
           for i in range(0, len(rgb_left), batch)]
    return torch.cat(out).numpy() if out else np.zeros((0, FEATURES), np.float32)
