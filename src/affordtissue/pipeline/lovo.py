"""`affordtissue lovo`: leave-one-video-out evaluation on CholecT50 (or any source the import stage reads).

With only a few real videos (the development set has three), one fixed train/val/test split says
little: LOVO holds each video out in turn, trains on the others and scores the held-out one. The
split unit is the video (CholecT50's case), never the clip. One command from a fresh clone:

    affordtissue lovo --labels <labels> --frames-root <videos> --preset cholect50 \
        --seeds 0 1 2 --work data/lovo --out reports/lovo

(`--labels` and `--frames-root` set `data.input` and `data.root`; any source the import stage
reads works the same way, e.g. `--preset '' -S data.source=affordtissue -S data.input=<index.csv>
--frames-root <root>`.) What it does, with the pipeline's own functions (no re-implementation):

1. import the source once (`ingest.read_source`, the import stage's reader and params) into
   `<work>/import/manifest.csv`;
2. decode and embed every video once for all folds: `<work>/import/roles.csv` holds each event
   twice, in the role of a training event (split `train`: its drawn target frames and augmented
   views) and of a test event (split `test`, event and case id + `#test`, as a case lies in one
   split of a manifest: the evaluation frames), decoded
   into `<work>/samples.h5` (`decode.decode_manifest`) and embedded into `<work>/embeddings`
   (`embed.embed_text_stores`, `embed.embed_video_store`). A role's samples are those the
   event's own split gives it, so a fold sees the samples a per-fold decode would make;
3. per fold (held-out video V, sorted by id) only rows are selected (`fold_splits`): V's
   test-role rows are `test`, every other video's training-role rows `train`, the rest unused
   (no validation split: with three videos one more held-out video would leave one to train on;
   `train.select_metric` must then be `last` or `loss`, the latter falling back to the training
   loss). For each seed the decoder is trained (`train.train_decoder`, `train.seed` = the seed)
   and scores the test split (`scoring.evaluate_model`); the per-pair prior and the centre prior
   are built from the fold's training rows (`baselines.pair_prior`, `baselines.centre_prior`)
   and scored on the same held-out frames with the same metrics (`metrics.score_frames`);
4. pool: per seed the held-out frames of every fold scored together (each frame by the model of
   the fold that held its video out), and the mean and sd over seeds, with 95% intervals from a
   bootstrap over the held-out events and paired verdicts against the priors (`event_intervals`).

With two or more `lovo.recipes` each outer fold also runs inner folds on its own training videos
to pick a recipe (nested selection, `evaluate_lovo`); concurrent-action events (train role only)
enter a fold's training rows when its recipe's `importer.concurrent` is on.

Outputs: `<out>/lovo.json` (per fold and pooled: the model per seed and its mean and sd, the two
priors; the params it ran with and the folds' train/test videos), `<out>/lovo.md` (the tables),
`<out>/timings.json` (wall-clock seconds, the one file that differs between identical runs).
The metrics file and the report are deterministic: the same params and seeds give the same bytes.

Params: `params.yaml`, then the preset (`presets/<name>.yaml`, checked like `exp-preset`), then
`-S key=value` overrides, then `--labels` (data.input) and `--frames-root` (data.root). The decoded store and the
embeddings stay in `<work>` (a current video store is verified and kept on a re-run); a fold's
results are kept in `<work>/<V>/fold.json` under a key of everything they depend on (`fold_key`),
and when every fold is kept nothing is decoded or embedded.

Why one module: the leave-one-video-out protocol (roles, folds, priors, pooling, its report) is
one command's logic, and none of its pieces is used elsewhere.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from pathlib import Path

import numpy as np
import yaml

from affordtissue import package_sources, sources_digest
from affordtissue.config import (
    ConfigError,
    LossConfig,
    apply_overrides,
    cache_sections,
    device_of,
    load_params,
)
from affordtissue.constants import SPLITS, TEXT_STORES, store_path
from affordtissue.io.atomic import write_json, write_text
from affordtissue.pipeline.ablate import aggregate

log = logging.getLogger(__name__)

METRICS = ("pck@0.1", "pck@0.05", "assd", "hd", "dice", "empty")
LOWER_IS_BETTER = {"assd", "hd", "empty"}
PRIORS = ("pair_prior", "centre_prior")
TEST_ROLE = "#test"  # suffix of an event's and a case's id in the test role (roles manifest)


# ----------------------------------------------------------------------------- params and folds


def lovo_params(params_path, preset: str | None, sets, source_input=None, root=None) -> dict:
    """params.yaml, then the preset's overrides, then `-S` items, then data.input = source_input
    and data.root = root where given."""
    from affordtissue.pipeline.exp_preset import load_preset

    params = load_params(params_path)
    over: dict = {}
    if preset:
        path, doc = load_preset(preset, Path(params_path).parent)
        over.update(doc)
    for item in sets or ():
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"-S {item!r}: expected key=value")
        over[key.lstrip("+")] = yaml.safe_load(value)
    if source_input is not None:
        over["data.input"] = str(source_input)
    if root is not None:
        over["data.root"] = str(root)
    params = apply_overrides(params, over)
    sel = params.train.select_metric
    if sel not in ("last", "loss"):
        raise ConfigError(f"train.select_metric {sel!r}: LOVO folds have no validation split; use last or loss")
    return params


def roles_manifest(events, path) -> list[Path]:
    """Write every event twice: as a training event (its ids) and as a test event (event and
    case id + TEST_ROLE). The events' tracks and tips go into `roles_tracks.npz` and
    `roles_tips.npz` beside it, keyed by the roles' event ids (an .npz member is named by its
    event's id); returns those files."""
    from affordtissue.data.manifest import load_tips, load_track, write_manifest
    from affordtissue.io.atomic import save_npz

    path = Path(path)
    train = [dataclasses.replace(e, split="train") for e in events]
    test = [dataclasses.replace(e, split="test", event_id=e.event_id + TEST_ROLE, case_id=e.case_id + TEST_ROLE)
            for e in events if e.kind == "onset"]  # concurrent events are training data only
    side = []
    for name, load in (("track", load_track), ("tips", load_tips)):
        arrays = {}
        for e in events:
            if getattr(e, name):
                a = load(e)
                arrays[e.event_id] = a
                if e.kind == "onset":
                    arrays[e.event_id + TEST_ROLE] = a
        if arrays:
            side.append(path.parent / f"roles_{'tracks' if name == 'track' else 'tips'}.npz")
            save_npz(side[-1], arrays)
            train = [dataclasses.replace(r, **{name: str(side[-1])}) if getattr(r, name) else r for r in train]
            test = [dataclasses.replace(r, **{name: str(side[-1])}) if getattr(r, name) else r for r in test]
    write_manifest(train + test, path)
    return side


