"""params.yaml sections as typed, frozen dataclasses that reject unknown keys.

Stages load only the sections they list in dvc.yaml and pass leaf functions plain values.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A params section is missing a key, has an unknown one, or a value of the wrong type."""


@dataclass(frozen=True)
class SynthConfig:
    seed: int = 0
    cases: int = 40
    events_per_case: int = 6
    width: int = 426
    height: int = 240
    fps: int = 25
    pre_action_s: float = 3.0
    lead_in_s: float = 2.0
    post_action_s: float = 0.4
    pair_floor: float = 0.15
    occlusion_rate: float = 0.35
    smokeout_rate: float = 0.8
    splits: dict = field(default_factory=lambda: {"train": 0.6, "val": 0.1, "test": 0.3})


@dataclass(frozen=True)
class SplitConfig:
    seed: int = 0
    fractions: dict = field(default_factory=lambda: {"train": 0.6, "val": 0.2, "test": 0.2})


@dataclass(frozen=True)
class ClipConfig:
    frames: int = 8
    stride: int = 6
    size: tuple = (112, 112)


@dataclass(frozen=True)
class TargetConfig:
    sigma_scale: float = 0.5
    sigma_min_px: float = 16.0
    size: tuple = (56, 56)


@dataclass(frozen=True)
class SamplingConfig:
    train_frames: int = 2
    val_frames: int = 4
    eval_frames: int = 8
    eval_bias: float = 2.0
    min_pre_action: int = 8
    on_short: str = "error"
    seed: int = 0


@dataclass(frozen=True)
class AugmentConfig:
    enabled: bool = True
    views: int = 1
    seed: int = 0
    hflip: float = 0.5
    scale: tuple = (0.9, 1.15)
    rotate_deg: float = 10.0
    translate: float = 0.06
    brightness: float = 0.15
    contrast: float = 0.15


@dataclass(frozen=True)
class DecodeConfig:
    on_bad_video: str = "error"
    missing_frames: str = "error"


@dataclass(frozen=True)
class TextEncoderConfig:
    name: str = "minilm"
    siglip2_model: str = "google/siglip2-so400m-patch14-384"
    surgery: str = "laparoscopic cholecystectomy"
    template: str = "{surgery}: the {tool} will {action} tissue. predict where the {tool} will {action} on the tissue."
    batch_size: int = 16


@dataclass(frozen=True)
class VisionEncoderConfig:
    name: str = "swin3d_t"
    context: str = "clip"
    weights: object = "none"   # one value for every encoder, or {encoder: value}

    def weights_for(self, encoder: str) -> str:
        if isinstance(self.weights, dict):
            return str(self.weights.get(encoder, "none"))
        return str(self.weights)
    seed: int = 0
    stages: dict = field(default_factory=lambda: {"swin3d_t": [2, 3], "r3d_18": [3, 4], "pixels": [0, 1]})
    batch_size: int = 8
    amp: str = "bf16"


@dataclass(frozen=True)
class PromptConfig:
    drop: tuple = ()


@dataclass(frozen=True)
class ModelConfig:
    dim: int = 96
    depth: int = 2
    heads: int = 4
    mlp_ratio: float = 2.0
    text_hidden: int = 256
    patch: int = 8
    tokens: str = "coarse"


@dataclass(frozen=True)
class LossConfig:
    bce: float = 1.0
    soft_iou: float = 1.0


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 24
    batch_size: int = 64
    lr: float = 3e-3
    weight_decay: float = 0.05
    warmup_epochs: int = 1
    use_views: bool = True
    select_metric: str = "last"
    seed: int = 0


@dataclass(frozen=True)
class EvalConfig:
    """Scoring settings; `relative` is what metrics.score_frame takes."""

    threshold: float = 0.5
    threshold_mode: str = "relative"
    batch_size: int = 64
    split: str = "test"

    @property
    def relative(self) -> bool:
        return self.threshold_mode == "relative"


SECTIONS: dict[str, type] = {
    "synth": SynthConfig,
    "split": SplitConfig,
    "clip": ClipConfig,
    "targets": TargetConfig,
    "sampling": SamplingConfig,
    "augment": AugmentConfig,
    "decode": DecodeConfig,
    "text_encoder": TextEncoderConfig,
    "vision_encoder": VisionEncoderConfig,
    "prompt": PromptConfig,
    "model": ModelConfig,
    "loss": LossConfig,
    "train": TrainConfig,
    "eval": EvalConfig,
}

CHOICES = {
    ("text_encoder", "name"): ("siglip2", "minilm", "none"),
    ("vision_encoder", "name"): ("swin3d_t", "r3d_18", "pixels"),
    ("vision_encoder", "context"): ("clip", "frame"),
    ("vision_encoder", "amp"): ("bf16", "none"),
    ("sampling", "on_short"): ("error", "skip"),
    ("model", "tokens"): ("fine", "coarse"),
    ("eval", "split"): ("test", "val", "train"),
    ("train", "select_metric"): ("last", "loss", "dice", "pck@0.05", "pck@0.1"),
    ("eval", "threshold_mode"): ("relative", "absolute"),
    ("decode", "on_bad_video"): ("error", "skip"),
    ("decode", "missing_frames"): ("error", "hold"),
}


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint) or hint
    if hint is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if hint is tuple or origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(value)
    if hint in (int, str, bool, dict) and not isinstance(value, hint) or (hint is int and isinstance(value, bool)):
        raise ConfigError(f"{where}: expected {hint.__name__}, got {value!r}")
    return value


def build(cls: type, raw: dict | None, section: str):
    """Build dataclass `cls` from a params section, rejecting unknown keys and bad types."""
    raw = {} if raw is None else raw
    if not isinstance(raw, dict):
        raise ConfigError(f"params section {section!r} must be a mapping, got {raw!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        raise ConfigError(f"params section {section!r}: unknown keys {unknown}; known: {sorted(fields)}")
    hints = typing.get_type_hints(cls)
    values = {k: _coerce(v, hints[k], f"{section}.{k}") for k, v in raw.items()}
    for (sec, key), allowed in CHOICES.items():
        if sec == section and key in values and values[key] not in allowed:
            raise ConfigError(f"{section}.{key} = {values[key]!r}; choose one of {list(allowed)}")
    return cls(**values)


def load_params(path: str | Path = "params.yaml") -> dict:
    with open(path) as f:
        return yaml.safe_load(f) or {}


def section(params: dict, name: str):
    """The typed, frozen config of section `name` of a loaded params dict."""
    return build(SECTIONS[name], params.get(name), name)


def apply_overrides(params: dict, overrides: dict) -> dict:
    """A copy of params with dotted-key overrides applied (`{"train.use_views": False}`)."""
    import copy

    out = copy.deepcopy(params)
    for dotted, value in overrides.items():
        keys = dotted.split(".")
        node = out
        for k in keys[:-1]:
            if k not in node or not isinstance(node[k], dict):
                raise ConfigError(f"override {dotted!r}: no params section {k!r}")
            node = node[k]
        if keys[-1] not in node:
            raise ConfigError(f"override {dotted!r}: unknown key {keys[-1]!r}")
        node[keys[-1]] = copy.deepcopy(value)
    return out


def resolve_device(name: str = "auto"):
    """`auto` gives CUDA when present, else the CPU."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)

