"""The tool-action vocabulary of the AffordTissue paper (Table 1)."""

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

# Vision encoders (encoders/video.py implements each): video networks, per-frame image networks,
# and the pixels control.
VISION_ENCODERS = ("swin3d_t", "r3d_18", "pixels", "efficientnet_lite0", "efficientnet_lite1", "efficientnet_lite2")


def pair_index(tool: str, action: str) -> int:
    """Index of (action, tool) in PAIRS; ValueError listing the valid pairs otherwise."""
    try:
        return PAIRS.index((action, tool))
    except ValueError:
        raise ValueError(
            f"unknown tool-action pair {tool!r}/{action!r}; valid pairs (action-tool): "
            + ", ".join(PAIR_NAMES)
        ) from None