def own_cases(index) -> np.ndarray:
    """Each row's video (case id without the test role's suffix)."""
    return np.array([c.removesuffix(TEST_ROLE) for c in index.columns["case_id"].astype(str)])


def fold_splits(index, held_out: str, train_videos=None, concurrent: bool = True) -> np.ndarray:
    """The split of each row of the roles store in the fold that holds `held_out` out: its
    test-role rows `test`, the training-role rows of `train_videos` (default: every other video)
    `train` (less the concurrent samples unless `concurrent`), every other row ''."""
    from affordtissue.evaluation.metrics import concurrent_rows

    test_role = np.char.endswith(index.columns["case_id"].astype(str), TEST_ROLE)
    case = own_cases(index)
    held = case == held_out
    trains = ~held if train_videos is None else np.isin(case, list(train_videos)) & ~held
    if not concurrent:
        trains &= ~concurrent_rows(index)
    out = np.full(len(test_role), "", dtype="<U5")
    out[test_role & held] = "test"
    out[~test_role & trains] = "train"
    return out


def fold_view(data, held_out: str, train_videos=None, concurrent: bool = True):
    """The cache `data` of the roles store as the fold holding `held_out` out sees it: the same
    features, the split column replaced by `fold_splits` and the case ids by the videos'."""
    cols = {**data.index.columns, "split": fold_splits(data.index, held_out, train_videos, concurrent),
            "case_id": own_cases(data.index)}
    return dataclasses.replace(data, index=dataclasses.replace(data.index, columns=cols))


def fold_key(params: dict, seeds, manifest, videos=(), held_out: str = "") -> str:
    """What a fold's results depend on: the params, the seeds, the held-out video, the bytes of
    the roles manifest (a path, or a list of paths: with its tracks and tips files), every source file of the package (an over-approximation of the modules a fold
    runs, so an edit anywhere reruns it) and the files of its videos (name, size, mtime: new or
    changed frames rerun it)."""
    import hashlib

    h = hashlib.sha256(json.dumps({"params": params, "seeds": [int(s) for s in seeds], "held_out": held_out},
                                  sort_keys=True, default=str).encode())
    for m in [manifest] if isinstance(manifest, (str, Path)) else manifest:
        h.update(Path(m).read_bytes())
    h.update(sources_digest(package_sources()).encode())
    for video in sorted({str(v) for v in videos}):
        path = Path(video)
        files = sorted(p for p in path.iterdir() if p.is_file()) if path.is_dir() else [path]
        for f in files:
            st = f.stat()
            h.update(f"{f}\0{st.st_size}\0{st.st_mtime_ns}\0".encode())
    return h.hexdigest()[:16]


