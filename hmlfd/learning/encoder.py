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

Two locators (`locator`):
- `linear`: a linear map from the 256 features to each object's position: a regression that,
  trained on a few dozen demonstrations, leaves a per-episode bias of about 1 cm.
- `keypoints`: a small dilated convolutional head on the tower's 32 x 32 maps gives each object
  a heat map in each image; its spatial softmax (the expected pixel, Levine et al. 2016) is
  where the object's located point appears in that image, trained against the true point's
  projection. The two images' keypoints are triangulated with the pair's geometry (`stereo`,
  from the scenario), so the position comes from where the object is seen, not from a
  regression over the room. The last 4 per object of the 256 features are the keypoints
  (normalized image coordinates x, y in the left, then the right image), so everything that
  reads the features (the LSTM, `located_features`) reads them too.
"""

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from hmlfd.errors import HmlfdError

FEATURES = 256
LOCATORS = ("linear", "keypoints")
KEYPOINT_SIZE = 4  # per object: x, y in the left image, x, y in the right (normalized image coordinates)
# where the keypoint head taps each preset's tower: (layers before it, channels); 32 x 32 maps
KEYPOINT_TAP = {"default": (4, 32), "thesis": (12, 128)}
KEYPOINT_CHANNELS = 16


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
    locator: str = "linear"        # how the auxiliary head locates: LOCATORS (see the module's notes)
    # keypoints: fx, fy, cx, cy (pixels) of both cameras, then the right camera's pose in the left
    # camera's frame (4 x 4, row-major): what triangulates the keypoints (stereo_geometry)
    stereo: tuple = ()

    def __post_init__(self):
        if self.locator not in LOCATORS:
            raise HmlfdError(f"locator must be one of {', '.join(LOCATORS)}, got {self.locator!r}")
        object.__setattr__(self, "stereo", tuple(float(v) for v in self.stereo))
        if self.locator == "keypoints" and self.locate_objects and len(self.stereo) != 20:
            raise HmlfdError("the keypoint locator needs the stereo pair's geometry: 4 intrinsics and the right "
                             f"camera's 4 x 4 pose in the left camera's frame (20 numbers), got {len(self.stereo)}")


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
        self.keypoints = cfg.locator == "keypoints" and cfg.locate_objects > 0
        # with keypoints, the last KEYPOINT_SIZE * objects features are the keypoints
        self._bottleneck_size = FEATURES - (KEYPOINT_SIZE * cfg.locate_objects if self.keypoints else 0)
        if cfg.preset == "thesis":
            self.tower = nn.Sequential(*_conv(3, 32), *_conv(32, 64), *_conv(64, 64), nn.MaxPool2d(2),
                                       *_conv(64, 128), *_conv(128, 128), nn.MaxPool2d(2), nn.MaxPool2d(2))
            tower_out = 128 * (cfg.image_size // 8) ** 2
            self.bottleneck = nn.Sequential(nn.Flatten(), nn.Linear(2 * tower_out, self._bottleneck_size), nn.ELU())
            out = cfg.output_channels * cfg.output_size ** 2
            self.decoder = nn.Sequential(nn.Linear(FEATURES, 2048), nn.ELU(), nn.Dropout(cfg.dropout),
                                         nn.Linear(2048, out), nn.Dropout(cfg.dropout),
                                         nn.Unflatten(1, (cfg.output_channels, cfg.output_size, cfg.output_size)))
        elif cfg.preset == "default":
            self.tower = nn.Sequential(*_conv(3, 16, 2), *_conv(16, 32, 2), *_conv(32, 32, 2), *_conv(32, 64, 2))
            tower_out = 64 * (cfg.image_size // 16) ** 2
            self.bottleneck = nn.Sequential(nn.Flatten(), nn.Dropout(cfg.dropout),
                                            nn.Linear(2 * tower_out, self._bottleneck_size), nn.ELU())
            side = cfg.output_size // 8
            self.decoder = nn.Sequential(
                nn.Linear(FEATURES, 32 * side * side), nn.ELU(), nn.Unflatten(1, (32, side, side)),
                nn.ConvTranspose2d(32, 32, 4, stride=2, padding=1), nn.ELU(),
                nn.ConvTranspose2d(32, 16, 4, stride=2, padding=1), nn.ELU(),
                nn.ConvTranspose2d(16, cfg.output_channels, 4, stride=2, padding=1))
        else:
            raise HmlfdError(f"unknown encoder preset {cfg.preset!r} (choose from {', '.join(ENCODER_PRESETS)})")
        # linear, per object: position in the left camera's frame (3, in units of LOCATION_SCALE) +
        # in-view logit; keypoints: the in-view logit only (the position is triangulated)
        self.locator = (nn.Linear(FEATURES, (1 if self.keypoints else 4) * cfg.locate_objects)
                        if cfg.locate_objects else None)
        self.keypoint_net = None
        if self.keypoints:
            # dilations 1, 2, 4, 8 on the 32 x 32 maps: a receptive field of the whole image at the
            # resolution of 4 pixels, so a heat map's peak can sit on the middle of a near cup
            tap, channels, c = *KEYPOINT_TAP[cfg.preset], KEYPOINT_CHANNELS
            self._tap = tap
            self.keypoint_net = nn.Sequential(
                nn.Conv2d(channels, c, 3, padding=1), nn.ELU(),
                *[layer for d in (2, 4, 8) for layer in (nn.Conv2d(c, c, 3, padding=d, dilation=d), nn.ELU())],
                nn.Conv2d(c, cfg.locate_objects, 1))

    def _images(self, rgb: torch.Tensor) -> torch.Tensor:
        size = self.cfg.image_size
        if rgb.ndim != 4 or tuple(rgb.shape[1:]) != (size, size, 3):
            raise HmlfdError(f"the encoder expects RGB images (B, {size}, {size}, 3), got {tuple(rgb.shape)}")
        return rgb.permute(0, 3, 1, 2).float() / 255.0 - 0.5

    def features(self, rgb_left: torch.Tensor, rgb_right: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 x 2 -> (B, 256) visual features."""
        if not self.keypoints:
            towers = [self.tower(self._images(rgb)).flatten(1) for rgb in (rgb_left, rgb_right)]
            return self.bottleneck(torch.cat(towers, dim=1))
        maps = [self.tower[:self._tap](self._images(rgb)) for rgb in (rgb_left, rgb_right)]
        towers = [self.tower[self._tap:](m).flatten(1) for m in maps]
        keypoints = torch.stack([self._expected_points(self.keypoint_net(m)) for m in maps], dim=2)  # (B, n, 2, 2)
        return torch.cat([self.bottleneck(torch.cat(towers, dim=1)), keypoints.flatten(1)], dim=1)

    def _expected_points(self, heat: torch.Tensor) -> torch.Tensor:
        """(B, n, h, w) heat maps -> (B, n, 2): each map's spatial-softmax mean, in normalized
        image coordinates ((u - cx) / fx, (v - cy) / fy) of the camera."""
        B, n, h, w = heat.shape
        weights = torch.softmax(heat.flatten(2), dim=-1).reshape(B, n, h, w)
        size = self.cfg.image_size
        fx, fy, cx, cy = self.cfg.stereo[:4]
        # a map cell's centre in image pixels (cell i covers pixels size / h * [i, i + 1))
        u = (torch.arange(w, dtype=heat.dtype) + 0.5) * (size / w) - 0.5
        v = (torch.arange(h, dtype=heat.dtype) + 0.5) * (size / h) - 0.5
        mean_u = (weights.sum(dim=2) * u).sum(-1)
        mean_v = (weights.sum(dim=3) * v).sum(-1)
        return torch.stack([(mean_u - cx) / fx, (mean_v - cy) / fy], dim=-1)

    def keypoints_of(self, features: torch.Tensor) -> torch.Tensor:
        """(B, 256) features -> (B, objects, 4): x, y in the left image and x, y in the right."""
        n = self.cfg.locate_objects
        return features[:, FEATURES - KEYPOINT_SIZE * n:].reshape(len(features), n, KEYPOINT_SIZE)

    def forward(self, stereo: torch.Tensor) -> torch.Tensor:
        """(B, 2, H, W, 3) uint8 stereo pairs -> (B, C, 64, 64) depth in [0, 1] units of depth_range."""
        return self.decoder(self.features(stereo[:, 0], stereo[:, 1]))

    def locate(self, features: torch.Tensor) -> torch.Tensor:
        """(B, 256) features -> (B, objects, 4): position in the left camera's frame (m) and the in-view logit."""
        if self.keypoints:
            points = triangulate(self.keypoints_of(features), self.cfg.stereo)
            return torch.cat([points, self.locator(features)[..., None]], dim=-1)
        out = self.locator(features).reshape(len(features), -1, 4)
        return torch.cat([out[..., :3] * LOCATION_SCALE, out[..., 3:]], dim=-1)


