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
   the fold that held its video out), and the mean and sd over seeds.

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
            for e in events]
    side = []
    for name, load in (("track", load_track), ("tips", load_tips)):
        arrays = {}
        for e in events:
            if getattr(e, name):
                a = load(e)
                arrays[e.event_id] = arrays[e.event_id + TEST_ROLE] = a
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


def fold_splits(index, held_out: str) -> np.ndarray:
    """The split of each row of the roles store in the fold that holds `held_out` out: its
    test-role rows `test`, the other videos' training-role rows `train`, every other row ''."""
    test_role = np.char.endswith(index.columns["case_id"].astype(str), TEST_ROLE)
    held = own_cases(index) == held_out
    out = np.full(len(test_role), "", dtype="<U5")
    out[test_role & held] = "test"
    out[~test_role & ~held] = "train"
    return out


def fold_view(data, held_out: str):
    """The cache `data` of the roles store as the fold holding `held_out` out sees it: the same
    features, the split column replaced by `fold_splits` and the case ids by the videos'."""
    cols = {**data.index.columns, "split": fold_splits(data.index, held_out), "case_id": own_cases(data.index)}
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


def _priors(index, rule, size):
    """(name -> per-frame records) of the two priors on the test rows, built from the train rows."""
    from affordtissue.evaluation.baselines import (
        centre_prior,
        mean_sigma_frac,
        pair_prior,
    )
    from affordtissue.evaluation.metrics import score_frames

    train = index.select("train", views=False)
    test = index.select("test", views=False)
    h, w = (int(v) for v in size)
    pairs = index.columns["pair"][test]
    preds = {
        "pair_prior": pair_prior(index, train, (h, w))[pairs],
        "centre_prior": np.broadcast_to(centre_prior(h, w, mean_sigma_frac(index, train)), (len(test), h, w)),
    }
    out = {}
    for name, p in preds.items():
        recs = score_frames(p, index.polygons[test], index.centroids[test], index.sigmas[test],
                            index.frame_size[test], threshold=rule.threshold, relative=rule.relative)
        for r, row in zip(recs, test):
            r["sample_id"] = str(index.columns["sample_id"][row])
            r["pair"] = int(index.columns["pair"][row])
        out[name] = recs
    return out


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
    """Records with the test role's suffix taken off their sample ids (the event's own id)."""
    for r in records:
        event, sep, rest = r["sample_id"].partition("@")
        r["sample_id"] = event.removesuffix(TEST_ROLE) + sep + rest
    return records


def run_fold(params: dict, roles_data, held_out: str, seeds, device) -> tuple[dict, dict, dict]:
    """Train every seed and score one fold on its rows of the roles cache (`fold_view`).

    Returns (fold document, {"model": {seed: records}, "pair_prior": records, ...}, timings)."""
    from affordtissue.data.regions import RegionRule
    from affordtissue.evaluation.metrics import summarize
    from affordtissue.evaluation.scoring import evaluate_model
    from affordtissue.pipeline.train import train_decoder

    timings = {}
    data = fold_view(roles_data, held_out)
    index, rule = data.index, RegionRule.from_config(params.eval)
    counts = _counts(index)
    # The split is the video: no held-out video's row may be a training row (checked, not assumed).
    train_cases = sorted(str(c) for c in set(index.columns["case_id"][index.select("train")]))
    test_cases = sorted(str(c) for c in set(index.columns["case_id"][index.select("test")]))
    if set(train_cases) & set(test_cases) or test_cases != [held_out] or not train_cases:
        raise RuntimeError(f"{index.path}: fold {held_out} split leaks (train {train_cases}, test {test_cases})")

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
    prior_recs = {name: _own_ids(r) for name, r in _priors(index, rule, params.targets.px).items()}
    records.update(prior_recs)
    for name, r in prior_recs.items():
        o = summarize(r, [x["pair"] for x in r])["overall"]
        log.info("fold %s %s: pck@0.1 %.3f pck@0.05 %.3f assd %.1f hd %.1f dice %.3f", ",".join(test_cases), name,
                 o["pck@0.1"], o["pck@0.05"], o["assd"], o["hd"], o["dice"])
    doc = {
        "train_videos": train_cases, "test_video": test_cases,
        "samples": {k: int(n) for k, n in counts["samples"].items()},
        "events": {k: int(n) for k, n in counts["events"].items()},
        "model": {"seeds": per_seed, **aggregate(per_seed)},
        **{name: summarize(r, [x["pair"] for x in r]) for name, r in prior_recs.items()},
    }
    return doc, _plain(records), timings


def _plain(obj):
    """numpy scalars as Python numbers (the per-frame records are saved as JSON)."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj.item() if isinstance(obj, np.generic) else obj


# ----------------------------------------------------------------------------- pooling and report


def pooled(fold_records: list[dict], seeds) -> dict:
    """Every fold's held-out frames scored together: the model per seed (and mean, sd), the priors."""
    from affordtissue.evaluation.metrics import summarize

    out = {}
    per_seed = {}
    for s in seeds:
        recs = [r for fr in fold_records for r in fr["model"][str(s)]]
        per_seed[str(s)] = summarize(recs, [r["pair"] for r in recs])
    out["model"] = {"seeds": per_seed, **aggregate(per_seed)}
    for name in PRIORS:
        recs = [r for fr in fold_records for r in fr[name]]
        out[name] = summarize(recs, [r["pair"] for r in recs])
    return out


def _cell(m: str, mean, sd=None) -> str:
    if mean is None:
        return "-"
    f = "{:.3f}" if m not in ("assd", "hd") else "{:.1f}"
    return f.format(mean) + (f" ± {f.format(sd)}" if sd is not None else "")


