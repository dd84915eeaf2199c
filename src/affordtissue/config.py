"""params.yaml, validated whole and read as typed, frozen sections.

Every section is a frozen dataclass whose fields have no defaults: a key missing from params.yaml
is an error, never a value filled in from code. Unknown sections and keys are refused, and so is
a bad value of any key, top-level ones included; each error names the key, the value and what
is allowed. Numbers written as YAML strings (`lr: 3e-3`, which YAML 1.1 reads as a string) are
read as numbers.

Stages load params.yaml once: `load_params` validates the whole file and returns a `Params`, a
read-only mapping of the file's values (what DVC and the caches' hashes see) whose sections are
typed, frozen configs by attribute (`params.train.lr`, `params.decoder`; `section(params, name)`
is the same for any params mapping). An edited copy is `apply_overrides`'s, a plain mapping;
leaf functions get plain values.

Why one module: every section's dataclass sits beside its validation, so each key's allowed
values have one home.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from affordtissue.constants import (
    ACTIONS,
    AMP_CHOICES,
    SPLITS,
    TOOLS,
    VISION_TABLE,
    feature_grid,
    hf_weights,
    model_strides,
    video_store_key,
    vision_entry,
)


class ConfigError(ValueError):
    """A params key is missing or unknown, or has a value of the wrong type or range."""


# A name that becomes a path or a word of a stage's shell command (ablation variants, store keys).
NAME = r"[A-Za-z0-9_-]+"
# The largest lr a float32 parameter update can hold (torch.finfo(torch.float32).max).
FLOAT32_MAX = 3.4028234663852886e38


def _f(**rules) -> Any:
    """A required field with validation rules: min, max (inclusive), gt (exclusive), choices, length."""
    return field(metadata=rules)


# ---- sections --------------------------------------------------------------------------------


DATA_SOURCES = ("synthetic", "affordtissue", "cholect50", "manifest")


@dataclass(frozen=True)
class DataConfig:
    """What the import stage reads: the source's kind, its own file and the folder of its media."""

    source: str = _f(choices=DATA_SOURCES)
    input: str = _f(nonempty=True)   # index CSV (synthetic, affordtissue) | label file or folder (cholect50) | manifest
    root: str = _f(nonempty=True)    # the folder of the videos and frames (a DVC dependency); the source's paths resolve in it


def normal_name(name) -> str:
    """A vocabulary name as importers match it: lower case, runs of white space as one space."""
    return " ".join(str(name).lower().split())


def _vocabulary(mapping: dict, valid: tuple, where: str) -> dict:
    """{normal_name(key): value} of a vocabulary mapping; every value in `valid`, and no two keys
    the same name once normalised."""
    out, first = {}, {}
    for key, value in mapping.items():
        if value not in valid:
            raise ConfigError(f"{where}.{key} = {value!r}: expected one of {list(valid)}")
        k = normal_name(key)
        if k in out:
            raise ConfigError(f"{where}: keys {first[k]!r} and {key!r} are one name once case and spacing are ignored")
        out[k], first[k] = value, key
    return out


@dataclass(frozen=True)
class ContractImportConfig:
    """importer.affordtissue: reading the AffordTissue annotation contract (data/importers/contract.py)."""

    reroot: str = _f()                                      # auto | the path prefix data.root replaces
    prefer: str = _f(choices=("mp4", "frames"))             # the clip medium when a row names both
    splits: str = _f(choices=("index", "by_case"))          # split_name, or the split params by case
    on_unknown_pair: str = _f(choices=("error", "skip"))
    on_no_target: str = _f(choices=("error", "skip"))


@dataclass(frozen=True)
class Cholect50ImportConfig:
    """importer.cholect50: reading CholecT50 label files and frame folders (data/importers/cholect50.py)."""

    anticipation_s: float = _f(gt=0)
    quiet_s: float = _f(gt=0)
    splits: dict = _f()                                     # {VIDxx: train|val|test}; {}: the split params
    on_bad_label_file: str = _f(choices=("error", "skip"))

    def __post_init__(self):
        if self.quiet_s < self.anticipation_s:
            raise ConfigError(f"importer.cholect50.quiet_s = {self.quiet_s:g} is shorter than anticipation_s = "
                              f"{self.anticipation_s:g}: the pre-action range could hold labels of the action it "
                              f"anticipates")
        for video, split in self.splits.items():
            if split not in SPLITS:
                raise ConfigError(f"importer.cholect50.splits.{video} = {split!r}: choose one of {list(SPLITS)}")


@dataclass(frozen=True)
class ImporterConfig:
    """The import stage's settings: the vocabulary every source maps its names through, and each
    source's own section (typed by __post_init__: `params.importer.affordtissue.reroot`)."""

    tools: dict = _f()          # source name (case and spacing ignored) -> tool
    actions: dict = _f()        # source name -> action
    concurrent: bool = _f()     # also import concurrent-action events (training frames during actions)
    affordtissue: dict = _f()   # ContractImportConfig
    cholect50: dict = _f()      # Cholect50ImportConfig

    def __post_init__(self):
        _vocabulary(self.tools, TOOLS, "importer.tools")
        _vocabulary(self.actions, ACTIONS, "importer.actions")
        object.__setattr__(self, "affordtissue", build(ContractImportConfig, self.affordtissue, "importer.affordtissue"))
        object.__setattr__(self, "cholect50", build(Cholect50ImportConfig, self.cholect50, "importer.cholect50"))

    def tool_names(self) -> dict:
        return _vocabulary(self.tools, TOOLS, "importer.tools")

    def action_names(self) -> dict:
        return _vocabulary(self.actions, ACTIONS, "importer.actions")


