"""The tool-action vocabulary of the AffordTissue paper (Table 1), the vision encoders, and where
the stores live."""

from dataclasses import dataclass
from pathlib import Path

TOOLS = ("hook", "grasper", "scissors", "clipper")
ACTIONS = ("dissect", "grasp", "clip", "cut")

# (action, tool) pairs in the paper's order, with the paper's clip counts (all sources).
PAIRS = (
    ("dissect", "hook"),
    ("dissect", "grasper"),
    ("dissect", "scissors"),
    ("grasp", "grasper"),
    ("clip", "clipper"),
    ("cut", "scissors"),
)
PAPER_PAIR_COUNTS = (10425, 932, 671, 2771, 496, 342)
PAIR_NAMES = tuple(f"{a}-{t}" for a, t in PAIRS)
SPLITS = ("train", "val", "test")

# The vision encoder table: name (or name prefix) -> the module of encoders/ that builds it, the
# stage numbers it can return (finest first) with their spatial stride (None for a prefix entry:
# read from the named model, `model_strides`), the named weights it takes besides `none` and a
# state-dict file (a folder for hf-), the frames of its first temporal patch, and its input rule.
# Stage k has stride 2^(k+1) for every entry but pixels. config validates params against it before
# any work; encoders.video.load_video_encoder builds from it.
@dataclass(frozen=True)
class VisionSpec:
    module: str
    strides: dict | None
    weights: tuple = ()
    t0_patch: int = 1
    size: str = "any clip.px"       # the input size rule, as docs/pipeline.md "Encoders" states it
    norm: str = "the weights' own"  # the mean/std the frames are normalised with


_LITE_STRIDES = {1: 4, 2: 8, 3: 16, 4: 32}
VISION_TABLE = {
    "swin3d_t": VisionSpec("torchvideo", {1: 4, 2: 8, 3: 16, 4: 32}, ("KINETICS400_V1",), t0_patch=2,
                           norm="Kinetics-400"),
    "r3d_18": VisionSpec("torchvideo", {1: 2, 2: 4, 3: 8, 4: 16}, ("KINETICS400_V1",), norm="Kinetics-400"),
    "pixels": VisionSpec("pixels", {0: 8, 1: 16}, norm="Kinetics-400"),
    **{f"efficientnet_lite{k}": VisionSpec("frame", _LITE_STRIDES, ("imagenet",), norm="0.5 / 0.5")
       for k in (0, 1, 2)},
    # timm-<architecture>: any timm image model, run on every context frame; weights hub (timm's
    # default pretrained tag) or hub:<tag>. ViTs take any size (patch tokens padded to the grid).
    "timm-": VisionSpec("timm", None, ("hub",), size="any clip.px; ViT grids resized to the stride's grid",
                        norm="timm's pretrained_cfg mean/std"),
    # hf-<org>--<repo>: a transformers vision or video model (hub id org/repo); weights
    # hub@<revision> or a save_pretrained folder.
    "hf-": VisionSpec("hf", None, ("hub@<revision>",), size="clip.px, or the model's image_size where it "
                      "cannot interpolate; tokens resized to the stride's grid", norm="the model's image processor"),
}
VISION_PREFIXES = tuple(k for k in VISION_TABLE if k.endswith("-"))
VISION_ENCODERS = tuple(k for k in VISION_TABLE if k not in VISION_PREFIXES)  # the fixed names
VISION_STRIDES = {name: VISION_TABLE[name].strides for name in VISION_ENCODERS}
VISION_STAGES = {name: tuple(VISION_TABLE[name].strides) for name in VISION_ENCODERS}
# hf-<org>--<repo>: "--" stands for the hub id's "/" (names are paths, params keys and DVC keys).
HF_SEP = "--"


def vision_entry(name: str) -> str:
    """The table key of encoder `name`: itself, or the prefix it starts with; ValueError listing
    the table otherwise."""
    if name in VISION_TABLE and name not in VISION_PREFIXES:
        return name
    for prefix in VISION_PREFIXES:
        if isinstance(name, str) and name.startswith(prefix) and len(name) > len(prefix):
            return prefix
    raise ValueError(f"unknown vision encoder {name!r}; choose one of {list(VISION_ENCODERS)} or "
                     f"timm-<timm architecture> or hf-<org>--<repo> (a Hugging Face hub id)")


def vision_spec(name: str) -> VisionSpec:
    return VISION_TABLE[vision_entry(name)]


def hub_model(name: str) -> str:
    """The model a prefix name names: timm-<arch> -> arch, hf-<org>--<repo> -> org/repo."""
    entry = vision_entry(name) if not name.startswith("hf-") else "hf-"
    model = name[len(entry):]
    return model.replace(HF_SEP, "/", 1) if entry == "hf-" else model


def stage_stride(encoder: str, stage: int) -> int:
    """The stride of `encoder`'s stage: the table's, or 2^(stage+1) for a prefix entry."""
    if encoder in VISION_STRIDES:
        return VISION_STRIDES[encoder][stage]
    return 2 ** (int(stage) + 1)


def stage_of_stride(stride: float) -> int:
    """The stage number of a feature map of `stride` (2^(k+1); a patch-14 ViT's 14 counts as 16)."""
    import math

    return max(0, round(math.log2(float(stride))) - 1)