def _read_fold(path: Path, key: str):
    """A finished fold's saved results when they were made with `key`, else None (it reruns)."""
    if not path.exists():
        return None
    try:
        saved = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        log.warning("lovo: %s is unreadable (%s); the fold reruns", path, e)
        return None
    if not isinstance(saved, dict) or saved.get("key") != key or not {"doc", "records", "timings"} <= set(saved):
        log.info("lovo: %s was made with other params, seeds, manifest, code or frames; the fold reruns", path)
        return None
    return saved


# ----------------------------------------------------------------------------- one fold


def tool_now_maps(index, test, positions: dict, pair_maps: np.ndarray, sigma_frac, size,
                  on_disk: dict | None = None) -> tuple[np.ndarray, int]:
    """The "where the tool is now" prior on the `test` rows: a Gaussian (the centre prior's sigma)
    at the centre of the acting instrument's labelled tip box on the last context frame where
    that instrument is labelled (any verb); the pair prior where no context frame has it.
    `positions`: `cholect50.tool_positions`; `on_disk`: {video: sorted frame numbers on disk}, for
    a sparse folder where a context frame shows the last earlier frame on disk (its labels are
    that frame's). Returns (maps, rows that fell back to the pair prior)."""
    import bisect

    from affordtissue.evaluation.baselines import centre_prior

    h, w = (int(v) for v in size)
    out = np.empty((len(test), h, w), np.float32)
    fallback = 0
    cases = own_cases(index)
    for k, row in enumerate(test):
        video = cases[row]
        where = positions.get(video, {}).get(str(index.columns["tool"][row]), {})
        disk = (on_disk or {}).get(video)

        def shown(f: int, disk=disk) -> int:
            i = bisect.bisect_right(disk, f) if disk else 0
            return disk[i - 1] if disk and i else f

        frame = next((g for g in (shown(int(f)) for f in index.frame_indices[row][::-1]) if g in where), None)
        if frame is None:
            out[k] = pair_maps[int(index.columns["pair"][row])]
            fallback += 1
        else:
            out[k] = centre_prior(h, w, sigma_frac, at=where[frame])
    return out, fallback


def _priors(index, rule, size, positions=None, on_disk=None):
    """(name -> per-frame records) of the priors on the test rows: the baselines stage's own
    (`baselines.prior_maps`, built from the onset training rows, never the concurrent ones, so
    every recipe is compared with the same priors); with `positions` (CholecT50 labels) also
    `tool_now` (`tool_now_maps`, on the same rows), and its fallback count."""
    from affordtissue.evaluation.baselines import prior_maps, score_maps, score_rows

    maps = prior_maps(index, size, split="test")
    _, out = score_maps(index, maps, rule)
    fallback = None
    if positions is not None:
        now, fallback = tool_now_maps(index, maps.test, positions, maps.pair, maps.sigma_frac, size, on_disk)
        out["tool_now"] = score_rows(index, maps.test, now, rule)[1]
    return out, fallback


def embed_roles(params: dict, manifest, work: Path, device):
    """Decode the roles manifest into `<work>/samples.h5` and embed it into `<work>/embeddings`,
    once for every fold; (the loaded cache, timings)."""
    from affordtissue.data.cache import load_cache
    from affordtissue.pipeline.decode import decode_manifest
    from affordtissue.pipeline.embed import embed_text_stores, embed_video_store

    timings = {}
    samples, stores = work / "samples.h5", work / "embeddings"
    t = time.perf_counter()
    decode_manifest(manifest, samples, params, root=params.data.root, own_files=True)
    timings["decode_s"] = round(time.perf_counter() - t, 2)
    t = time.perf_counter()
    embed_text_stores(params, stores / TEXT_STORES)
    v, clip = params.vision_encoder, params.clip
    embed_video_store(samples, store_path(stores, "video", v.name, v.context), name=v.name,
                      weights=v.weights_for(v.name), stages=v.stages_for(v.name), seed=v.seed,
                      context=v.context, batch_size=v.batch_size, amp=v.amp, clip_cfg=clip, device=device)
    timings["embed_s"] = round(time.perf_counter() - t, 2)
    return load_cache(samples, stores, **cache_sections(params)), timings


def _counts(index) -> dict:
    """Samples (views included) and events of each split of a fold."""
    split, events = index.columns["split"], index.columns["event_id"]
    return {"samples": {s: int((split == s).sum()) for s in SPLITS},
            "events": {s: len(set(events[split == s])) for s in SPLITS}}


def _own_ids(records: list[dict]) -> list[dict]:
    """Records with the test role's suffix taken off their sample and event ids (the event's own)."""
    for r in records:
        event, sep, rest = r["sample_id"].partition("@")
        r["sample_id"] = event.removesuffix(TEST_ROLE) + sep + rest
        if "event_id" in r:
            r["event_id"] = r["event_id"].removesuffix(TEST_ROLE)
    return records


