"""The cached tensors the decoder trains and is scored on: in memory, or streamed from the store.

When the float32 cache of the whole video store and its heatmap targets fits the memory budget
(params `cache.memory_budget_mb`), it is loaded once as float32 (`CachedData`), so the training loop neither touches the disk
nor converts the stored float16 every step. Otherwise `StreamedData` streams it: a background
reader thread reads whole shards (zarr decompresses outside the GIL) at most
`cache.prefetch_shards` ahead of the consumer, which gathers float16 batches from the shards it
holds and converts them per batch; heatmap targets are made per batch from the polygons
(`samples.batch_heatmaps`, bit for bit the precomputed ones), so memory does not grow with N.
Training visits the shards in a seeded shuffled order and shuffles rows within windows of
`cache.window_shards` shards (deterministic, but another order than in memory); scoring streams in
row order with the same batches, so it gives exactly the in-memory metrics.

Both expose the same interface to train/scoring: `index`, `text_table`, `text_rows`,
`feat_channels`, `feat_grids`, `target_size`, `targets(rows)`, `epoch_order(rows, generator)`
and `batches(rows, batch_size, device)`.

Loading refuses stores that do not match what the caller expects (`compat.check`, naming each
differing attribute) and damaged or incomplete stores (`stores`: every file's checksum is checked
once, before anything is read). A streamed shard whose file changed after that check (size or
mtime, then its sha256) or that does not decode is a StoreDamaged naming the file and rows.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from affordtissue.constants import store_path
from affordtissue.data.compat import (
    TEXT_FEATURE_KEYS,
    VIDEO_FEATURE_KEYS,
    check,
    video_expectation,
)
from affordtissue.data.samples import SampleIndex, batch_heatmaps, load_index
from affordtissue.data.stores import StoreMismatch
from affordtissue.io.heap import release_freed
from affordtissue.io.prefetch import Prefetch

log = logging.getLogger(__name__)


@dataclass
class _Cache:
    """What the in-memory and the streamed cache share: the index, the text table and each
    sample's prompt row, the stores' attributes, and feat_channels / feat_grids of the feature
    stages (`stage_arrays`: tensors or zarr arrays of (N, C, h, w), finest first)."""

    index: SampleIndex
    text_table: torch.Tensor  # (P, D) float32, one row per prompt
    text_rows: np.ndarray  # (N,) prompt row of each sample
    video_attrs: dict
    text_attrs: dict

    @property
    def feat_channels(self) -> list[int]:
        return [int(a.shape[1]) for a in self.stage_arrays]

    @property
    def feat_grids(self) -> list[list[int]]:
        return [[int(v) for v in a.shape[-2:]] for a in self.stage_arrays]


@dataclass
class CachedData(_Cache):
    """Everything the decoder trains and scores on, in memory."""

    feats: list            # [(N, C_k, h_k, w_k) float32 tensor], finest first
    heatmaps: torch.Tensor # (N, h, w) float32 targets at the decoder's output size

    streamed = False

    @property
    def stage_arrays(self) -> list:
        return self.feats

    @property
    def target_size(self) -> tuple[int, int]:
        return tuple(int(v) for v in self.heatmaps.shape[1:])

    def targets(self, rows) -> torch.Tensor:
        return self.heatmaps[torch.as_tensor(rows, dtype=torch.long)]

    def batch(self, rows, device):
        rows_t = torch.as_tensor(rows, dtype=torch.long)
        feats = [f[rows_t].to(device, torch.float32) for f in self.feats]
        text = self.text_table[torch.as_tensor(self.text_rows[rows], dtype=torch.long)].to(device)
        return feats, text, self.heatmaps[rows_t].to(device)

    def epoch_order(self, rows: np.ndarray, gen: torch.Generator) -> np.ndarray:
        """A training epoch's sample order: a seeded permutation of `rows`."""
        return rows[torch.randperm(len(rows), generator=gen).numpy()]

    def batches(self, rows, batch_size: int, device):
        """(feats, text, targets) of rows[i:i + batch_size], in order."""
        for i in range(0, len(rows), batch_size):
            yield self.batch(rows[i:i + batch_size], device)


