"""`synthesize`: the seeded synthetic cholecystectomy benchmark (docs/design.md section 6).

Output folder layout (written into a temporary sibling and renamed into place at the end, so a
failed run leaves neither a half-written dataset nor a missing previous one):

| path | content |
|---|---|
| index.csv | the AffordTissue contract's index (data/importers/contract.py), one row per event clip |
| clips/<event_id>.json | the clip's annotation: tool, action, ranges, and per frame the 4 target keypoints (contact points, every pre-action frame and the onset) and the acting tool's tip (tool_tip, every frame where it is in view) |
| videos/<event_id>.mp4 | the event's video, mp4v, RGB frames written as BGR |
| tools.npz | per event id: float32 (n_tools, n_frames, 2) instrument working points (view px) |
| synth_meta.json | per event: target site, occluder and its frames, instruments and roles, coverage |

So the benchmark reaches the pipeline as a user's data does: the import stage reads it with the
contract importer. A case is one source video whose consecutive clips are its events (event k
spans source frames k * n .. k * n + n - 1); coordinates are written as the exact float32 values.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from pathlib import Path

import cv2
import numpy as np

from affordtissue.config import SynthConfig
from affordtissue.constants import PAIR_NAMES, PAIRS, PAPER_PAIR_COUNTS
from affordtissue.data.importers.contract import INDEX_COLUMNS
from affordtissue.data.manifest import assign_splits
from affordtissue.data.targets import polygon_mask
from affordtissue.io.atomic import replacing, save_npz
from affordtissue.synth.anatomy import draw_clips, make_anatomy, render_world
from affordtissue.synth.render import noise_bank, render_event, world_rgba, world_scale
from affordtissue.synth.scene import MARGIN_PX, OCCLUDERS, inside_view, plan_event
from affordtissue.synth.tools import tool_mask

log = logging.getLogger(__name__)


def timing(cfg: SynthConfig) -> tuple[int, int, int]:
    """(n_frames, first_frame, onset_frame) of every event of the config."""
    first = int(round(cfg.lead_in_s * cfg.fps))
    onset = first + int(round(cfg.pre_action_s * cfg.fps))
    n = int(round((cfg.lead_in_s + cfg.pre_action_s + cfg.post_action_s) * cfg.fps))
    if onset <= first:
        raise ValueError(f"synth.pre_action_s = {cfg.pre_action_s} gives no pre-action frame at {cfg.fps} fps")
    if n <= onset:
        raise ValueError(f"synth.post_action_s = {cfg.post_action_s} leaves no frame at the onset "
                         f"(n_frames {n}, onset {onset}); make it at least 1/fps")
    return n, first, onset


def pair_counts(n_events: int, floor: float) -> list[int]:
    """Events per pair: the paper's shares (constants.PAPER_PAIR_COUNTS), each at least `floor`."""
    k = len(PAIRS)
    if not 0 <= floor <= 1 / k:
        raise ValueError(f"synth.pair_floor = {floor} must lie in [0, {1 / k:.4f}] for {k} pairs")
    m = math.ceil(floor * n_events - 1e-9)
    if m * k > n_events:
        raise ValueError(f"{n_events} events cannot give each of the {k} pairs {m} events "
                         f"(synth.pair_floor = {floor}); raise cases or events_per_case")
    base = np.asarray(PAPER_PAIR_COUNTS, np.float64)
    floored = np.zeros(k, bool)
    while True:  # raise pairs below the floor to it, renormalise the others, repeat
        share = np.where(floored, floor, base / base[~floored].sum() * (1 - floor * floored.sum()))
        low = (share < floor) & ~floored
        if not low.any():
            break
        floored |= low
    counts = np.where(floored, m, 0)
    free = n_events - counts.sum()
    want = np.where(floored, 0.0, base) / base[~floored].sum() * free
    counts = counts + np.floor(want).astype(int)
    for i in np.argsort(-(want - np.floor(want)), kind="stable")[: n_events - counts.sum()]:
        counts[i] += 1
    while counts.min() < m:  # rounding can leave a free pair just under the floor
        counts[np.argmax(counts)] -= 1
        counts[np.argmin(counts)] += 1
    assert counts.sum() == n_events
    return [int(c) for c in counts]