@dataclass(frozen=True)
class SynthConfig:
    seed: int = _f(min=0)
    cases: int = _f(min=1)
    events_per_case: int = _f(min=1)
    width: int = _f(min=16)
    height: int = _f(min=16)
    fps: int = _f(min=1)
    pre_action_s: float = _f(gt=0)
    lead_in_s: float = _f(min=0)
    post_action_s: float = _f(min=0)
    pair_floor: float = _f(min=0, max=1)
    occlusion_rate: float = _f(min=0, max=1)
    smokeout_rate: float = _f(min=0, max=1)
    splits: dict = _f(keys=("train", "val", "test"))


@dataclass(frozen=True)
class SplitConfig:
    seed: int = _f(min=0)
    fractions: dict = _f(keys=("train", "val", "test"))


@dataclass(frozen=True)
class ClipConfig:
    frames: int = _f(min=1)
    stride: int = _f(min=1)
    px: tuple = _f(length=2, min=8, int=True)


@dataclass(frozen=True)
class TargetConfig:
    sigma_scale: float = _f(gt=0)
    sigma_min_px: float = _f(min=0)
    px: tuple = _f(length=2, min=1, int=True)


@dataclass(frozen=True)
class SamplingConfig:
    train_frames: int = _f(min=1)
    val_frames: int = _f(min=1)
    eval_frames: int = _f(min=1)
    eval_bias: float = _f(gt=0)
    min_pre_action: int = _f(min=1)
    on_short: str = _f(choices=("error", "skip"))
    seed: int = _f(min=0)


@dataclass(frozen=True)
class AugmentConfig:
    enabled: bool = _f()
    views: int = _f(min=0)
    seed: int = _f(min=0)
    hflip: float = _f(min=0, max=1)
    scale: tuple = _f(length=2, gt=0, ordered=True)
    rotate_deg: float = _f(min=0)
    translate: float = _f(min=0, max=1)
    brightness: float = _f(min=0, max=1)
    contrast: float = _f(min=0, max=1)


@dataclass(frozen=True)
class DecodeConfig:
    on_bad_video: str = _f(choices=("error", "skip"))
    missing_frames: str = _f(choices=("error", "hold"))


@dataclass(frozen=True)
class StoresConfig:
    video: dict = _f()  # {store name: {encoder, context}}: one embed_video stage each


@dataclass(frozen=True)
class EmbedConfig:
    """How the embed_video stage is started: dvc.yaml runs `${embed.launcher} stages/embed_video.py`."""

    launcher: str = _f()     # python | torchrun ... (several ranks: io.distributed.Ranks)

    def __post_init__(self):
        words = self.launcher.split()
        if not (self.launcher.strip() == "python" or (words and words[0] == "torchrun")):
            raise ConfigError(f"embed.launcher = {self.launcher!r}: expected python, or a torchrun command such as "
                              f"'torchrun --standalone --nproc-per-node 4' (docs/pipeline.md, Distributed embedding)")


# The built-in text encoders; hf-<org>--<repo> names any transformers text model besides.
TEXT_NAMES = ("siglip2", "minilm", "none")


def check_text_name(name: str, where: str = "text_encoder.name") -> str:
    if name in TEXT_NAMES or (name.startswith("hf-") and len(name) > 3 and re.fullmatch(NAME, name)):
        return name
    raise ConfigError(f"{where} = {name!r}: choose one of {list(TEXT_NAMES)} or hf-<org>--<repo> "
                      f"(a Hugging Face hub id, '/' written as '--')")


def check_vision_name(name, where: str = "vision_encoder.name") -> str:
    if not isinstance(name, str) or not re.fullmatch(NAME, name):
        raise ConfigError(f"{where} = {name!r}: an encoder name matches {NAME} (it becomes a store path and "
                          f"a DVC key; write a hub id's '/' as '--')")
    try:
        vision_entry(name)
    except ValueError as e:
        raise ConfigError(f"{where}: {e}") from None
    return name