@dataclass
class StreamedData(_Cache):
    """The cache of a store too large for the memory budget: the index (without heatmaps), the
    text table, and the verified store's arrays, read shard by shard (module docstring)."""

    arrays: list           # [zarr array (N, C_k, h_k, w_k) float16], finest first
    store: Path
    files: list            # per array, per block: (shard file relative to the store, (size, mtime_ns) or None)
    window_shards: int
    prefetch_shards: int

    streamed = True

    @property
    def stage_arrays(self) -> list:
        return self.arrays

    @property
    def target_size(self) -> tuple[int, int]:
        return tuple(int(v) for v in self.index.attrs["targets"]["px"])

    @property
    def shard_rows(self) -> int:
        a = self.arrays[0]
        return int((a.shards or a.chunks)[0])

    def targets(self, rows) -> torch.Tensor:
        return torch.from_numpy(batch_heatmaps(self.index, rows))

    def _check_file(self, k: int, block: int) -> None:
        """StoreDamaged when shard `block` of array `k` changed since the store was verified."""
        from affordtissue.data.stores import (
            CHECKSUMS,
            Damage,
            _damaged,
            file_digest,
            file_problem,
        )

        rel, seen = self.files[k][block]
        try:
            st = os.stat(self.store / rel)
            now = (st.st_size, st.st_mtime_ns)
        except FileNotFoundError:
            now = None
        if now == seen:
            return
        problem = file_problem(self.video_attrs[CHECKSUMS][rel], file_digest(self.store / rel))
        if problem:
            start = block * self.shard_rows
            stop = min(start + self.shard_rows, int(self.arrays[k].shape[0]))
            raise _damaged("video", self.store, [Damage(rel.split("/", 1)[0], rel, problem + " (found while streaming)",
                                                        start, stop)], self.video_attrs)

    def read_shard(self, block: int) -> list[np.ndarray]:
        """Rows of shard `block` of every array, float16: one whole-shard read per array, then a
        check that its file is still the one verified (a changed one is re-hashed)."""
        from affordtissue.data.stores import Damage, _damaged

        start = block * self.shard_rows
        out = []
        for k, a in enumerate(self.arrays):
            stop = min(start + self.shard_rows, int(a.shape[0]))
            try:
                out.append(np.asarray(a[start:stop], np.float16))
            except Exception as err:  # noqa: BLE001 - a shard that does not decode
                self._check_file(k, block)
                rel = self.files[k][block][0]
                raise _damaged("video", self.store, [Damage(rel.split("/", 1)[0], rel,
                                                            f"is unreadable ({err}) (found while streaming)",
                                                            start, stop)], self.video_attrs) from err
            self._check_file(k, block)
        return out

    def epoch_order(self, rows: np.ndarray, gen: torch.Generator) -> np.ndarray:
        """A training epoch's sample order: the shards holding `rows` in a seeded shuffled order,
        rows shuffled within each window of `window_shards` consecutive shards of that order."""
        rows = np.asarray(rows, np.int64)
        shard_of = rows // self.shard_rows
        shards = np.unique(shard_of)
        shards = shards[torch.randperm(len(shards), generator=gen).numpy()]
        out = []
        for i in range(0, len(shards), self.window_shards):
            mine = rows[np.isin(shard_of, shards[i:i + self.window_shards])]
            out.append(mine[torch.randperm(len(mine), generator=gen).numpy()])
        return np.concatenate(out) if out else rows[:0]

    def batches(self, rows, batch_size: int, device):
        """(feats, text, targets) of rows[i:i + batch_size], in order, with the shards they need
        read ahead by a background thread and dropped once no later row needs them."""
        rows = np.asarray(rows, np.int64)
        sr = self.shard_rows
        shard_of = rows // sr
        blocks, first = np.unique(shard_of, return_index=True)
        seq = blocks[np.argsort(first)]
        last = {int(b): int(len(shard_of) - 1 - np.argmax(shard_of[::-1] == b)) for b in blocks}
        shards = ((int(b), self.read_shard(int(b))) for b in seq)  # read on the prefetch thread
        held: dict[int, list[np.ndarray]] = {}
        with Prefetch(shards, self.prefetch_shards, "affordtissue-shard-reader") as reader:
            ahead = iter(reader)
            for i in range(0, len(rows), batch_size):
                chunk, where = rows[i:i + batch_size], shard_of[i:i + batch_size]
                for b in np.unique(where):
                    while int(b) not in held:
                        got, block = next(ahead)
                        held[got] = block
                feats = []
                for k, a in enumerate(self.arrays):
                    out = np.empty((len(chunk), *a.shape[1:]), np.float16)
                    for b in np.unique(where):
                        sel = where == b
                        out[sel] = held[int(b)][k][chunk[sel] - int(b) * sr]
                    feats.append(torch.from_numpy(out).to(device, torch.float32))
                text = self.text_table[torch.as_tensor(self.text_rows[chunk], dtype=torch.long)].to(device)
                target = self.targets(chunk).to(device)
                end = i + len(chunk) - 1
                done = [b for b in held if last[b] <= end]
                for b in done:
                    del held[b]
                if done:
                    release_freed()  # the dropped shards' buffers, back to the OS (heap.py)
                yield feats, text, target


