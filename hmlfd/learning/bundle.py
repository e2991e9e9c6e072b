"""The policy bundle: everything replay needs to run the learned controller, in one folder.

`<dir>/policy.pt` holds plain tensors and primitives only (loaded with weights_only=True):
format, the full PolicyConfig, the encoder and combined-LSTM weights, the normalization
statistics, the training recipe (recipe.py) and training metadata. `<dir>/training.yaml` (the
recipe again, to read or to train from), `<dir>/metrics.json` and `<dir>/figures/` sit beside it.
"""

from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from hmlfd.errors import HmlfdError
from hmlfd.files import atomic_output, write_text_atomically
from hmlfd.learning.action_types import ActionTypeConfig
from hmlfd.learning.encoder import ENCODER_PRESETS, EncoderConfig, StereoDepthEncoder
from hmlfd.learning.recipe import CONFIG_NAME, TrainingConfig, training_config_from_dict, training_config_yaml
from hmlfd.learning.recurrent import PolicyEnsemble, PolicyNormalization, RecurrentConfig, RecurrentPolicy, make_controller

# 3: observation (vision or privileged) and action chunks; 4: tcp actions, anchors, located
# objects, and privileged features with no position in the room; 5: objects read at their grasp
# file's located_at (the nut's middle), the nut's up axis unsigned. 2 to 4 still load, but for a
# privileged bundle, whose 18 features meant something else before 5 (a vision bundle's located
# objects are its own head's, whatever point it learned).
FORMAT_VERSION = 5
READABLE_FORMATS = (2, 3, 4, FORMAT_VERSION)
BUNDLE_NAME = "policy.pt"


@dataclass(frozen=True)
class CameraSpec:
    """A camera whose images a vision policy was trained on: the input port it feeds, its image
    size, vertical field of view and clipping range, and its body's pose in the gripper's tcp
    frame (4 x 4, row-major). A diagram of your own places its cameras from these
    (replay/controller.py, LearnedController.add_cameras)."""

    port: str
    width: int
    height: int
    fov_y_deg: float
    clipping_near: float
    clipping_far: float
    X_TcpCamera: tuple

    def __post_init__(self):
        object.__setattr__(self, "X_TcpCamera", tuple(float(v) for v in self.X_TcpCamera))
        if len(self.X_TcpCamera) != 16:
            raise HmlfdError(f"camera {self.port!r}: its pose in the tcp frame is 16 numbers, got {len(self.X_TcpCamera)}")


def training_cameras(scenario, ports=("rgb_left", "rgb_right")) -> tuple:
    """The CameraSpecs of the scenario's cameras that export `ports` (the stereo pair)."""
    import numpy as np

    from hmlfd.world.geometry import camera_in_tcp, rgb_camera_config

    specs = []
    for port in ports:
        X_TcpCamera, _ = camera_in_tcp(scenario, port)
        config = rgb_camera_config(scenario, port)
        core = config.MakeCameras()[0].core()
        intrinsics, clipping = core.intrinsics(), core.clipping()
        fov_y = float(np.degrees(2.0 * np.arctan(0.5 * intrinsics.height() / intrinsics.focal_y())))
        specs.append(CameraSpec(port, intrinsics.width(), intrinsics.height(), fov_y, clipping.near(), clipping.far(),
                                tuple(X_TcpCamera.GetAsMatrix4().ravel())))
    return tuple(specs)


