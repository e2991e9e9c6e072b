"""The training recipe: one typed, frozen config that says everything `train_policy` does with
the demonstrations (data options, action types, encoder, inputs, model, schedule, seeds).

The defaults are the recipe the main job trains (the closed-loop levers that helped: ACT's
one-second action chunks as tcp poses aimed at the cup, the nut and the box, read from inputs
that hold no position in the room, and an encoder that also locates the cup and the nut,
trained with random shifts). `RECIPES` holds it beside the privileged diagnostic's recipe and the
thesis' sizes. A recipe is written whole into every bundle it trains (`training.yaml` beside
`policy.pt`, and inside it), so that a bundle says how it was made and `train_policy.py
--config BUNDLE/training.yaml` trains it again. YAML goes through Drake's `yaml_load_typed`:
an unknown key or a wrong type is an error.
"""

from dataclasses import MISSING, asdict, dataclass, field, fields, make_dataclass, replace
from pathlib import Path

from pydrake.common.yaml import yaml_dump_typed

from hmlfd.errors import HmlfdError
from hmlfd.learning.action_types import ActionTypeConfig
from hmlfd.learning.encoder import ENCODER_PRESETS, LOCATORS
from hmlfd.learning.object_memory import PROCESS_STD_M
from hmlfd.learning.recurrent import ANCHORS, JOINT_TARGETS, OBSERVATIONS
from hmlfd.learning.robot_state import STATE_SIZES

CONFIG_NAME = "training.yaml"
# the fields that take one of a few names, and those names
CHOICES = {"observation": tuple(OBSERVATIONS), "preset": tuple(ENCODER_PRESETS), "locator": LOCATORS,
           "joint_target": JOINT_TARGETS}