def cache_bytes(n: int, shapes, target_size) -> int:
    """Bytes of the in-memory cache: n rows of float32 features of every stage and a float32 heatmap."""
    per_row = sum(int(np.prod(s)) for s in shapes) + int(np.prod(target_size))
    return int(n) * per_row * 4


def _file_stats(root: Path) -> dict:
    """{file relative to `root`: (size, mtime_ns)} of every file of a store folder."""
    out = {}
    if root.is_dir():
        for p in root.rglob("*"):
            if p.is_file():
                st = p.stat()
                out[p.relative_to(root).as_posix()] = (st.st_size, st.st_mtime_ns)
    return out


def load_cached(samples_path, text_store, video_store, prompt_drop, targets, expect_video: dict,
                expect_text: dict, cache_cfg) -> CachedData | StreamedData:
    """Load the decoded index (targets made with `targets`), the video features and the text
    table; refuse stores whose attributes differ from `expect_video` / `expect_text` (the
    decoded store's fingerprint is always expected of the video store). In memory when the
    float32 cache fits `cache_cfg.memory_budget_mb` (a config.CacheConfig), else streamed."""
    from affordtissue.data.prompts import prompt_row
    from affordtissue.data.stores import (
        open_text_store,
        open_video_arrays,
        read_video_arrays,
    )

    fix = "re-run the embed stages with the current params"
    video_store = Path(video_store)
    if not Path(samples_path).exists():
        load_index(samples_path, targets)  # the named FileNotFoundError
    # What a later change of a file is detected against: taken before the files are verified, so a
    # change during or after the check differs from it (StreamedData re-hashes such a file).
    seen = _file_stats(video_store)
    arrays, vattrs = open_video_arrays(video_store)  # verified (every file's checksum), not read
    n = int(arrays[0].shape[0])
    need = cache_bytes(n, [a.shape[1:] for a in arrays], targets.px)
    streamed = need > int(cache_cfg.memory_budget_mb * 2**20)
    index = load_index(samples_path, targets, heatmaps=not streamed)
    check(f"video store {video_store}", vattrs, {**expect_video, "fingerprint": index.attrs["fingerprint"]},
          VIDEO_FEATURE_KEYS, fix, StoreMismatch)
    table, tattrs = open_text_store(text_store)
    check(f"text store {text_store}", tattrs, expect_text, TEXT_FEATURE_KEYS, fix, StoreMismatch)
    drop = tuple(prompt_drop)
    rows = np.array([prompt_row(int(p), drop) for p in index.columns["pair"]], dtype=np.int64)
    log.info("cache: %d samples; video %s %s; text %s %s; float32 cache %.0f MB %s budget %.0f MB: %s",
             len(index), vattrs.get("encoder"), [tuple(a.shape[1:]) for a in arrays], tattrs.get("encoder"),
             tuple(table.shape), need / 2**20, ">" if streamed else "<=", cache_cfg.memory_budget_mb,
             "streamed from the store" if streamed else "in memory")
    text_table = torch.from_numpy(np.asarray(table, np.float32))
    if not streamed:
        feats = read_video_arrays(arrays)
        return CachedData(
            index=index, feats=[torch.from_numpy(np.asarray(f, np.float32)) for f in feats],
            text_table=text_table, text_rows=rows,
            heatmaps=torch.from_numpy(index.heatmaps), video_attrs=vattrs, text_attrs=tattrs,
        )
    from affordtissue.data.stores import block_files

    files = [[(rel, seen.get(rel)) for rel in block_files(a, a.basename)[1:]] for a in arrays]
    return StreamedData(index=index, arrays=arrays, text_table=text_table, text_rows=rows, video_attrs=vattrs,
                        text_attrs=tattrs, store=video_store, files=files, window_shards=cache_cfg.window_shards,
                        prefetch_shards=cache_cfg.prefetch_shards)