def case_id(i: int) -> str:
    return f"case{i:03d}"


def event_rng(cfg: SynthConfig, case: int, event: int) -> np.random.Generator:
    """The generator of event `event` of case `case`: its plan, then its rendering."""
    return np.random.default_rng([cfg.seed, case, event + 1])


def noise_for(cfg: SynthConfig, height: int, width: int):
    """The sensor-noise bank every video of the benchmark draws from."""
    return noise_bank(np.random.default_rng([cfg.seed, 0x5E5]), height, width)


def case_rng(seed: int, case: int) -> np.random.Generator:
    """The Generator of one synthetic patient: `make_anatomy` then `render_world` draw from it."""
    return np.random.default_rng([seed, case, 0])


def assign_pairs(cfg: SynthConfig) -> tuple[list[list[int]], dict[str, str]]:
    """Pair index per (case, event slot), deterministic from the seed, and the case -> split map.

    Pairs are dealt (rarest first) over the cases ordered so consecutive cases alternate between
    splits: every split gets its share of every pair.
    """
    C, E = cfg.cases, cfg.events_per_case
    counts = pair_counts(C * E, cfg.pair_floor)
    ids = [case_id(i) for i in range(C)]
    split = assign_splits(ids, cfg.seed, cfg.splits)
    members = {s: [i for i in range(C) if split[ids[i]] == s] for s in set(split.values())}
    key = {i: (r + 0.5) / len(m) for m in members.values() for r, i in enumerate(m)}
    order = sorted(range(C), key=lambda i: (key[i], ids[i]))
    deck = [p for p in sorted(range(len(PAIRS)), key=lambda p: (counts[p], p)) for _ in range(counts[p])]
    slots: list[list[int]] = [[] for _ in range(C)]
    for j, p in enumerate(deck):
        slots[order[j % C]].append(p)
    rng = np.random.default_rng([cfg.seed, 0xA55])
    for s in slots:
        rng.shuffle(s)
    return slots, split


def spread_events(slots: list[list[int]], rate: float, rng: np.random.Generator) -> list[list[tuple[int, int]]]:
    """Per pair, the (case, slot) of round(rate * N) events spread over the pairs in proportion
    (largest remainder), the events drawn from `rng`."""
    where = [[(c, e) for c, s in enumerate(slots) for e, q in enumerate(s) if q == p] for p in range(len(PAIRS))]
    want = np.array([rate * len(w) for w in where])
    take = np.floor(want).astype(int)
    total = int(math.floor(rate * sum(len(w) for w in where) + 0.5))
    for p in np.argsort(-(want - take), kind="stable")[: max(total - take.sum(), 0)]:
        take[p] += 1
    return [[w[j] for j in sorted(rng.permutation(len(w))[: take[p]])] for p, w in enumerate(where)]


def _check_rate(name: str, rate: float) -> None:
    if not 0 <= rate <= 1:
        raise ValueError(f"synth.{name} = {rate} must lie in [0, 1]")


def assign_occluders(slots: list[list[int]], rate: float, seed: int) -> list[list[str]]:
    """Occluder kind ("" for none) per event: round(rate * N) events, spread over the pairs in
    proportion (largest remainder), the events and kinds drawn from the seed."""
    _check_rate("occlusion_rate", rate)
    rng = np.random.default_rng([seed, 0x0CC])
    out = [["" for _ in s] for s in slots]
    for p, chosen in enumerate(spread_events(slots, rate, rng)):
        kinds = [k for k in OCCLUDERS if not (k == "flap" and PAIRS[p][1] == "grasper")]
        for c, e in chosen:
            out[c][e] = str(rng.choice(kinds))
    return out


def assign_smokeouts(slots: list[list[int]], rate: float, seed: int) -> list[list[bool]]:
    """Whether each event has a smoke-out: round(rate * N) events spread over the pairs in proportion."""
    _check_rate("smokeout_rate", rate)
    out = [[False for _ in s] for s in slots]
    for chosen in spread_events(slots, rate, np.random.default_rng([seed, 0x5B0])):
        for c, e in chosen:
            out[c][e] = True
    return out


