"""The cached tensors the decoder trains and is scored on, loaded once into memory.

The whole cache is loaded as float32 (it is small: the default's swin3d_t store is 1,248 x
112,896 values, 0.56 GB), so the training loop neither touches the disk nor converts the stored
float16 every step. Loading refuses stores that do not match what the caller expects
(`compat.check`, naming each differing attribute) and damaged or incomplete stores (`stores`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .compat import TEXT_FEATURE_KEYS, VIDEO_FEATURE_KEYS, check, video_expectation
from .samples import SampleIndex, load_index
from .stores import StoreMismatch

log = logging.getLogger(__name__)


@dataclass
class CachedData:
    """Everything the decoder trains and scores on, in memory."""

    index: SampleIndex
    feats: list            # [(N, C_k, h_k, w_k) float32 tensor], finest first
    text_table: torch.Tensor  # (P, D) float32, one row per prompt
    text_rows: np.ndarray  # (N,) prompt row of each sample
    heatmaps: torch.Tensor # (N, h, w) float32 targets at the decoder's output size
    video_attrs: dict
    text_attrs: dict

    @property
    def feat_channels(self) -> list[int]:
        return [int(f.shape[1]) for f in self.feats]

    @property
    def feat_grids(self) -> list[list[int]]:
        return [[int(v) for v in f.shape[-2:]] for f in self.feats]

    def batch(self, rows, device):
        rows_t = torch.as_tensor(rows, dtype=torch.long)
        feats = [f[rows_t].to(device, torch.float32) for f in self.feats]
        text = self.text_table[torch.as_tensor(self.text_rows[rows], dtype=torch.long)].to(device)
        return feats, text, self.heatmaps[rows_t].to(device)


def store_path(root: str | Path, kind: str, name: str, context: str | None = None) -> Path:
    """Where the embed stages write a store: text/<name>.zarr, video_<name>_<context>.zarr."""
    root = Path(root)
    return root / "text" / f"{name}.zarr" if kind == "text" else root / f"video_{name}_{context}.zarr"


def load_cached(samples_path, text_store, video_store, prompt_drop, targets, expect_video: dict,
                expect_text: dict) -> CachedData:
    """Load the decoded index (targets made with `targets`), the video features and the text
    table; refuse stores whose attributes differ from `expect_video` / `expect_text` (the
    decoded store's fingerprint is always expected of the video store)."""
    from .encoders.text import prompt_row
    from .stores import open_text_store, open_video_store

    index = load_index(samples_path, targets)
    fix = "re-run the embed stages with the current params"
    feats, vattrs = open_video_store(video_store)
    check(f"video store {video_store}", vattrs, {**expect_video, "fingerprint": index.attrs["fingerprint"]},
          VIDEO_FEATURE_KEYS, fix, StoreMismatch)
    table, tattrs = open_text_store(text_store)
    check(f"text store {text_store}", tattrs, expect_text, TEXT_FEATURE_KEYS, fix, StoreMismatch)
    drop = tuple(prompt_drop)
    rows = np.array([prompt_row(int(p), drop) for p in index.columns["pair"]], dtype=np.int64)
    log.info("cache: %d samples; video %s %s; text %s %s", len(index), vattrs.get("encoder"),
             [tuple(f.shape[1:]) for f in feats], tattrs.get("encoder"), tuple(table.shape))
    return CachedData(
        index=index, feats=[torch.from_numpy(np.asarray(f, np.float32)) for f in feats],
        text_table=torch.from_numpy(np.asarray(table, np.float32)), text_rows=rows,
        heatmaps=torch.from_numpy(index.heatmaps), video_attrs=vattrs, text_attrs=tattrs,
    )


def load_for_params(params: dict, samples, stores, expect_video: dict | None = None,
                    expect_text: dict | None = None) -> CachedData:
    """The cache a params mapping names (text_encoder.name, vision_encoder.name/context, prompt,
    targets), checked against what params say the stores hold, and against `expect_*` (for
    example a checkpoint's record of the stores it was trained on)."""
    from .config import section

    t_cfg, v_cfg = section(params, "text_encoder"), section(params, "vision_encoder")
    want_video = {**video_expectation(params, v_cfg.name, v_cfg.context), **(expect_video or {})}
    want_text = {"encoder": t_cfg.name, **(expect_text or {})}
    return load_cached(samples, store_path(stores, "text", t_cfg.name),
                       store_path(stores, "video", v_cfg.name, v_cfg.context), section(params, "prompt").drop,
                       section(params, "targets"), want_video, want_text)


def recorded_stores(meta: dict) -> tuple[dict, dict]:
    """The feature attributes of the video and text stores a checkpoint records it trained on."""
    vs, ts = meta.get("video_store") or {}, meta.get("text_store") or {}
    return ({k: vs[k] for k in VIDEO_FEATURE_KEYS if k in vs}, {k: ts[k] for k in TEXT_FEATURE_KEYS if k in ts})


@torch.inference_mode()
def predict_logits(model, data: CachedData, rows, device, batch_size: int = 64) -> torch.Tensor:
    """(n, h, w) float32 logits for the given sample rows, on the CPU."""
    model.eval()
    out = []
    for i in range(0, len(rows), batch_size):
        feats, text, _ = data.batch(rows[i:i + batch_size], device)
        out.append(model(feats, text).float().cpu())
    return torch.cat(out) if out else torch.zeros(0)