def load_cache(samples, stores, *, text_encoder, vision_encoder, clip, prompt, targets, cache, decoded: dict,
               expect_video: dict | None = None, expect_text: dict | None = None) -> CachedData:
    """The cache the params sections name (text_encoder.name, vision_encoder.name/context,
    prompt, targets; `config.cache_sections(params)` picks them), checked against what they say
    the stores hold, against `expect_*` (for example a checkpoint's record of the stores it was
    trained on), and the decoded samples against `decoded` (the sections decode reads, by name)."""
    from_params = video_expectation(vision_encoder, clip, vision_encoder.name, vision_encoder.context)
    want_video = {**from_params, **(expect_video or {})}
    want_text = {"encoder": text_encoder.name, **(expect_text or {})}
    video = store_path(stores, "video", vision_encoder.name, vision_encoder.context)
    data = load_cached(samples, store_path(stores, "text", text_encoder.name), video, prompt.drop,
                       targets, want_video, want_text, cache)
    if "weights_sha256" in from_params:  # also when a checkpoint's record set the expectation
        check(f"video store {video}", data.video_attrs, {"weights_sha256": from_params["weights_sha256"]},
              fix=f"the weights file of vision_encoder.weights.{vision_encoder.name} changed since the store was "
                  f"built: re-run the embed_video stage", error=StoreMismatch)
    check_samples_params(data.index, decoded)
    return data


def check_samples_params(index: SampleIndex, decoded: dict) -> None:
    """StoreMismatch naming every dotted params key the decoded samples were made with
    otherwise (the sections the decode stage records in the store's `params` attribute, compared
    with `decoded`: {section name: typed section})."""
    from dataclasses import asdict

    recorded = index.attrs.get("params") or {}
    stored, expected = {}, {}
    for name in sorted(recorded):
        if name not in decoded:
            raise StoreMismatch(f"decoded samples {index.path} record params section {name!r}, which this run "
                                f"does not compare (re-run the decode stage)")
        for key, value in asdict(decoded[name]).items():
            expected[f"{name}.{key}"] = value
        for key, value in recorded[name].items():
            stored[f"{name}.{key}"] = value
    check(f"decoded samples {index.path}", stored, expected, fix="re-run the decode stage", error=StoreMismatch)


def recorded_stores(meta: dict) -> tuple[dict, dict]:
    """The feature attributes of the video and text stores a checkpoint records it trained on."""
    vs, ts = meta.get("video_store") or {}, meta.get("text_store") or {}
    return ({k: vs[k] for k in VIDEO_FEATURE_KEYS if k in vs}, {k: ts[k] for k in TEXT_FEATURE_KEYS if k in ts})


@torch.inference_mode()
def predict_logits(model, data: CachedData | StreamedData, rows, device, batch_size: int = 64) -> torch.Tensor:
    """(n, h, w) float32 logits for the given sample rows, on the CPU."""
    model.eval()
    out = []
    for feats, text, _ in data.batches(rows, batch_size, device):
        out.append(model(feats, text).float().cpu())
    return torch.cat(out) if out else torch.zeros(0)