def _coverage(plan, t: int, width: int, height: int) -> float:
    """Fraction of the target polygon hidden at frame t by the occluder (approximate for smoke)."""
    poly = polygon_mask(plan.track[t], height, width)
    if poly.sum() == 0:
        return 0.0
    if plan.occluder == "tool":
        tp = plan.tools[-1]
        m = tool_mask(tp.kind, tp.tip[t], tp.entry[t], tp.opening[t], tp.scale[t], height, width)
    elif plan.occluder == "flap":
        f = plan.occl
        m = np.zeros((height, width), np.uint8)
        pts = f["centre"][t] + f["shape"] * f["radius"][t]
        cv2.fillPoly(m, [np.round(pts * 16).astype(np.int32)], 1, cv2.LINE_AA, shift=4)
        m = m > 0
    else:  # smoke: where the puff's opacity is surely above 0.6 (render.py: texture >= 0.75, x 1.25)
        r = np.linalg.norm(plan.track[t] - plan.track[t].mean(axis=0), axis=1).max()
        sigma = 1.3 * r + 9 * width / 426.0
        yy, xx = np.mgrid[0:height, 0:width]
        c = plan.camera.target_view[t]
        g = np.exp(-((xx - c[0]) ** 2 + (yy - c[1]) ** 2) / (2 * sigma**2))
        m = np.minimum(0.95 * plan.occl["beta"][t] * g * 0.75 * 1.25, 0.97) > 0.6
    return float((m & poly).sum() / poly.sum())