def run_fold(params: dict, roles_data, held_out: str, seeds, device, train_videos=None, positions=None,
             priors: bool = True, on_disk=None) -> tuple[dict, dict, dict]:
    """Train every seed and score one fold on its rows of the roles cache (`fold_view`): trained
    on `train_videos` (default: every other video), concurrent samples as
    params.importer.concurrent says; with `priors`, the priors scored on the same frames.

    Returns (fold document, {"model": {seed: records}, "pair_prior": records, ...}, timings)."""
    from affordtissue.data.regions import RegionRule
    from affordtissue.evaluation.metrics import concurrent_rows, summarize
    from affordtissue.evaluation.scoring import evaluate_model
    from affordtissue.pipeline.train import train_decoder

    timings = {}
    data = fold_view(roles_data, held_out, train_videos, params.importer.concurrent)
    index, rule = data.index, RegionRule.from_config(params.eval)
    counts = _counts(index)
    # The split is the video: no held-out video's row may be a training row (checked, not assumed).
    train_cases = sorted(str(c) for c in set(index.columns["case_id"][index.select("train")]))
    test_cases = sorted(str(c) for c in set(index.columns["case_id"][index.select("test")]))
    if set(train_cases) & set(test_cases) or test_cases != [held_out] or not train_cases:
        raise RuntimeError(f"{index.path}: fold {held_out} split leaks (train {train_cases}, test {test_cases})")
    if not params.importer.concurrent and concurrent_rows(index)[index.select("train")].any():
        raise RuntimeError(f"{index.path}: fold {held_out} trains on concurrent samples with importer.concurrent off")

    eval_cfg = params.eval
    records, per_seed, timings["train_s"] = {"model": {}}, {}, {}
    for s in seeds:
        p = apply_overrides(params, {"train.seed": int(s)})
        t = time.perf_counter()
        model, model_args, history = train_decoder(data, p.decoder, p.model, p.loss,
                                                   p.train, device)
        timings["train_s"][str(s)] = round(time.perf_counter() - t, 2)
        summary, recs, _, _ = evaluate_model(model, data, device, rule, eval_cfg.batch_size, split="test")
        per_seed[str(s)] = summary
        records["model"][str(s)] = _own_ids(recs)
        o = summary["overall"]
        log.info("fold %s seed %d: pck@0.1 %.3f pck@0.05 %.3f assd %.1f hd %.1f dice %.3f (%.1f s)",
                 ",".join(test_cases), s, o["pck@0.1"], o["pck@0.05"], o["assd"], o["hd"], o["dice"],
                 timings["train_s"][str(s)])
    prior_recs, fallback = {}, None
    if priors:
        got, fallback = _priors(index, rule, params.targets.px, positions, on_disk)
        prior_recs = {name: _own_ids(r) for name, r in got.items()}
    records.update(prior_recs)
    for name, r in prior_recs.items():
        o = summarize(r, [x["pair"] for x in r])["overall"]
        log.info("fold %s %s: pck@0.1 %.3f pck@0.05 %.3f assd %.1f hd %.1f dice %.3f", ",".join(test_cases), name,
                 o["pck@0.1"], o["pck@0.05"], o["assd"], o["hd"], o["dice"])
    train_rows = index.select("train")
    doc = {
        "train_videos": train_cases, "test_video": test_cases,
        "samples": {k: int(n) for k, n in counts["samples"].items()},
        "concurrent_samples": int(concurrent_rows(index)[train_rows].sum()),
        "events": {k: int(n) for k, n in counts["events"].items()},
        "model": {"seeds": per_seed, **aggregate(per_seed)},
        **{name: summarize(r, [x["pair"] for x in r]) for name, r in prior_recs.items()},
    }
    if fallback is not None:
        doc["tool_now_fallback"] = int(fallback)
    doc.update(event_intervals(records, seeds))
    return doc, _plain(records), timings