@dataclass(frozen=True)
class TextEncoderConfig:
    name: str = _f()
    siglip2_model: str = _f()
    siglip2_revision: str = _f()
    weights: dict = _f()     # {hf-<org>--<repo>: hub@<revision> | a save_pretrained folder}
    surgery: str = _f()
    template: str = _f()
    batch_size: int = _f(min=1)

    def weights_for(self, name: str) -> str:
        """The weights named for hf- text encoder `name`."""
        if name not in self.weights:
            raise ConfigError(f"text_encoder.weights has no entry for {name!r} (has {sorted(self.weights)}): "
                              f"hub@<revision> or a save_pretrained folder")
        return str(self.weights[name])

    def __post_init__(self):
        import string

        check_text_name(self.name)
        for name, w in self.weights.items():
            check_text_name(str(name), f"text_encoder.weights.{name}")
            if name in TEXT_NAMES or not isinstance(w, str) or hf_weights(w)[0] == "none":
                raise ConfigError(f"text_encoder.weights.{name} = {w!r}: an hf- text encoder's weights are "
                                  f"hub@<revision> or a save_pretrained folder")

        try:
            fields = [f for _, f, _, _ in string.Formatter().parse(self.template) if f is not None]
        except ValueError as e:  # an unbalanced brace
            raise ConfigError(f"text_encoder.template = {self.template!r}: {e} (write a literal brace as {{{{ or }}}})") from None
        bad = [f for f in fields if f not in ("surgery", "tool", "action")]
        if bad:
            raise ConfigError(f"text_encoder.template = {self.template!r}: field {{{bad[0]}}}; allowed: "
                              f"{{surgery}}, {{tool}}, {{action}}")


@dataclass(frozen=True)
class VisionEncoderConfig:
    name: str = _f()         # a VISION_TABLE name, timm-<architecture> or hf-<org>--<repo>
    context: str = _f(choices=("clip", "frame"))
    weights: dict = _f()     # {encoder: KINETICS400_V1 | imagenet | hub[:tag] | hub@<revision> | a file or folder | none}
    seed: int = _f(min=0)
    stages: dict = _f()      # {encoder: [stage, ...]}
    batch_size: int = _f(min=1)
    amp: str = _f(choices=AMP_CHOICES)

    def __post_init__(self):
        check_vision_name(self.name)

    def weights_for(self, encoder: str) -> str:
        """The weights named for `encoder`; `pixels` has none to name."""
        if encoder == "pixels":
            return "none"
        if encoder not in self.weights:
            raise ConfigError(f"vision_encoder.weights has no entry for {encoder!r} (has {sorted(self.weights)})")
        return str(self.weights[encoder])

    def stages_for(self, encoder: str) -> list[int]:
        if encoder not in self.stages:
            raise ConfigError(f"vision_encoder.stages has no entry for {encoder!r} (has {sorted(self.stages)})")
        return [int(s) for s in self.stages[encoder]]


@dataclass(frozen=True)
class PromptConfig:
    drop: tuple = _f(items=("tool", "action"))


@dataclass(frozen=True)
class ModelConfig:
    dim: int = _f(min=1)
    depth: int = _f(min=1)
    heads: int = _f(min=1)
    mlp_ratio: float = _f(gt=0)
    text_hidden: int = _f(min=1)
    tokens: str = _f(choices=("fine", "coarse"))
    patch: int = _f(min=1)
    head: str = _f(choices=("linear", "blend", "skip"))

    def __post_init__(self):
        if self.dim % self.heads:
            raise ConfigError(f"model.heads = {self.heads}: must divide model.dim = {self.dim} (each head "
                              f"attends over dim / heads channels)")
        if self.head == "blend" and self.patch % 2:
            raise ConfigError(f"model.patch = {self.patch}: the blend head overlaps blocks by half a patch, "
                              f"so the patch must be even")


@dataclass(frozen=True)
class LossConfig:
    bce: float = _f(min=0)
    soft_iou: float = _f(min=0)
    spatial_ce: float = _f(min=0)

    def describe(self) -> str:
        """The weighted sum in words, as reports print it: '1 BCE + 1 soft IoU + 0 spatial CE'."""
        return f"{self.bce:g} BCE + {self.soft_iou:g} soft IoU + {self.spatial_ce:g} spatial CE"


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = _f(min=1)
    batch_size: int = _f(min=1)
    lr: float = _f(gt=0, max=FLOAT32_MAX)
    weight_decay: float = _f(min=0)
    warmup_epochs: int = _f(min=0)
    use_views: bool = _f()
    select_metric: str = _f(choices=("last", "loss", "dice", "pck@0.05", "pck@0.1"))
    seed: int = _f(min=0)
    amp: str = _f(choices=AMP_CHOICES)


@dataclass(frozen=True)
class EvalConfig:
    """Scoring settings and the region rule (`regions.region_mask`)."""

    threshold: float = _f(gt=0, max=1)
    threshold_mode: str = _f(choices=("relative", "absolute"))
    batch_size: int = _f(min=1)
    split: str = _f(choices=("test", "val", "train"))

    @property
    def relative(self) -> bool:
        return self.threshold_mode == "relative"


@dataclass(frozen=True)
class CacheConfig:
    """When the cached tensors are held in memory and when they are streamed (`cache`)."""

    memory_budget_mb: float = _f(gt=0)
    window_shards: int = _f(min=1)
    prefetch_shards: int = _f(min=1)


@dataclass(frozen=True)
class AblationsConfig:
    seeds: tuple = _f()
    workers: int = _f(min=1)
    base: dict = _f()
    variants: dict = _f()


# What a LOVO recipe may change: training choices over the same decoded and embedded roles store.
RECIPE_KEYS = ("train.", "loss.", "model.", "decoder", "importer.concurrent")