@dataclass(frozen=True)
class PolicyConfig:
    preset: str = "default"
    encoder: EncoderConfig = ENCODER_PRESETS["default"]
    recurrent: RecurrentConfig = RecurrentConfig()
    action_types: ActionTypeConfig = ActionTypeConfig()
    rate_hz: float = 10.0
    filter_window: int = 10  # moving average over predicted joints at replay (thesis §5.3)
    ensemble_decay: float = 0.1  # temporal ensembling of action chunks: weight exp(-m i), i = 0 the oldest
    # a tcp-frame policy's arm, as Ur10Kinematics.to_vector gives it (32 numbers): replay turns
    # its actions into joints with it; () for joint-space policies
    kinematics: tuple = ()
    # a vision policy's cameras, as it was trained on them (CameraSpec each); () for the
    # privileged diagnostic and for bundles trained before they were kept
    cameras: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "kinematics", tuple(float(v) for v in self.kinematics))
        object.__setattr__(self, "cameras", tuple(c if isinstance(c, CameraSpec) else CameraSpec(**c)
                                                  for c in self.cameras))
        if (self.recurrent.joint_target == "tcp") != (len(self.kinematics) == 32):
            raise HmlfdError("a policy has the arm's kinematics (32 numbers) exactly when its actions are tcp poses, "
                             f"got {len(self.kinematics)} numbers for joint target {self.recurrent.joint_target!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "PolicyConfig":
        try:
            recurrent = _without_retired_options(d["recurrent"])
            return PolicyConfig(
                preset=d["preset"], encoder=EncoderConfig(**d["encoder"]), recurrent=RecurrentConfig(**recurrent),
                action_types=ActionTypeConfig(**d["action_types"]), rate_hz=float(d["rate_hz"]),
                filter_window=int(d["filter_window"]), ensemble_decay=float(d.get("ensemble_decay", 0.1)),
                kinematics=tuple(d.get("kinematics", ())), cameras=tuple(d.get("cameras", ())))
        except (KeyError, TypeError) as e:
            raise HmlfdError(f"policy config does not match this version of hmlfd ({e})") from None


# options of bundles trained before they were taken out (docs/experiments.md), at the value that
# left them off; a bundle that used one is refused
RETIRED_OPTIONS = {"horizon": 0, "horizon_replay": None, "aim_form": "blend", "action_labels": "plan",
                   "visual_features": True, "input_noise": 0.0}


def _without_retired_options(recurrent: dict) -> dict:
    used = [k for k, off in RETIRED_OPTIONS.items() if k in recurrent and off is not None and recurrent[k] != off]
    if used:
        raise HmlfdError(f"the bundle was trained with {', '.join(f'{k}={recurrent[k]!r}' for k in used)}, an option "
                         "this version of hmlfd no longer has (docs/experiments.md): train it again")
    return {k: v for k, v in recurrent.items() if k not in RETIRED_OPTIONS}


@dataclass
class PolicyBundle:
    config: PolicyConfig
    encoder: StereoDepthEncoder | None  # None for the privileged diagnostic
    controller: RecurrentPolicy | PolicyEnsemble
    normalization: PolicyNormalization
    meta: dict = field(default_factory=dict)
    # the segmentation-only and controller-only LSTMs trained beside it, kept for comparisons
    comparison: dict = field(default_factory=dict)
    # the recipe it was trained with (None: a bundle from before recipes were kept)
    training: TrainingConfig | None = None


def save_bundle(directory: Path, bundle: PolicyBundle) -> Path:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / BUNDLE_NAME
    with atomic_output(path) as tmp:
        torch.save({"format": FORMAT_VERSION, "config": bundle.config.to_dict(),
                    "encoder": bundle.encoder.state_dict() if bundle.encoder is not None else {}, "controller": bundle.controller.state_dict(),
                    "normalization": bundle.normalization.to_dict(), "meta": bundle.meta,
                    "training": bundle.training.to_dict() if bundle.training else None,
                    "comparison": {name: {"config": asdict(model.cfg), "state": model.state_dict()}
                                   for name, model in bundle.comparison.items()}}, tmp)
    if bundle.training is not None:
        write_text_atomically(directory / CONFIG_NAME, training_config_yaml(bundle.training))
    return path


def _bundle_path(directory: Path) -> Path:
    directory = Path(directory)
    path = directory / BUNDLE_NAME if directory.is_dir() else directory
    if not path.is_file():
        raise HmlfdError(f"no policy bundle at {path} (train one with scripts/train_policy.py --out {directory})")
    return path


def _read_blob(path: Path) -> dict:
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise HmlfdError(f"{path} is not a readable policy bundle ({' '.join(str(e).split())[:200]})") from None
    if not isinstance(blob, dict) or blob.get("format") not in READABLE_FORMATS or "config" not in blob:
        raise HmlfdError(f"{path} is not a policy bundle of format {' or '.join(map(str, READABLE_FORMATS))}")
    return blob


def load_encoder(directory: Path, preset: str | None = None) -> tuple[EncoderConfig, StereoDepthEncoder]:
    """The encoder of a bundle (for --encoder: continue training it); refuses another preset."""
    path = _bundle_path(directory)
    blob = _read_blob(path)
    config = PolicyConfig.from_dict(blob["config"])
    if config.recurrent.observation != "vision":
        raise HmlfdError(f"{path} is a {config.recurrent.observation} policy: it holds no encoder")
    cfg = config.encoder
    if preset is not None and cfg.preset != preset:
        raise HmlfdError(f"{path} holds a {cfg.preset!r} encoder, but the {preset!r} preset was asked for")
    encoder = StereoDepthEncoder(cfg)
    _load_weights(encoder, blob["encoder"], path, "encoder")
    return cfg, encoder


def load_bundle(directory: Path, expected: PolicyConfig | None = None) -> PolicyBundle:
    """The bundle in `directory`, in eval mode; every problem (missing, unreadable, other format,
    config unlike `expected`, weights unlike the config) is a one-line HmlfdError."""
    path = _bundle_path(directory)
    blob = _read_blob(path)
    config = PolicyConfig.from_dict(blob["config"])
    if config.recurrent.observation == "privileged" and blob["format"] < 5:
        raise HmlfdError(f"{path} is a privileged bundle of format {blob['format']}, whose features this version "
                         "reads differently: train it again with scripts/train_policy.py --observation privileged")
    if expected is not None and config != expected:
        diff = [k for k, v in expected.to_dict().items() if config.to_dict()[k] != v]
        raise HmlfdError(f"{path} was trained with another config (differs in {', '.join(diff)})")
    controller = make_controller(config.recurrent)
    encoder = None  # the privileged diagnostic reads object poses, not images
    if config.recurrent.observation == "vision":
        encoder = StereoDepthEncoder(config.encoder)
        _load_weights(encoder, blob["encoder"], path, "encoder")
        encoder.eval()
    _load_weights(controller, blob["controller"], path, "controller")
    try:
        normalization = PolicyNormalization.from_dict(blob["normalization"])
    except (KeyError, TypeError, AttributeError) as e:
        raise HmlfdError(f"{path}: normalization statistics are missing or broken ({e})") from None
    if normalization.input_mean.shape != (config.recurrent.input_dim,):
        raise HmlfdError(f"{path}: normalization has {normalization.input_mean.shape} inputs, "
                         f"the controller {config.recurrent.input_dim}")
    controller.eval()
    training = blob.get("training")
    return PolicyBundle(config, encoder, controller, normalization, blob.get("meta", {}),
                        training=training_config_from_dict(training) if training else None)


def load_comparison_models(directory: Path) -> dict:
    """The LSTMs trained beside the bundle's combined one ({'segmentation': ..., 'controller': ...})."""
    path = _bundle_path(directory)
    blob = _read_blob(path)
    models = {}
    for name, entry in blob.get("comparison", {}).items():
        try:
            model = RecurrentPolicy(RecurrentConfig(**_without_retired_options(entry["config"])))
        except (KeyError, TypeError, HmlfdError) as e:
            raise HmlfdError(f"{path}: comparison model {name!r} has a config this hmlfd cannot read ({e})") from None
        _load_weights(model, entry["state"], path, f"{name} LSTM")
        models[name] = model.eval()
    if not models:
        raise HmlfdError(f"{path} holds no comparison models (retrain it with scripts/train_policy.py)")
    return models


def _load_weights(module: torch.nn.Module, state: dict, path: Path, what: str) -> None:
    try:
        module.load_state_dict(state)
    except (RuntimeError, KeyError, TypeError) as e:
        raise HmlfdError(f"{path}: {what} weights do not match its config ({' '.join(str(e).split())[:200]})") from None