def _plain(obj):
    """numpy scalars as Python numbers (the per-frame records are saved as JSON)."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj.item() if isinstance(obj, np.generic) else obj


# ----------------------------------------------------------------------------- pooling and report


# The verdicts: the model against each prior on one metric, by a paired bootstrap over events.
PAIRED = {"pair_prior": "pck@0.1", "centre_prior": "assd", "tool_now": "pck@0.1"}


def event_intervals(records: dict, seeds) -> dict:
    """{"intervals": {scorer: {metric: bootstrap_mean}}, "paired": {prior: {metric: paired_bootstrap}}}
    over the events of `records` ({"model": {seed: records}, prior: records}); the model's
    per-frame value is its mean over the seeds (`intervals.seed_mean_records`)."""
    from affordtissue.evaluation.intervals import bootstrap_mean, paired_bootstrap, seed_mean_records

    out: dict = {"intervals": {}, "paired": {}}
    model = {m: seed_mean_records({str(s): records["model"][str(s)] for s in seeds}, m) for m in ("pck@0.1", "assd")}
    out["intervals"]["model"] = {m: bootstrap_mean(model[m], m) for m in model}
    for name, recs in records.items():
        if name == "model":
            continue
        out["intervals"][name] = {m: bootstrap_mean(recs, m) for m in model}
        m = PAIRED[name]
        out["paired"][name] = {m: paired_bootstrap(model[m], recs, m)}
    return out


def pooled(fold_records: list[dict], seeds) -> dict:
    """Every fold's held-out frames scored together: the model per seed (and mean, sd), the
    priors, and the event-bootstrap intervals and paired verdicts (`event_intervals`)."""
    from affordtissue.evaluation.metrics import summarize

    out = {}
    per_seed = {}
    merged: dict = {"model": {}}
    for s in seeds:
        recs = [r for fr in fold_records for r in fr["model"][str(s)]]
        merged["model"][str(s)] = recs
        per_seed[str(s)] = summarize(recs, [r["pair"] for r in recs])
    out["model"] = {"seeds": per_seed, **aggregate(per_seed)}
    for name in [n for n in fold_records[0] if n != "model"]:
        recs = [r for fr in fold_records for r in fr[name]]
        merged[name] = recs
        out[name] = summarize(recs, [r["pair"] for r in recs])
    out.update(event_intervals(merged, seeds))
    return out


def _cell(m: str, mean, sd=None) -> str:
    if mean is None:
        return "-"
    f = "{:.3f}" if m not in ("assd", "hd") else "{:.1f}"
    return f.format(mean) + (f" ± {f.format(sd)}" if sd is not None else "")


def verdict(block: dict) -> list[str]:
    """The questions, each by a paired bootstrap over the block's events (model minus prior; the
    seed sd beside): PCK@0.1 above the per-pair prior (and the tool-now prior where there is
    one), ASSD below the centre prior."""
    from affordtissue.evaluation.intervals import interval_text

    mean, sd = block["model"]["mean"], block["model"]["std"]
    lines = []
    for name, m in PAIRED.items():
        if name not in block.get("paired", {}):
            continue
        d = block["paired"][name][m]
        good = "above" if m not in LOWER_IS_BETTER else "below"
        said = ("{g} it: the paired 95% interval excludes 0" if d["verdict"] == good else
                "not {g} it: the paired 95% interval holds 0" if d["verdict"] == "within" else
                "worse: the paired 95% interval lies on the wrong side of 0").format(g=good)
        f = "{:.3f}" if m not in ("assd", "hd") else "{:.1f}"
        lines.append(f"- {m.upper() if m != 'assd' else 'ASSD'}: model {f.format(mean[m])} ± {f.format(sd[m])} (seed sd) "
                     f"vs {name.replace('_', ' ')} {f.format(block[name]['overall'][m])}: difference "
                     f"{f.format(d['diff'])} {interval_text(d, 3 if m not in ('assd', 'hd') else 1)} over "
                     f"{d['events']} events ({d['frames']} frames): {said}")
    return lines


def _interval_cells(block: dict, name: str) -> str:
    from affordtissue.evaluation.intervals import interval_text

    iv = block.get("intervals", {}).get(name)
    if not iv:
        return "| | |"
    return f"| {interval_text(iv['pck@0.1'])} | {interval_text(iv['assd'], 1)} |"


def report_md(doc: dict) -> str:
    seeds, clip, loss = doc["seeds"], doc["config"]["clip"], doc["config"]["loss"]
    head = ("| | events | frames | " + " | ".join(METRICS) + " | PCK@0.1 95% CI | ASSD 95% CI |\n|---|---|---|"
            + "---|" * (len(METRICS) + 2))
    recipes = doc.get("recipes", {})
    lines = ["# Leave-one-video-out results", "",
             f"Videos: {', '.join(doc['videos'])}. Each fold trains on the other videos (no validation "
             f"split) and scores the held-out one; the model row is the mean ± sd over seeds "
             f"{', '.join(map(str, seeds))}; the priors are built from the fold's training frames "
             "(pre-onset samples only). "
             "PCK in [0, 1] (higher is better); ASSD and HD in original-frame pixels (lower is better); "
             "`empty`: share of frames with an empty predicted region. The 95% intervals resample the "
             "events (2,000 draws; the frames of one event move together), the model's frames at their "
             "mean over the seeds; the verdicts are paired bootstraps over the same events.", "",
             f"Model: {doc['config']['decoder']} decoder, vision {doc['config']['vision_encoder']} "
             f"({doc['config']['vision_weights']}), text {doc['config']['text_encoder']}; clip "
             f"{clip['frames']} frames at stride {clip['stride']}, {clip['px'][0]}x{clip['px'][1]} px; "
             f"{doc['config']['epochs']} epochs; loss {LossConfig(**loss).describe()}.", ""]
    if len(recipes) > 1:
        sel = doc["selection"]
        lines += ["## Nested selection", "",
                  f"Recipes: " + "; ".join(f"`{r}` {json.dumps(o['overrides'])}" for r, o in recipes.items())
                  + f". Each outer fold picks the recipe with the best {sel['metric']} over inner "
                  "leave-one-video-out folds on its own training videos (pooled over their frames and "
                  "the seeds); the held-out video never takes part in the choice. The model rows below "
                  "are each fold's chosen recipe.", "",
                  "| held out | " + " | ".join(f"inner {sel['metric']}: {r}" for r in recipes) + " | chosen |",
                  "|---|" + "---|" * (len(recipes) + 1)]
        for v, f in sel["folds"].items():
            lines.append(f"| {v} | " + " | ".join(_cell(sel['metric'], f["inner"][r]) for r in recipes)
                         + f" | {f['chosen']} |")
        lines += ["", "## Every recipe on the outer folds (pooled)", "",
                  "| recipe | events | frames | PCK@0.1 | 95% CI | ASSD px | 95% CI | vs per-pair prior (PCK@0.1) |",
                  "|---|---|---|---|---|---|---|---|"]
        from affordtissue.evaluation.intervals import interval_text
        for r, o in recipes.items():
            b = o["pooled"]
            iv, d = b["intervals"]["model"], b["paired"]["pair_prior"]["pck@0.1"]
            lines.append(f"| {r} | {iv['pck@0.1']['events']} | {iv['pck@0.1']['frames']} | "
                         f"{_cell('pck@0.1', b['model']['mean']['pck@0.1'], b['model']['std']['pck@0.1'])} | "
                         f"{interval_text(iv['pck@0.1'])} | {_cell('assd', b['model']['mean']['assd'], b['model']['std']['assd'])} | "
                         f"{interval_text(iv['assd'], 1)} | {d['diff']:+.3f} {interval_text(d)} {d['verdict']} |")
        lines.append("")

    def block(title: str, b: dict) -> list[str]:
        m = b["model"]
        n = next(iter(m["seeds"].values()))["overall"]["n"]
        ev = b.get("intervals", {}).get("model", {}).get("pck@0.1", {}).get("events", "")
        rows = [f"## {title}", "", head,
                f"| model | {ev} | {n} | " + " | ".join(_cell(k, m["mean"][k], m["std"][k]) for k in METRICS)
                + " " + _interval_cells(b, "model")]
        for name in [p for p in (*PRIORS, "tool_now") if p in b]:
            o = b[name]
            rows.append(f"| {name.replace('_', ' ')} | {ev} | {o['overall']['n']} | "
                        + " | ".join(_cell(k, o["overall"][k]) for k in METRICS) + " " + _interval_cells(b, name))
        return rows + [""] + verdict(b) + [""]

    lines += block("Pooled (every held-out frame)", doc["pooled"])
    for v, f in doc["folds"].items():
        lines += block(f"Held out {v} (train {', '.join(f['train_videos'])}; "
                       f"{f['samples']['train']} train samples ({f.get('concurrent_samples', 0)} concurrent), "
                       f"{f['samples']['test']} test samples)", f)
    if "tool_now" in doc["pooled"]:
        lines += ["The tool-now prior: a Gaussian (the centre prior's sigma) at the acting instrument's "
                  "labelled tip box on the last context frame where it is labelled (any verb); the per-pair "
                  f"prior where none is ({sum(f.get('tool_now_fallback', 0) for f in doc['folds'].values())} "
                  "of the held-out frames).", ""]
    per_pair = doc["pooled"]["model"]["seeds"]
    lines += ["## Pooled PCK@0.1 per pair (model: mean over seeds)", "", "| pair | n | model | pair prior | centre prior |",
              "|---|---|---|---|---|"]
    for pair, o in doc["pooled"]["pair_prior"]["per_pair"].items():
        if not o.get("n"):
            continue
        vals = [s["per_pair"][pair]["pck@0.1"] for s in per_pair.values()]
        lines.append(f"| {pair} | {o['n']} | {np.mean(vals):.3f} | {o['pck@0.1']:.3f} | "
                     f"{doc['pooled']['centre_prior']['per_pair'][pair]['pck@0.1']:.3f} |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- the command


def recipe_grid(params) -> dict:
    """{recipe name: its params} of lovo.recipes ({}: one recipe, `params`, the params as they are)."""
    from affordtissue.config import Params

    recipes = dict(params.lovo.recipes) or {"params": {}}
    return {name: Params(apply_overrides(params, dict(over))) for name, over in recipes.items()}


def _cached_fold(path: Path, key: str, run):
    """A fold's (doc, records, timings) from `path` when made with `key`, else `run()` saved there."""
    done = _read_fold(path, key)
    if done is not None:
        log.info("lovo: %s is done with these params and seeds; kept", path)
        return done["doc"], done["records"], done["timings"]
    t = time.perf_counter()
    doc, recs, tim = run()
    tim["fold_s"] = round(time.perf_counter() - t, 2)
    write_json(path, {"key": key, "doc": doc, "records": recs, "timings": tim})
    return doc, recs, tim