@dataclass(frozen=True)
class LovoConfig:
    """`affordtissue lovo`'s recipe grid: each name's overrides (RECIPE_KEYS only); with two or
    more, each outer fold picks one by leave-one-video-out on its own training videos
    (`select_metric` pooled over the inner folds and seeds). {}: the params as they are."""

    recipes: dict = _f()
    select_metric: str = _f(choices=("pck@0.1", "pck@0.05", "dice", "assd", "hd"))

    def __post_init__(self):
        for name, over in self.recipes.items():
            if not isinstance(name, str) or not re.fullmatch(NAME, name):
                raise ConfigError(f"lovo.recipes: name {name!r} must match {NAME} (it names a results file)")
            if not isinstance(over, dict):
                raise ConfigError(f"lovo.recipes.{name} = {over!r}: expected a mapping of dotted keys")
            bad = sorted(k for k in over if not str(k).startswith(RECIPE_KEYS))
            if bad:
                raise ConfigError(f"lovo.recipes.{name}: keys {bad} would change the decoded or embedded store; "
                                  f"a recipe sets only {', '.join(RECIPE_KEYS)}")


SECTIONS: dict[str, type] = {
    "data": DataConfig,
    "importer": ImporterConfig,
    "synth": SynthConfig,
    "split": SplitConfig,
    "clip": ClipConfig,
    "targets": TargetConfig,
    "sampling": SamplingConfig,
    "augment": AugmentConfig,
    "decode": DecodeConfig,
    "stores": StoresConfig,
    "embed": EmbedConfig,
    "text_encoder": TextEncoderConfig,
    "vision_encoder": VisionEncoderConfig,
    "prompt": PromptConfig,
    "model": ModelConfig,
    "loss": LossConfig,
    "train": TrainConfig,
    "eval": EvalConfig,
    "cache": CacheConfig,
    "ablations": AblationsConfig,
    "lovo": LovoConfig,
}
# Top-level scalars (`dvc exp run -S decoder=cross_attn`), with their rules.
TOP_LEVEL = {
    "decoder": {"choices": ("adaln", "cross_attn")},
    "device": {"pattern": r"auto|cpu|cuda(:\d+)?"},
}


def choices(section_name: str, key: str) -> tuple:
    """The allowed values of a params key (for CLI `choices`)."""
    fields = {f.name: f for f in dataclasses.fields(SECTIONS[section_name])}
    return tuple(fields[key].metadata["choices"])


# ---- validation ------------------------------------------------------------------------------


def _number(value: Any, where: str, kind: type):
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise ConfigError(f"{where} = {value!r}: expected a number") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where} = {value!r}: expected a number")
    if not math.isfinite(value):
        raise ConfigError(f"{where} = {value!r}: expected a finite number")
    if kind is int:
        if float(value) != int(value):
            raise ConfigError(f"{where} = {value!r}: expected a whole number")
        return int(value)
    return float(value)


def _ranged(value, where: str, rules: dict):
    if "min" in rules and value < rules["min"]:
        raise ConfigError(f"{where} = {value!r}: must be >= {rules['min']}")
    if "gt" in rules and value <= rules["gt"]:
        raise ConfigError(f"{where} = {value!r}: must be > {rules['gt']}")
    if "max" in rules and value > rules["max"]:
        raise ConfigError(f"{where} = {value!r}: must be <= {rules['max']}")
    return value


def _value(value: Any, hint: Any, where: str, rules: dict):
    if hint in (int, float):
        return _ranged(_number(value, where, hint), where, rules)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r}: expected true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r}: expected a string")
        if "choices" in rules and value not in rules["choices"]:
            raise ConfigError(f"{where} = {value!r}: choose one of {list(rules['choices'])}")
        if "pattern" in rules and not re.fullmatch(rules["pattern"], value):
            raise ConfigError(f"{where} = {value!r}: expected {rules['pattern']}")
        if rules.get("nonempty") and not value.strip():
            raise ConfigError(f"{where} = {value!r}: expected a non-empty path")
        return value
    if hint is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} = {value!r}: expected a list")
        if "length" in rules and len(value) != rules["length"]:
            raise ConfigError(f"{where} = {value!r}: expected a list of {rules['length']} values")
        if "items" in rules:
            bad = [v for v in value if v not in rules["items"]]
            if bad:
                raise ConfigError(f"{where} = {list(value)!r}: {bad} not among {list(rules['items'])}")
            return tuple(value)
        if "length" in rules:  # a fixed-size numeric list (sizes, ranges)
            if rules.get("int"):  # sizes in pixels: whole numbers written as such
                bad = [v for v in value if isinstance(v, bool) or not isinstance(v, int)]
                if bad:
                    raise ConfigError(f"{where} = {list(value)!r}: expected {rules['length']} whole numbers "
                                      f"(pixels), got {bad[0]!r}")
            out = tuple(_ranged(_number(v, f"{where}[{i}]", float), f"{where}[{i}]", rules)
                        if not isinstance(v, int) or isinstance(v, bool)
                        else _ranged(v, f"{where}[{i}]", rules) for i, v in enumerate(value))
            if rules.get("ordered") and out[0] > out[1]:
                raise ConfigError(f"{where} = {list(value)!r}: a range [low, high], low <= high")
            return out
        return tuple(value)
    if hint is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where} = {value!r}: expected a mapping")
        if "keys" in rules:
            if sorted(value) != sorted(rules["keys"]):
                raise ConfigError(f"{where} = {value!r}: expected keys {list(rules['keys'])}")
            out = {k: _ranged(_number(v, f"{where}.{k}", float), f"{where}.{k}", {"min": 0, "max": 1})
                   for k, v in value.items()}
            if not sum(out.values()) > 0:
                raise ConfigError(f"{where} = {value!r}: the fractions are all 0; at least one must be > 0")
            return out
        return dict(value)
    raise TypeError(f"{where}: unsupported field type {hint!r}")


