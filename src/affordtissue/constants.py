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

# The vision encoder table: name -> the module of encoders/ that builds it, the stage numbers it
# can return (finest first) with their spatial stride, the named weights it takes besides `none`
# and a state-dict file, and the frames of its first temporal patch. config validates params
# against it before any work; encoders.video.load_video_encoder builds from it.
@dataclass(frozen=True)
class VisionSpec:
    module: str
    strides: dict
    weights: tuple = ()
    t0_patch: int = 1


_LITE_STRIDES = {1: 4, 2: 8, 3: 16, 4: 32}
VISION_TABLE = {
    "swin3d_t": VisionSpec("torchvideo", {1: 4, 2: 8, 3: 16, 4: 32}, ("KINETICS400_V1",), t0_patch=2),
    "r3d_18": VisionSpec("torchvideo", {1: 2, 2: 4, 3: 8, 4: 16}, ("KINETICS400_V1",)),
    "pixels": VisionSpec("pixels", {0: 8, 1: 16}),
    **{f"efficientnet_lite{k}": VisionSpec("frame", _LITE_STRIDES, ("imagenet",)) for k in (0, 1, 2)},
}
VISION_ENCODERS = tuple(VISION_TABLE)
VISION_STRIDES = {name: spec.strides for name, spec in VISION_TABLE.items()}
VISION_STAGES = {name: tuple(spec.strides) for name, spec in VISION_TABLE.items()}


def feature_grid(encoder: str, stage: int, px) -> tuple[int, int]:
    """The (h, w) grid of `encoder`'s stage at input `px` (height, width): the padded convolutions
    and patch merges round up; the pixels control's area resize rounds down."""
    s = VISION_STRIDES[encoder][stage]
    if encoder == "pixels":
        return int(px[0]) // s, int(px[1]) // s
    return -(-int(px[0]) // s), -(-int(px[1]) // s)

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