def verdict(block: dict) -> list[str]:
    """The two questions: model PCK@0.1 above the pair prior beyond the seed spread; ASSD below
    the centre prior."""
    mean, sd = block["model"]["mean"], block["model"]["std"]
    pp, cp = block["pair_prior"]["overall"], block["centre_prior"]["overall"]
    d = mean["pck@0.1"] - pp["pck@0.1"]
    beyond = d > 2 * sd["pck@0.1"] if d > 0 else False
    lines = [f"- PCK@0.1: model {mean['pck@0.1']:.3f} ± {sd['pck@0.1']:.3f} vs per-pair prior {pp['pck@0.1']:.3f} "
             f"({d:+.3f}): " + ("above it beyond twice the seed sd" if beyond else
                                "above it, but within twice the seed sd" if d > 0 else "not above it")]
    da = mean["assd"] - cp["assd"]
    lines.append(f"- ASSD: model {mean['assd']:.1f} ± {sd['assd']:.1f} px vs centre prior {cp['assd']:.1f} px "
                 f"({da:+.1f}): " + ("below it" + (" beyond twice the seed sd" if -da > 2 * sd["assd"] else
                                                   ", within twice the seed sd") if da < 0 else "not below it"))
    return lines


def report_md(doc: dict) -> str:
    seeds, clip, loss = doc["seeds"], doc["config"]["clip"], doc["config"]["loss"]
    head = "| | n | " + " | ".join(METRICS) + " |\n|---|---|" + "---|" * len(METRICS)
    lines = ["# Leave-one-video-out results", "",
             f"Videos: {', '.join(doc['videos'])}. Each fold trains on the other videos (no validation "
             f"split) and scores the held-out one; the model row is the mean ± sd over seeds "
             f"{', '.join(map(str, seeds))}; the priors are built from the fold's training frames. "
             "PCK in [0, 1] (higher is better); ASSD and HD in original-frame pixels (lower is better); "
             "`empty`: share of frames with an empty predicted region.", "",
             f"Model: {doc['config']['decoder']} decoder, vision {doc['config']['vision_encoder']} "
             f"({doc['config']['vision_weights']}), text {doc['config']['text_encoder']}; clip "
             f"{clip['frames']} frames at stride {clip['stride']}, {clip['px'][0]}x{clip['px'][1]} px; "
             f"{doc['config']['epochs']} epochs; loss {LossConfig(**loss).describe()}. \"Beyond the seed spread\": "
             "the difference exceeds twice the seed sd.", ""]

    def block(title: str, b: dict) -> list[str]:
        m = b["model"]
        n = next(iter(m["seeds"].values()))["overall"]["n"]
        rows = [f"## {title}", "", head,
                f"| model | {n} | " + " | ".join(_cell(k, m["mean"][k], m["std"][k]) for k in METRICS) + " |"]
        for name in PRIORS:
            o = b[name]["overall"]
            rows.append(f"| {name.replace('_', ' ')} | {o['n']} | " + " | ".join(_cell(k, o[k]) for k in METRICS) + " |")
        return rows + [""] + verdict(b) + [""]

    lines += block("Pooled (every held-out frame)", doc["pooled"])
    for v, f in doc["folds"].items():
        lines += block(f"Held out {v} (train {', '.join(f['train_videos'])}; "
                       f"{f['samples']['train']} train, {f['samples']['test']} test samples)", f)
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


def evaluate_lovo(work, out, params: dict, seeds, videos=None) -> dict:
    """The whole LOVO evaluation; returns the metrics document (also written to out/lovo.json)."""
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
    manifest = work / "import" / "manifest.csv"
    events = write_import(manifest.parent, read_source(params), params.data.root)
    log.info("lovo: %d events imported into %s", len(events), manifest)
    cases = sorted({e.case_id for e in events})
    folds = sorted(videos) if videos else cases
    unknown = sorted(set(folds) - set(cases))
    if unknown:
        raise ValueError(f"lovo: --videos {unknown} have no imported events (videos: {cases})")
    if len(cases) < 2:
        raise ValueError(f"{manifest}: LOVO needs at least two videos with events, got {cases}")
    device = device_of(params)
    roles = manifest.parent / "roles.csv"  # the roles' tracks and tips beside it: the decode of its folder reads them
    side = roles_manifest(events, roles)
    fold_docs, fold_records, timings = {}, [], {"import_s": round(time.perf_counter() - t_all, 2), "folds": {}}
    roles_data = None
    for k, v in enumerate(folds):
        log.info("lovo: fold %d/%d, holding out %s", k + 1, len(folds), v)
        t = time.perf_counter()
        fdir = work / v
        key = fold_key(params, seeds, [roles, *side], {e.video for e in events}, held_out=v)
        done = _read_fold(fdir / "fold.json", key)
        if done is not None:
            log.info("lovo: fold %s is done with these params and seeds (%s); kept", v, fdir / "fold.json")
            doc, recs, tim = done["doc"], done["records"], done["timings"]
        else:
            if roles_data is None:  # every video decoded and embedded once, when a fold needs it
                roles_data, timings["roles"] = embed_roles(params, roles, work, device)
                t = time.perf_counter()
            doc, recs, tim = run_fold(params, roles_data, v, seeds, device)
            tim["fold_s"] = round(time.perf_counter() - t, 2)
            write_json(fdir / "fold.json", {"key": key, "doc": doc, "records": recs, "timings": tim})
        fold_docs[v], timings["folds"][v] = doc, tim
        fold_records.append(recs)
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
        "pooled": pooled(fold_records, seeds),
        "folds": fold_docs,
    }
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