def synthesize(cfg: SynthConfig, out_dir) -> Path:
    """Render the benchmark into `out_dir` (replaced atomically); returns its index CSV."""
    out = Path(out_dir).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    n, first, onset = timing(cfg)
    W, H = int(cfg.width), int(cfg.height)
    if W < 32 or H < 24:
        raise ValueError(f"synth frame {W}x{H} is too small (at least 32x24)")
    slots, split = assign_pairs(cfg)
    occl = assign_occluders(slots, cfg.occlusion_rate, cfg.seed)
    smoky = assign_smokeouts(slots, cfg.smokeout_rate, cfg.seed)
    counts = np.bincount([p for s in slots for p in s], minlength=len(PAIRS))
    log.info("synthesize: %d cases x %d events, %dx%d @ %g fps, %d frames per event (first %d, onset %d)",
             cfg.cases, cfg.events_per_case, W, H, cfg.fps, n, first, onset)
    log.info("pairs: %s; occluded events: %d; smoke-outs: %d",
             ", ".join(f"{PAIR_NAMES[i]} {c}" for i, c in enumerate(counts)),
             sum(bool(o) for s in occl for o in s), sum(o for s in smoky for o in s))
    t0 = time.perf_counter()
    with replacing(out, folder=True) as tmp:
        (tmp / "videos").mkdir()
        (tmp / "clips").mkdir()
        rows, meta, tips = [], {}, {}
        noise = noise_for(cfg, H, W)
        ws = world_scale(W)
        for ci in range(cfg.cases):
            crng = case_rng(cfg.seed, ci)
            anat = make_anatomy(crng)
            world, spec = render_world(anat, crng, ws)
            soft = crng.uniform(0.5, 0.9) * ws / 0.75   # this scope's base blur, texture px
            world4 = world_rgba(world, spec, blur=soft)
            if ci and ci % max(1, cfg.cases // 10) == 0:
                log.info("synthesize: case %d/%d (%.0f s)", ci, cfg.cases, time.perf_counter() - t0)
            for ei, pair in enumerate(slots[ci]):
                action, tool = PAIRS[pair]
                eid = f"{case_id(ci)}_e{ei:02d}"
                erng = event_rng(cfg, ci, ei)
                plan = plan_event(anat, pair, occl[ci][ei], erng, n, first, onset, cfg.fps, W, H,
                                  smokeout=smoky[ci][ei])
                ok = inside_view(plan.track[first:onset + 1], W, H, plan.camera.radius, MARGIN_PX - 0.5)
                if not ok.all():  # plan_camera guarantees this; a failure is a bug, never data
                    raise RuntimeError(f"{eid}: target polygon leaves the view at frames "
                                       f"{(np.nonzero(~ok.all(axis=1))[0] + first).tolist()}")
                world_ev = world_rgba(draw_clips(world, plan.target.clips, ws), spec, blur=soft) if plan.target.clips else world4
                video = tmp / "videos" / f"{eid}.mp4"
                render_event(video, world_ev, plan, W, H, cfg.fps, noise, erng, ws)
                start = ei * n
                doc = clip_annotation(plan, tool, action, start, first, onset, n, W, H)
                (tmp / "clips" / f"{eid}.json").write_text(json.dumps(doc, separators=(",", ":")) + "\n")
                rows.append({"case_dir": case_id(ci), "clip_stem": f"e{ei:02d}", "json_path": f"clips/{eid}.json",
                             "mp4_path": f"videos/{eid}.mp4", "frames_dir": "", "start_frame": start,
                             "end_frame": start + n - 1, "video_num_frames": cfg.events_per_case * n,
                             "video_fps": f"{cfg.fps:g}",
                             "video_duration_ms": int(round(cfg.events_per_case * n * 1000 / cfg.fps)),
                             "clip_num_frames": n, "split_name": split[case_id(ci)], "source": "synthetic"})
                tips[eid] = np.stack([tp.tip for tp in plan.tools]).astype(np.float32)
                cov = ([round(_coverage(plan, t, W, H), 3) for t in (plan.occl_start, (plan.occl_start + onset) // 2, onset - 1)]
                       if plan.occluder else [])
                meta[eid] = {
                    "pair": PAIR_NAMES[pair], "site": plan.target.site, "occluder": plan.occluder,
                    "occluded_frames": [plan.occl_start, onset] if plan.occluder else [],
                    "occluded_fraction": cov,
                    "tools": [{"kind": tp.kind, "role": tp.role, "site": tp.site} for tp in plan.tools],
                    "acting_far_px_at_first": round(float(np.linalg.norm(
                        plan.acting.tip[first] - plan.camera.target_view[first])), 1),
                    "acting_start": plan.acting_start, "lead_pan": plan.camera.lead_pan,
                    "smokeout_frames": list(plan.smokeout_frames),
                    "haze": plan.haze is not None, "extra_blur_max_px": round(float(plan.blur.max()), 2),
                }
        index = tmp / "index.csv"
        with open(index, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=[*INDEX_COLUMNS, "source"], lineterminator="\n")
            w.writeheader()
            w.writerows(rows)
        save_npz(tmp / "tools.npz", tips)
        info = {"n_frames": n, "first_frame": first, "onset_frame": onset, "pair_counts": dict(zip(PAIR_NAMES, map(int, counts))),
                "tool_order": "tools.npz rows follow 'tools' here (drawing order)", "events": meta}
        (tmp / "synth_meta.json").write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")
    dt = time.perf_counter() - t0
    log.info("wrote %d events (%d frames) to %s in %.1f s (%.0f frames/s)", len(rows), len(rows) * n, out, dt,
             len(rows) * n / max(dt, 1e-9))
    return out / "index.csv"


def clip_annotation(plan, tool: str, action: str, start: int, first: int, onset: int, n: int,
                    width: int, height: int) -> dict:
    """The event's clip JSON of the contract (frame indices of the case's source video: the clip's
    frame t is start + t): the target keypoints as contact points on every frame of
    [first, onset] (the onset's too: where the action starts) and on the action's frames after it
    where the polygon lies in the view (the importer's concurrent events), the acting tool's tip
    on every frame where it lies in the view."""
    points = []
    for t in range(n):
        inside = bool(((plan.track[t] >= 0) & (plan.track[t] <= (width, height))).all())
        if first <= t <= onset or (t > onset and inside):
            points += [{"frameIndex": start + t, "type": "contact", "x": float(x), "y": float(y)}
                       for x, y in plan.track[t].astype(np.float32)]
        x, y = plan.acting.tip[t].astype(np.float32)
        if 0 <= x <= width and 0 <= y <= height:
            points.append({"frameIndex": start + t, "type": "tool_tip", "x": float(x), "y": float(y)})
    return {"tool": tool, "action": action,
            "affordance_range": {"start": start + first, "end": start + onset - 1},
            "action_range": {"start": start + onset, "end": start + n - 1}, "points": points}