def build(cls: type, raw: Any, name: str):
    """The frozen dataclass `cls` of params section `name`: every key present, none unknown,
    every value checked."""
    if not isinstance(raw, dict):
        raise ConfigError(f"params section {name!r} must be a mapping, got {raw!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        raise ConfigError(f"params section {name!r}: unknown keys {unknown}; known: {sorted(fields)}")
    missing = [k for k in fields if k not in raw]
    if missing:
        raise ConfigError(f"params section {name!r}: missing keys {missing} (params.yaml is the only "
                          f"place defaults live)")
    hints = typing.get_type_hints(cls)
    return cls(**{k: _value(raw[k], hints[k], f"{name}.{k}", dict(fields[k].metadata)) for k in fields})


def encoder_stages(enc: str, weights: str = "none", where: str = "") -> dict | None:
    """{stage: stride} encoder `enc` has (constants.model_strides), a ConfigError naming `where`
    for an unknown name; None for an hf- model whose config is not on this machine (checked when
    its store is embedded)."""
    check_vision_name(enc, where or "vision encoder")
    try:
        return model_strides(enc, weights)
    except ValueError as e:
        raise ConfigError(f"{where}: {e}" if where else str(e)) from None


def _check_stages(v: dict) -> None:
    """vision_encoder.stages: per known encoder a non-empty list of its stages, finest first."""
    for enc, stages in v["stages"].items():
        where = f"vision_encoder.stages.{enc}"
        have = encoder_stages(enc, str(v["weights"].get(enc, "none")), where)
        if not isinstance(stages, (list, tuple)) or not stages:
            raise ConfigError(f"{where} = {stages!r}: expected a non-empty list of stages"
                              + (f" from {list(have)}" if have else ""))
        bad = [s for s in stages if isinstance(s, bool) or not isinstance(s, int) or (have is not None and s not in have)]
        if bad:
            raise ConfigError(f"{where} = {list(stages)!r}: {bad[0]!r} is not a stage of {enc}; choose from "
                              + ", ".join(f"{k} (stride {s})" for k, s in sorted((have or {}).items())))
        if list(stages) != sorted(set(stages)):
            raise ConfigError(f"{where} = {list(stages)!r}: stages are listed finest first, each once")


def check_token_grid(params: dict, where: str = "") -> None:
    """The decoder's output (the token grid of the stored stages at clip.px, times model.patch)
    must be targets.px: derived here, before decode and embed run."""
    v, m = params["vision_encoder"], params["model"]
    enc, px, tpx = v["name"], list(params["clip"]["px"]), list(params["targets"]["px"])
    stages = [int(s) for s in v["stages"][enc]]
    grids = [feature_grid(enc, s, px) for s in stages]
    if any(g < 1 for grid in grids for g in grid):
        raise ConfigError(f"{where}clip.px = {px}: {enc} stage {stages[-1]} has an empty feature grid at this size")
    gh, gw = grids[-1 if m["tokens"] == "coarse" else 0]
    out = [gh * int(m["patch"]), gw * int(m["patch"])]
    if out != tpx:
        raise ConfigError(f"{where}targets.px = {tpx}: the decoder outputs {out} ({enc} stages {stages} at clip.px "
                          f"{px}: a {gh}x{gw} {m['tokens']} token grid x model.patch {m['patch']}); set targets.px "
                          f"to {out}, or clip.px / model.patch so that they match")


def check_device(name: str) -> None:
    """A cuda device must exist on this machine (`auto` and `cpu` always do)."""
    if not name.startswith("cuda"):
        return
    import torch

    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    index = int(name.split(":", 1)[1]) if ":" in name else 0
    if index >= count:
        raise ConfigError(f"device = {name!r}: this machine has {count} CUDA device(s)"
                          + (f" (cuda:0..cuda:{count - 1})" if count else "") + "; use auto, cpu"
                          + (" or one of them" if count else ""))


def _check_weights(enc: str, w) -> None:
    """vision_encoder.weights.<enc>: a kind the encoder's table entry takes."""
    where = f"vision_encoder.weights.{enc}"
    entry = vision_entry(enc)
    if not isinstance(w, str) or not w:
        raise ConfigError(f"{where} = {w!r}: expected a string")
    if entry == "pixels":
        if w != "none":
            raise ConfigError(f"{where} = {w!r}: the pixels control has no weights; write none")
        return
    if entry == "hf-":
        kind, rev = hf_weights(w)
        if w == "hub" or w.startswith("hub:"):
            raise ConfigError(f"{where} = {w!r}: an hf- encoder's hub weights name the revision: hub@<commit, "
                              f"tag or branch> (hub@main until pinned)")
        if kind == "none":
            raise ConfigError(f"{where} = none: an hf- encoder needs its weights: hub@<revision> or a "
                              f"save_pretrained folder")
        return
    named = {x for spec in VISION_TABLE.values() for x in spec.weights}
    if entry == "timm-":
        if w.startswith("hub@"):
            raise ConfigError(f"{where} = {w!r}: a timm- encoder takes hub (its default pretrained tag), "
                              f"hub:<tag>, hf://<org>/<repo>/<file>@<revision>, a state-dict file or none")
        if w.startswith("hf://") and (w.count("/") < 4 or "@" not in w):
            raise ConfigError(f"{where} = {w!r}: expected hf://<org>/<repo>/<file>@<revision>")
        return
    if w in named and w not in VISION_TABLE[entry].weights or w == "hub" or w.startswith("hub:"):
        raise ConfigError(f"{where} = {w!r}: {enc} takes "
                          f"{', '.join([*VISION_TABLE[entry].weights, 'none'])} or a state-dict file")


def _check_cross(params: dict) -> None:
    """Rules that span keys: the names one section uses must exist in another."""
    v = params["vision_encoder"]
    _check_stages(v)
    for kind, names in (("ablations.variants", params["ablations"]["variants"]), ("stores.video", params["stores"]["video"])):
        for key in names:
            if not isinstance(key, str) or not re.fullmatch(NAME, key):
                raise ConfigError(f"{kind}: name {key!r} must match {NAME} (it becomes a path and a word of "
                                  f"a stage's shell command)")
    for key, store in params["stores"]["video"].items():
        enc = store.get("encoder") if isinstance(store, dict) else None
        if isinstance(enc, str):
            check_vision_name(enc, f"stores.video.{key}.encoder")  # a misspelt name before its missing entries
            if enc not in v["stages"]:
                raise ConfigError(f"vision_encoder.stages has no entry for {enc!r}, which stores.video embeds "
                                  f"(has {sorted(v['stages'])})")
    for enc, w in v["weights"].items():
        check_vision_name(enc, f"vision_encoder.weights.{enc}")
        _check_weights(enc, w)
    if not params["stores"]["video"]:
        raise ConfigError("stores.video is empty: name at least the store the main model reads, "
                          "<encoder>_<context>: {encoder: ..., context: ...}")
    for key, store in params["stores"]["video"].items():
        where = f"stores.video.{key}"
        if not isinstance(store, dict) or sorted(store) != ["context", "encoder"]:
            raise ConfigError(f"{where} = {store!r}: expected {{encoder: ..., context: ...}}")
        check_vision_name(_value(store["encoder"], str, f"{where}.encoder", {}), f"{where}.encoder")
        _value(store["context"], str, f"{where}.context", {"choices": choices("vision_encoder", "context")})
        # dvc.yaml writes video_<key>.zarr; train, evaluate and ablate read video_<encoder>_<context>.zarr.
        if key != video_store_key(store["encoder"], store["context"]):
            raise ConfigError(f"{where}: the key must be {video_store_key(store['encoder'], store['context'])} "
                              f"(<encoder>_<context>: the stores are read by that name)")
    have = {(s["encoder"], s["context"]) for s in params["stores"]["video"].values()}
    missing = sorted({e for e, _ in have} - set(v["weights"]))
    if missing:
        raise ConfigError(f"vision_encoder.weights = {v['weights']!r}: no entry for {missing}, which stores.video "
                          f"embeds (a state-dict file, none, or the encoder's named weights)")
    check_token_grid(params)
    want = (params["vision_encoder"]["name"], params["vision_encoder"]["context"])
    if want not in have:
        raise ConfigError(f"vision_encoder {want[0]}/{want[1]}: no video store builds it; add "
                          f"{{encoder: {want[0]}, context: {want[1]}}} to stores.video")
    ab = params["ablations"]
    seeds = [_number(s, "ablations.seeds", int) for s in ab["seeds"]]
    if not seeds:
        raise ConfigError("ablations.seeds = []: expected at least one seed")
    repeated = sorted({s for s in seeds if seeds.count(s) > 1})
    if repeated:
        raise ConfigError(f"ablations.seeds = {list(ab['seeds'])!r}: seeds {repeated} repeat (a repeated seed is the "
                          f"same run counted twice)")
    for name, overrides in {"base": ab["base"], **{f"variants.{k}": v or {} for k, v in ab["variants"].items()}}.items():
        if not isinstance(overrides, dict):
            raise ConfigError(f"ablations.{name} = {overrides!r}: expected a mapping of dotted keys")
        try:
            v = validate(apply_overrides(params, overrides, validate_result=False), cross=False)
        except ConfigError as e:
            raise ConfigError(f"ablations.{name}: {e}") from None
        if name != "base":
            v = validate(apply_overrides(apply_overrides(params, ab["base"], validate_result=False), overrides,
                                         validate_result=False), cross=False)
            enc = (v["vision_encoder"]["name"], v["vision_encoder"]["context"])
            check_token_grid(v, f"ablations.{name}: ")
            if enc not in have:
                raise ConfigError(f"ablations.{name} reads the {enc[0]}/{enc[1]} video store, which stores.video "
                                  f"does not build; add {{encoder: {enc[0]}, context: {enc[1]}}} to it")
    texts = {params["text_encoder"]["name"]} | {
        str((ov or {}).get("text_encoder.name", ab["base"].get("text_encoder.name", params["text_encoder"]["name"])))
        for ov in ab["variants"].values() if isinstance(ov, dict)}
    lacking = sorted(t for t in texts if t.startswith("hf-") and t not in params["text_encoder"]["weights"])
    if lacking:
        raise ConfigError(f"text_encoder.weights has no entry for {lacking}, which the main model or an ablation "
                          f"variant reads: hub@<revision> or a save_pretrained folder")


def validate(params: Any, cross: bool = True) -> dict:
    """Check a whole params mapping (every section and top-level key, and with `cross` the rules
    between them, the ablation variants included); returns it unchanged."""
    if not isinstance(params, dict):
        raise ConfigError(f"params must be a mapping of sections, got {type(params).__name__}")
    known = set(SECTIONS) | set(TOP_LEVEL)
    unknown = sorted(set(params) - known)
    if unknown:
        raise ConfigError(f"params: unknown sections {unknown}; known: {sorted(known)}")
    missing = sorted(known - set(params))
    if missing:
        raise ConfigError(f"params: missing sections {missing} (params.yaml is the only place defaults live)")
    for key, rules in TOP_LEVEL.items():
        _value(params[key], str, key, rules)
    for name, cls in SECTIONS.items():
        build(cls, params[name], name)
    if cross:
        _check_cross(params)
    return params


def load_params(path: str | Path = "params.yaml") -> "Params":
    """params.yaml validated whole, as `Params` (ConfigError naming the file otherwise)."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"params file not found: {path}")
    signature = _file_signature(path)  # taken before the read: an edit after it shows as a change
    params = _read_yaml(path)
    try:
        loaded = Params(validate(params))
        check_device(loaded.device)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    loaded.__dict__["_source"] = (path, thaw(loaded), signature)
    return loaded


def _file_signature(path: Path):
    """(inode, size, mtime in ns) of a file, None when it is gone."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns


class _DuplicateKey(ValueError):
    pass


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml.safe_load that refuses a key written twice in one mapping (DVC refuses such a file)."""

    def construct_mapping(self, node, deep=False):
        seen = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise _DuplicateKey(f"line {key_node.start_mark.line + 1}: duplicate key {key!r} (first on line "
                                    f"{seen[key] + 1}); DVC refuses such a file too")
            seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def _read_yaml(path: Path):
    try:
        with open(path, encoding="utf-8") as f:
            return yaml.load(f, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader
    except _DuplicateKey as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None


def _dotted(value, where: str = "") -> dict:
    if isinstance(value, dict) and value:
        out = {}
        for k, v in value.items():
            out.update(_dotted(v, f"{where}.{k}" if where else str(k)))
        return out
    return {where: value}


def params_changed(params: "Params", quick: bool = False) -> list[str]:
    """'key: was X, now Y' for every dotted key whose value in the params file on disk differs from
    what `load_params` read at the start of the run (an edit, or a `dvc exp run -S` in the same
    workspace, while it ran); [] when none does. `quick`: [] without reading the file while its
    inode, size and mtime are those it had when loaded (a check cheap enough for every epoch)."""
    source = params.__dict__.get("_source")
    if source is None:
        return []
    path, start, signature = source
    if quick and _file_signature(path) == signature:
        return []
    try:
        now = _read_yaml(path) if path.exists() else None
    except ConfigError as e:
        return [f"{path}: no longer readable ({e})"]
    if now is None:
        return [f"{path}: removed"]
    was, cur = _dotted(start), _dotted(now)
    return [f"{k}: was {was.get(k, '(absent)')!r}, now {cur.get(k, '(absent)')!r}"
            for k in sorted(set(was) | set(cur)) if was.get(k, object()) != cur.get(k, object())]


class ParamsChanged(ConfigError):
    """The params file changed while a run read it: its outputs would be recorded with params they
    were not made with."""


def check_unchanged(params: "Params", what: str = "outputs", quick: bool = False) -> None:
    """ParamsChanged naming each key when the params file changed since `load_params` read it; a
    stage calls it before it writes (or renames into place) its outputs, and a long one (`quick`,
    see params_changed) between steps, to stop as soon as its outputs could no longer be written."""
    changed = params_changed(params, quick)
    if changed:
        path = params.__dict__["_source"][0]
        raise ParamsChanged(f"{path} changed while this run ran ({'; '.join(changed)}); its {what} were made with "
                            f"the params it started with and are not written (run `dvc exp run` in this workspace "
                            f"only when nothing else runs, or with --temp / --queue)")


# ---- the loaded params: read-only ----------------------------------------------------------

def _read_only(self, *args, **kwargs):
    raise TypeError("params loaded from params.yaml are read-only: apply_overrides(params, {'key.sub': value}) "
                    "returns an edited copy")


def thaw(value):
    """A plain, mutable deep copy of params values (FrozenDict/FrozenList -> dict/list)."""
    if isinstance(value, dict):
        return {k: thaw(v) for k, v in value.items()}
    if isinstance(value, list):
        return [thaw(v) for v in value]
    return copy.deepcopy(value)


def _freeze(value):
    if isinstance(value, dict):
        return FrozenDict({k: _freeze(v) for k, v in value.items()})
    if isinstance(value, list):
        return FrozenList(_freeze(v) for v in value)
    return value


class FrozenList(list):
    """A list that refuses changes (a params value); its deep copy is a plain list."""

    __setitem__ = __delitem__ = __iadd__ = __imul__ = _read_only
    append = extend = insert = pop = remove = clear = sort = reverse = _read_only

    def __deepcopy__(self, memo):
        return thaw(self)

    def __reduce__(self):
        return FrozenList, (list(self),)


class FrozenDict(dict):
    """A mapping that refuses changes (a params section); its deep copy is a plain dict."""

    __setitem__ = __delitem__ = __ior__ = _read_only
    clear = pop = popitem = setdefault = update = _read_only

    def __deepcopy__(self, memo):
        return thaw(self)

    def __reduce__(self):
        return type(self), (dict(self),)


class Params(FrozenDict):
    """params.yaml, validated whole (`load_params`): a read-only mapping of its values, nested
    mappings and lists read-only too (json.dumps and yaml.safe_dump take it as they would the
    file's), with each section's typed, frozen config by attribute (`params.train`, built once)
    and the top-level keys (`params.decoder`, `params.device`)."""

    def __init__(self, raw: dict):
        super().__init__({k: _freeze(v) for k, v in raw.items()})

    def __getattr__(self, name: str):
        if name in SECTIONS:
            typed = self.__dict__.setdefault("_sections", {})
            if name not in typed:
                typed[name] = section(self, name)
            return typed[name]
        if name in TOP_LEVEL:
            return top(self, name)
        raise AttributeError(f"params has no section or top-level key {name!r}")

    def __reduce__(self):
        return Params, (thaw(self),)


# yaml.safe_dump writes the read-only values as the plain ones they hold.
yaml.SafeDumper.add_multi_representer(FrozenDict, yaml.representer.SafeRepresenter.represent_dict)
yaml.SafeDumper.add_multi_representer(FrozenList, yaml.representer.SafeRepresenter.represent_list)


def as_params(params: dict) -> "Params":
    """`Params` as they are, or a plain params mapping validated whole into `Params`."""
    return params if isinstance(params, Params) else Params(validate(thaw(params)))


def section(params: dict, name: str):
    """The typed, frozen config of section `name` of a loaded params mapping."""
    if name not in SECTIONS:
        raise ConfigError(f"no params section {name!r}; known: {sorted(SECTIONS)}")
    if name not in params:
        raise ConfigError(f"params: missing section {name!r}")
    return build(SECTIONS[name], params[name], name)


def top(params: dict, key: str) -> str:
    """A top-level params value (`decoder`, `device`), checked."""
    if key not in params:
        raise ConfigError(f"params: missing top-level key {key!r}")
    return _value(params[key], str, key, TOP_LEVEL[key])


def apply_overrides(params: dict, overrides: dict, validate_result: bool = True) -> dict:
    """A copy of params with dotted-key overrides applied (`{"train.use_views": False}`)."""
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
    if validate_result:
        return Params(validate(out, cross=False))
    return out


def variant_params(params: dict, variant: str, seed: int) -> dict:
    """params with the ablation base, the variant's overrides and the seed applied."""
    ab = section(params, "ablations")
    if variant not in ab.variants:
        raise ConfigError(f"unknown ablation variant {variant!r}; params.yaml has {sorted(ab.variants)}")
    out = apply_overrides(params, dict(ab.base))
    out = apply_overrides(out, dict(ab.variants[variant] or {}))
    return apply_overrides(out, {"train.seed": int(seed)})  # Params


def text_encoders_needed(params: dict) -> list[str]:
    """The text stores the pipeline reads: the main model's and every ablation variant's (and
    the w/o-language store `none`). The embed_text stage builds exactly these."""
    names = {section(params, "text_encoder").name}
    for v in section(params, "ablations").variants:
        names.add(section(variant_params(params, v, 0), "text_encoder").name)
    return sorted(names)


# The sections the decode stage reads and records in samples.h5 (dvc.yaml's decode params).
DECODE_SECTIONS = ("clip", "sampling", "augment", "decode", "split")


def cache_sections(params: "Params") -> dict:
    """The typed sections `data.cache.load_cache` takes: what names the stores and what the
    decoded samples must have been made with."""
    return {"text_encoder": params.text_encoder, "vision_encoder": params.vision_encoder, "clip": params.clip,
            "prompt": params.prompt, "targets": params.targets, "cache": params.cache,
            "decoded": {name: getattr(params, name) for name in DECODE_SECTIONS}}


def expected_training(params: "Params") -> dict:
    """The sections `model.checkpoint.expectations` takes, by its argument names."""
    return {"clip": params.clip, "v": params.vision_encoder, "t": params.text_encoder, "prompt": params.prompt}


def resolve_device(name: str):
    """`auto` gives CUDA when present, else the CPU."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def device_of(params: dict):
    """The torch device of params' top-level `device`."""
    return resolve_device(top(params, "device"))