@dataclass(frozen=True)
class TrainingConfig:
    # what the LSTM sees: the wrist cameras (vision), or the objects' true poses (privileged: a
    # diagnostic of the learner's upper bound, replay mode 'privileged' only)
    observation: str = "vision"
    # the encoder's size: default (CPU, minutes) or thesis (Table 5.1 exactly, 42.8 M parameters)
    preset: str = "default"
    seed: int = 0  # the encoder's and the first LSTM's; ensemble members take seed + 1, ...
    max_demos: int | None = None  # the first N demonstrations of each file (None: all)
    # action types from the gripper signal (thesis §5.1.3)
    window: int = ActionTypeConfig.window
    grasp_offset: int = ActionTypeConfig.grasp_offset
    release_offset: int = ActionTypeConfig.release_offset
    # the encoder: an auxiliary head that locates the cup and the nut in the left camera's frame
    # (trained from the recorded true poses, which replay never gives it), how it locates, and
    # random-shift augmentation of its training images (pixels)
    locate_objects: bool = True
    locator: str = "linear"
    random_shift: int = 4
    encoder_epochs: int = 8
    encoder_batch: int = 32
    encoder_lr: float = 1e-3
    # the LSTM's inputs beside the observation, and (vision with located objects) a world-frame
    # memory that holds each one where it was last seen, with how far (m per tick) it may drift
    state_inputs: list[str] = field(default_factory=lambda: ["box_in_tcp", "tcp_height", "gripper"])
    object_memory: bool = False
    memory_process_std: float = PROCESS_STD_M
    # the action head: the arm's target as a joint offset, joint values, or the tcp pose
    # relative to the tcp now; `chunk` actions a step, executed with temporal ensembling
    # (weights exp(-ensemble_decay i)); tcp-frame actions aimed at these anchors
    joint_target: str = "tcp"
    chunk: int = 10
    anchors: list[str] = field(default_factory=lambda: ["cup", "nut", "box"])
    ensemble_decay: float = 0.1
    hidden: int = 128
    input_dropout: float = 0.1
    members: int = 1  # LSTMs from seeds seed .. seed + members - 1; the policy runs their mean
    sequence_epochs: int = 300
    sequence_batch: int = 4  # demonstrations per step
    sequence_lr: float = 3e-3
    # also train the segmentation-only and controller-only LSTMs (the thesis' comparison)
    comparison: bool = True

    def __post_init__(self):
        for name in ("state_inputs", "anchors"):  # YAML gives lists; a frozen config holds tuples
            object.__setattr__(self, name, tuple(getattr(self, name)))
        for name, allowed in CHOICES.items():
            if getattr(self, name) not in allowed:
                raise HmlfdError(f"training config: {name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        unknown = [k for k in self.state_inputs if k not in STATE_SIZES] + [a for a in self.anchors if a not in ANCHORS]
        if unknown:
            raise HmlfdError(f"training config: unknown state input or anchor {', '.join(unknown)} "
                             f"(state inputs: {', '.join(STATE_SIZES)}; anchors: {', '.join(ANCHORS)})")
        for name in ("encoder_epochs", "random_shift", "window", "grasp_offset", "release_offset"):
            if getattr(self, name) < 0:
                raise HmlfdError(f"training config: {name} must be >= 0, got {getattr(self, name)}")
        for name in ("encoder_batch", "sequence_epochs", "sequence_batch", "chunk", "hidden", "members"):
            if getattr(self, name) < 1:
                raise HmlfdError(f"training config: {name} must be >= 1, got {getattr(self, name)}")
        for name in ("encoder_lr", "sequence_lr", "memory_process_std"):
            if not getattr(self, name) > 0:
                raise HmlfdError(f"training config: {name} must be > 0, got {getattr(self, name)}")
        if self.max_demos is not None and self.max_demos < 1:
            raise HmlfdError(f"training config: max_demos must be >= 1 or null, got {self.max_demos}")
        if self.observation == "privileged" and (self.locate_objects or self.object_memory):
            raise HmlfdError("training config: the privileged diagnostic has no encoder to locate objects with "
                             "(set locate_objects and object_memory to false)")
        if self.object_memory and not self.locate_objects:
            raise HmlfdError("training config: an object memory carries located objects: set locate_objects too")

    @property
    def action_types(self) -> ActionTypeConfig:
        return ActionTypeConfig(self.window, ActionTypeConfig.threshold, self.grasp_offset, self.release_offset)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


RECIPES = {
    "vision": TrainingConfig(),
    # the same learner on the objects' true poses; its LSTM the mean of 3 from seeds 0-2: on true
    # poses that ensemble finished 40-50 % of held-out episodes where its members alone finished
    # 5-40 % (docs/experiments.md)
    "privileged": TrainingConfig(observation="privileged", locate_objects=False, random_shift=0, members=3,
                                 comparison=False),
    # the thesis' encoder (Table 5.1) and its longer schedule: wants a GPU
    "thesis": TrainingConfig(preset="thesis", encoder_epochs=30, encoder_lr=1e-4, sequence_epochs=600,
                             sequence_lr=1e-3),
}


def _mutable_schema():
    """TrainingConfig without `frozen`, for yaml_load_typed, which sets fields one by one."""
    def copy(f):
        default = {"default_factory": f.default_factory} if f.default is MISSING else {"default": f.default}
        return f.name, f.type, field(**default)

    return make_dataclass("TrainingConfigYaml", [copy(f) for f in fields(TrainingConfig)])


_YAML_SCHEMA = _mutable_schema()


def load_training_config(path: str | Path) -> TrainingConfig:
    """A recipe from YAML: a file, or a bundle folder (its training.yaml); one-line errors."""
    from hmlfd.world.scenario import load_typed_yaml

    path = Path(path)
    if path.is_dir():
        path = path / CONFIG_NAME
    loaded = load_typed_yaml(path, _YAML_SCHEMA, "training config")
    return TrainingConfig(**{f.name: getattr(loaded, f.name) for f in fields(TrainingConfig)})


def training_config_yaml(config: TrainingConfig) -> str:
    return yaml_dump_typed(_YAML_SCHEMA(**config.to_dict()))


def training_config_from_dict(d: dict) -> TrainingConfig:
    """The recipe a bundle holds; one that names an option this version does not have is refused."""
    names = {f.name for f in fields(TrainingConfig)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise HmlfdError(f"the bundle's training config has options this version of hmlfd does not ({', '.join(unknown)})")
    return TrainingConfig(**d)


def with_overrides(config: TrainingConfig, **overrides) -> TrainingConfig:
    """`config` with the overrides that are not None."""
    return replace(config, **{k: v for k, v in overrides.items() if v is not None})