def stereo_pose(stereo: tuple) -> tuple[torch.Tensor, torch.Tensor]:
    """(R, t): the right camera's orientation and origin in the left camera's frame."""
    X = torch.tensor(stereo[4:], dtype=torch.float32).reshape(4, 4)
    return X[:3, :3], X[:3, 3]


def triangulate(keypoints: torch.Tensor, stereo: tuple) -> torch.Tensor:
    """(..., 4) normalized image coordinates in the left and right images -> (..., 3) the point in
    the left camera's frame nearest, in least squares, to both rays. Each image coordinate x of a
    camera with rows r (its frame's axes in the left frame) and origin o gives one linear
    equation (r_x - x r_z) . (p - o) = 0; a tiny pull towards 0.5 m ahead keeps parallel rays
    (an object far away) finite."""
    R, o = stereo_pose(stereo)
    shape = keypoints.shape[:-1]
    k = keypoints.reshape(-1, 4)
    eye = torch.eye(3, dtype=k.dtype)
    rows = []
    for origin, axes, x, y in ((torch.zeros(3), eye, k[:, 0], k[:, 1]), (o, R.T, k[:, 2], k[:, 3])):
        for axis, coordinate in ((axes[0], x), (axes[1], y)):
            a = axis[None] - coordinate[:, None] * axes[2][None]  # (N, 3)
            rows.append((a, (a * origin[None]).sum(-1)))
    A = torch.stack([a for a, _ in rows], dim=1)  # (N, 4, 3)
    b = torch.stack([c for _, c in rows], dim=1)  # (N, 4)
    damping = 1e-6
    prior = torch.tensor([0.0, 0.0, 0.5], dtype=k.dtype)
    lhs = A.transpose(1, 2) @ A + damping * eye
    rhs = (A.transpose(1, 2) @ b[..., None])[..., 0] + damping * prior
    return torch.linalg.solve(lhs, rhs).reshape(*shape, 3)