def feature_grid(encoder: str, stage: int, px) -> tuple[int, int]:
    """The (h, w) grid of `encoder`'s stage at input `px` (height, width): the padded convolutions
    and patch merges round up (timm- and hf- maps are resized to this grid when theirs differs);
    the pixels control's area resize rounds down."""
    s = stage_stride(encoder, stage)
    if encoder == "pixels":
        return int(px[0]) // s, int(px[1]) // s
    return -(-int(px[0]) // s), -(-int(px[1]) // s)

def hf_cache_dir() -> Path:
    """The Hugging Face hub cache, from the environment at call time (HF_HUB_CACHE, then
    HF_HOME/hub), else huggingface_hub's default: a test or a user may set them after import."""
    import os

    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.path.expanduser(os.environ["HF_HUB_CACHE"]))
    if os.environ.get("HF_HOME"):
        return Path(os.path.expanduser(os.environ["HF_HOME"])) / "hub"
    from huggingface_hub import constants

    return Path(constants.HF_HUB_CACHE)


def hf_weights(value: str) -> tuple[str, str | None]:
    """("folder", path) | ("hub", revision) | ("none", None) of an hf- weights value."""
    if value == "none":
        return "none", None
    if value.startswith("hub@") and len(value) > 4:
        return "hub", value[4:]
    return "folder", value


def hf_config(name: str, weights: str) -> dict | None:
    """The config.json of an hf- encoder on this machine (its folder, or the hub cache at the
    revision), without the network; None where it is not here."""
    import json

    kind, arg = hf_weights(weights)
    if kind == "folder":
        path = Path(arg) / "config.json"
    elif kind == "hub":
        from huggingface_hub import try_to_load_from_cache

        try:
            found = try_to_load_from_cache(hub_model(name), "config.json", revision=arg, cache_dir=hf_cache_dir())
        except Exception:  # HFValidationError: not a hub id
            return None
        path = Path(found) if isinstance(found, str) else None
    else:
        return None
    return json.loads(path.read_text()) if path is not None and path.is_file() else None


def hf_vision_config(cfg: dict) -> dict:
    """The vision part of a transformers config (a CLIP/SigLIP-style config nests it)."""
    return cfg.get("vision_config") or cfg


def model_strides(name: str, weights: str = "none") -> dict | None:
    """{stage: stride} of encoder `name`: the table's; a timm architecture's from its feature_info
    (built on the meta device: no weights, no memory); an hf- model's from its config's patch size
    (one stage). None where an hf- config is not on this machine. ValueError naming what exists
    for an unknown timm architecture."""
    entry = vision_entry(name)
    if VISION_TABLE[entry].strides is not None:
        return dict(VISION_TABLE[entry].strides)
    if entry == "timm-":
        import timm
        import torch

        arch = hub_model(name)
        if not timm.is_model(arch):
            close = timm.list_models(f"*{arch[:4]}*")[:8]
            raise ValueError(f"timm has no architecture {arch!r} (encoder {name!r})"
                             + (f"; similar: {close}" if close else "") + " (timm.list_models() lists them)")
        with torch.device("meta"):
            net = timm.create_model(arch, pretrained=False)
        return {stage_of_stride(f["reduction"]): 2 ** (stage_of_stride(f["reduction"]) + 1)
                for f in net.feature_info}
    cfg = hf_config(name, weights)
    if cfg is None:
        return None
    p = hf_vision_config(cfg).get("patch_size")
    if p is None:
        raise ValueError(f"{name}: its config.json has no patch_size; not a ViT-style vision or video model")
    s = stage_of_stride(p[0] if isinstance(p, (list, tuple)) else p)
    return {s: 2 ** (s + 1)}

# Autocast choices of the encoders and the decoder: auto picks bf16 where the device has it natively.
AMP_CHOICES = ("auto", "bf16", "fp16", "none")

# Where the embed stages write the stores (dvc.yaml's outs) and train, evaluate and ablate read
# them; the text stores are in its TEXT_STORES folder.
STORES_DIR = "data/embeddings"
TEXT_STORES = "text"


def video_store_key(encoder: str, context: str) -> str:
    """The name of a video store, and its key in params' stores.video: <encoder>_<context>."""
    return f"{encoder}_{context}"


def text_store_path(text_dir, name: str) -> Path:
    """The store of text encoder `name` in a folder of text stores: <name>.zarr."""
    return Path(text_dir) / f"{name}.zarr"


def store_path(root, kind: str, name: str, context: str | None = None) -> Path:
    """A store under `root`: text/<name>.zarr for a text encoder, video_<name>_<context>.zarr
    for a video encoder."""
    if kind == "text":
        return text_store_path(Path(root) / TEXT_STORES, name)
    return Path(root) / f"video_{video_store_key(name, context)}.zarr"


def pair_index(tool: str, action: str) -> int:
    """Index of (action, tool) in PAIRS; ValueError listing the valid pairs otherwise."""
    try:
        return PAIRS.index((action, tool))
    except ValueError:
        raise ValueError(
            f"unknown tool-action pair {tool!r}/{action!r}; valid pairs (action-tool): "
            + ", ".join(PAIR_NAMES)
        ) from None
