"""The tool-action prompt: the template filled per pair, the drop variants of the prompt
ablations, and each prompt's row in a text store (`prompt_row`)."""

from __future__ import annotations

import re

from affordtissue.constants import PAIRS

# Neutral words that replace a dropped slot (prompt ablations); "act on" keeps both template
# sentences grammatical ("will act on tissue", "will act on the tissue", see build_prompt).
NEUTRAL = {"tool": "instrument", "action": "act on"}
PROMPT_VARIANTS = {"full": (), "no_tool": ("tool",), "no_action": ("action",)}
VARIANT_NAMES = tuple(PROMPT_VARIANTS)


def build_prompt(template: str, surgery: str, tool: str, action: str, drop=()) -> str:
    """The lowercase prompt for one pair; `drop` ("tool"/"action") puts a neutral word there."""
    drop = tuple(drop)
    unknown = sorted(set(drop) - set(NEUTRAL))
    if unknown:
        raise ValueError(f"prompt drop {unknown} not understood; choose from {sorted(NEUTRAL)}")
    words = {"surgery": surgery, "tool": tool, "action": action}
    words.update({k: NEUTRAL[k] for k in drop})
    try:
        text = template.format(**words)
    except (KeyError, IndexError) as e:
        raise ValueError(f"prompt template {template!r} has field {e}; allowed: {{surgery}}, {{tool}}, {{action}}") from None
    text = re.sub(r"\bon on\b", "on", text)  # "act on" + "on the tissue"
    return " ".join(text.lower().split())


def variant_of(drop) -> str:
    """Name in PROMPT_VARIANTS of a drop list (order-insensitive)."""
    want = set(drop)
    for name, d in PROMPT_VARIANTS.items():
        if set(d) == want:
            return name
    raise ValueError(f"prompt drop {sorted(want)} has no stored variant; stored: "
                     + ", ".join(f"{k}={list(v)}" for k, v in PROMPT_VARIANTS.items()))


def prompt_row(pair_index: int, drop=()) -> int:
    """Row of the text store for pair `pair_index` (constants.PAIRS order) and a drop variant."""
    if not 0 <= int(pair_index) < len(PAIRS):
        raise ValueError(f"pair index {pair_index} out of range [0, {len(PAIRS)})")
    return VARIANT_NAMES.index(variant_of(drop)) * len(PAIRS) + int(pair_index)


def all_prompts(template: str, surgery: str) -> tuple[list[str], list[str]]:
    """(prompts, keys) for every variant x pair, in prompt_row order; keys "<action>-<tool>|<variant>"."""
    prompts, keys = [], []
    for variant, drop in PROMPT_VARIANTS.items():
        for action, tool in PAIRS:
            prompts.append(build_prompt(template, surgery, tool, action, drop))
            keys.append(f"{action}-{tool}|{variant}")
    return prompts, keys