def project(points: torch.Tensor, stereo: tuple) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., 3) points in the left camera's frame -> ((..., 4) their normalized image coordinates
    in the left and right images, (..., 2) the depth of each in the left and right camera)."""
    R, o = stereo_pose(stereo)
    right = (points - o) @ R  # R^T (p - o), row vectors
    depth = torch.stack([points[..., 2], right[..., 2]], dim=-1)
    z = depth.clamp(min=1e-3)
    coords = torch.stack([points[..., 0] / z[..., 0], points[..., 1] / z[..., 0],
                          right[..., 0] / z[..., 1], right[..., 1] / z[..., 1]], dim=-1)
    return coords, depth


LOCATION_SCALE = 0.5  # m: the locator's outputs are positions in these units


def located_features(encoder: StereoDepthEncoder, features: np.ndarray, X_TcpCamera: np.ndarray) -> np.ndarray:
    """(T, 256) features -> (T, 4 n): the n located objects' positions in the tcp's frame (m, xyz
    each, object after object), then their in-view logits: what a vision policy aims with."""
    with torch.no_grad():
        out = encoder.locate(torch.from_numpy(np.asarray(features, dtype=np.float32))).numpy().astype(np.float64)
    X = np.asarray(X_TcpCamera, dtype=np.float64).reshape(4, 4)
    in_tcp = out[..., :3] @ X[:3, :3].T + X[:3, 3]  # (T, n, 3)
    return np.concatenate([in_tcp.reshape(len(out), -1), out[..., 3]], axis=1)


def random_shift(stereo: torch.Tensor, pixels: int, generator: torch.Generator | None = None,
                 with_shifts: bool = False):
    """(B, 2, H, W, 3) uint8 stereo pairs, each image shifted by its own random offset of up to
    `pixels` in x and y (edge pixels repeated), as robomimic's and DrQ's augmentation. With
    `with_shifts`, also (B, 2, 2): how far each image's content moved (pixels, right and down),
    which a keypoint target moves by too."""
    B, P, H, W, C = stereo.shape
    if pixels <= 0:
        return (stereo, torch.zeros(B, P, 2)) if with_shifts else stereo
    images = stereo.reshape(B * P, H, W, C).permute(0, 3, 1, 2).float()
    padded = nn.functional.pad(images, (pixels,) * 4, mode="replicate")
    offsets = torch.randint(0, 2 * pixels + 1, (B * P, 2), generator=generator)
    shifted = torch.stack([padded[i, :, y:y + H, x:x + W] for i, (y, x) in enumerate(offsets.tolist())])
    shifted = shifted.to(torch.uint8).permute(0, 2, 3, 1).reshape(B, P, H, W, C)
    if not with_shifts:
        return shifted
    # output pixel (i, j) shows input pixel (i + y - pixels, j + x - pixels): content moves by pixels - offset
    return shifted, (pixels - offsets.flip(-1)).reshape(B, P, 2).float()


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