def evaluate_lovo(work, out, params: dict, seeds, videos=None) -> dict:
    """The whole LOVO evaluation; returns the metrics document (also written to out/lovo.json).

    With two or more `lovo.recipes`, each outer fold (held-out video V) runs every recipe on
    V, and picks one by inner leave-one-video-out on its training videos only (each inner fold
    holds one of them out and trains on the rest; `lovo.select_metric` pooled over the inner
    folds' frames and the seeds); the model rows are the chosen recipes' (nested selection)."""
    from affordtissue.config import Params
    from affordtissue.data.importers import write_import
    from affordtissue.pipeline.ingest import read_source

    if not seeds:
        raise ConfigError("lovo: give at least one seed")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"lovo: repeated seeds {list(seeds)}")
    work, out = Path(work), Path(out)
    t_all = time.perf_counter()
    params = Params(params) if not isinstance(params, Params) else params
    grid = recipe_grid(params)
    # One import for every recipe: with concurrent events when any recipe trains on them.
    wants = any(p.importer.concurrent for p in grid.values())
    imp_params = Params(apply_overrides(params, {"importer.concurrent": wants}))
    manifest = work / "import" / "manifest.csv"
    events = write_import(manifest.parent, read_source(imp_params), params.data.root)
    log.info("lovo: %d events imported into %s (%d concurrent)", len(events), manifest,
             sum(e.kind == "concurrent" for e in events))
    cases = sorted({e.case_id for e in events if e.kind == "onset"})
    folds = sorted(videos) if videos else cases
    unknown = sorted(set(folds) - set(cases))
    if unknown:
        raise ValueError(f"lovo: --videos {unknown} have no imported events (videos: {cases})")
    if len(cases) < 2:
        raise ValueError(f"{manifest}: LOVO needs at least two videos with events, got {cases}")
    if len(grid) > 1 and len(cases) < 3:
        raise ValueError(f"lovo.recipes: choosing among {len(grid)} recipes by inner folds needs at least three "
                         f"videos (an outer fold's training videos are held out in turn), got {cases}")
    positions = on_disk = None
    if params.data.source == "cholect50":
        from affordtissue.data.importers.cholect50 import tool_positions
        from affordtissue.io.video import scan_frame_folder

        positions = tool_positions(params.data.input, params.importer.tool_names())
        on_disk = {e.case_id: scan_frame_folder(e.video, params.decode.missing_frames)[0]
                   for e in events if Path(e.video).is_dir()}
    device = device_of(params)
    roles = manifest.parent / "roles.csv"  # the roles' tracks and tips beside it: the decode of its folder reads them
    side = roles_manifest(events, roles)
    frames = {e.video for e in events}
    timings = {"import_s": round(time.perf_counter() - t_all, 2), "folds": {}}
    state = {"data": None}

    def data():  # every video decoded and embedded once, when a fold needs it
        if state["data"] is None:
            state["data"], timings["roles"] = embed_roles(imp_params, roles, work, device)
        return state["data"]

    fold_docs, chosen_records, selection = {}, [], {"metric": params.lovo.select_metric, "folds": {}}
    per_recipe = {r: {"docs": {}, "records": []} for r in grid}
    lower = params.lovo.select_metric in LOWER_IS_BETTER
    for k, v in enumerate(folds):
        log.info("lovo: fold %d/%d, holding out %s", k + 1, len(folds), v)
        fdir, trains = work / v, [c for c in cases if c != v]
        timings["folds"][v] = {}
        for r, rp in grid.items():
            name = "fold.json" if len(grid) == 1 else f"fold-{r}.json"
            key = fold_key(rp, seeds, [roles, *side], frames, held_out=v)
            doc, recs, tim = _cached_fold(fdir / name, key, lambda rp=rp: run_fold(
                rp, data(), v, seeds, device, trains, positions, on_disk=on_disk))
            per_recipe[r]["docs"][v], timings["folds"][v][r] = doc, tim
            per_recipe[r]["records"].append(recs)
        inner = {}
        if len(grid) > 1:
            for r, rp in grid.items():
                recs = []
                for w in trains:
                    key = fold_key(rp, seeds, [roles, *side], frames, held_out=f"{v}/inner/{w}")
                    _, rec, tim = _cached_fold(fdir / f"inner-{w}-{r}.json", key, lambda rp=rp, w=w: run_fold(
                        rp, data(), w, seeds, device, [c for c in trains if c != w], priors=False))
                    timings["folds"][v][f"inner-{w}-{r}"] = tim
                    recs.append(rec)
                inner[r] = pooled(recs, seeds)["model"]["mean"][params.lovo.select_metric]
            best = (min if lower else max)(inner.values())
            pick = next(r for r in grid if inner[r] == best)  # ties: the first recipe listed
            log.info("lovo: fold %s: inner %s %s -> %s", v, params.lovo.select_metric,
                     {r: round(x, 4) for r, x in inner.items()}, pick)
        else:
            pick = next(iter(grid))
        selection["folds"][v] = {"inner": inner, "chosen": pick}
        fold_docs[v] = {**per_recipe[pick]["docs"][v], "recipe": pick}
        chosen_records.append(per_recipe[pick]["records"][-1])
    vcfg, tcfg = params.vision_encoder, params.train
    doc = {
        "videos": folds, "seeds": [int(s) for s in seeds], "source": params.data.source,
        "importer": dataclasses.asdict(params.importer.cholect50) if params.data.source == "cholect50"
        else dataclasses.asdict(params.importer.affordtissue) if params.data.source in ("synthetic", "affordtissue") else {},
        "config": {"decoder": params.decoder, "vision_encoder": vcfg.name,
                   "vision_weights": vcfg.weights_for(vcfg.name) if vcfg.name != "pixels" else "none",
                   "context": vcfg.context, "text_encoder": params.text_encoder.name,
                   "clip": dataclasses.asdict(params.clip),
                   "sampling": dataclasses.asdict(params.sampling),
                   "model": dataclasses.asdict(params.model),
                   "loss": dataclasses.asdict(params.loss),
                   "epochs": tcfg.epochs, "select_metric": tcfg.select_metric},
        "pooled": pooled(chosen_records, seeds),
        "folds": fold_docs,
    }
    if len(grid) > 1:
        doc["selection"] = selection
        doc["recipes"] = {r: {"overrides": dict(params.lovo.recipes[r]),
                              "pooled": pooled(per_recipe[r]["records"], seeds),
                              "folds": {v: {"model": d["model"], "intervals": d["intervals"], "paired": d["paired"]}
                                        for v, d in per_recipe[r]["docs"].items()}}
                          for r in grid}
    doc = json.loads(json.dumps(doc))  # tuples -> lists: what is written is what is returned
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "lovo.json", doc)
    write_text(out / "lovo.md", report_md(doc))
    timings["total_s"] = round(time.perf_counter() - t_all, 2)
    write_json(out / "timings.json", timings)
    log.info("lovo: wrote %s and %s in %.0f s", out / "lovo.json", out / "lovo.md", timings["total_s"])
    return doc


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--labels", "--input", dest="input", default=None, metavar="PATH",
                   help="the source's own file (becomes data.input): CholecT50 labels (a JSON or a folder of them), "
                        "an AffordTissue index CSV or a manifest, as data.source says")
    p.add_argument("--frames-root", "--root", dest="root", default=None, metavar="DIR",
                   help="the folder of the source's videos and frames (becomes data.root), for CholecT50 the "
                        "<VIDxx>/frames (or <VIDxx>) folders")
    p.add_argument("--params", default="params.yaml")
    p.add_argument("--preset", default="cholect50", help="presets/<name>.yaml applied over params ('' for none)")
    p.add_argument("-S", "--set-param", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="a further override after the preset's")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="decoder seeds (default: ablations.seeds)")
    p.add_argument("--videos", nargs="+", default=None, help="held-out videos (default: every imported video)")
    p.add_argument("--work", default="data/lovo", help="folder of the manifests, decoded stores and embeddings")
    p.add_argument("--out", default="reports/lovo", help="folder of lovo.json, lovo.md, timings.json")


def run(args) -> int:
    params = lovo_params(args.params, args.preset or None, args.sets, args.input, args.root)
    seeds = args.seeds if args.seeds else [int(s) for s in params.ablations.seeds]
    doc = evaluate_lovo(args.work, args.out, params, seeds, args.videos)
    print("\n".join(["pooled:"] + verdict(doc["pooled"])))
    return 0
