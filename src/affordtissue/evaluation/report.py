"""reports/results.md and reports/ablations.md: this run next to the paper's tables, with 95%
intervals from a bootstrap over test events (`intervals`) beside the seed spreads."""

from __future__ import annotations

import json
from pathlib import Path

from affordtissue.constants import PAIR_NAMES
from affordtissue.evaluation.intervals import (
    BOOTSTRAP_DRAWS,
    LEVEL,
    bootstrap_mean,
    interval_text,
    paired_bootstrap,
    seed_mean_records,
)

METRICS = ("dice", "pck@0.05", "pck@0.1", "hd", "assd")
HEADER = "| Dice | PCK@0.05 | PCK@0.1 | HD px | ASSD px |"
# Saliency metrics (docs/metrics.md), in the results table only; the paper reports none.
SALIENCY = ("sim", "nss", "kld")
SALIENCY_HEADER = " SIM | NSS | KLD |"
LOWER_IS_BETTER = {"hd", "assd", "hd_norm", "assd_norm", "kld"}

# AffordTissue paper, real data (103 videos): Table 2 and the ablation Tables 3-5.
PAPER = {
    "full model": (0.124, 0.517, 0.667, 79.763, 20.557),
    "SAM3 baseline": (0.18, 0.128, 0.221, 150.320, 81.138),
    "Molmo-VLM baseline": (0.026, 0.095, 0.320, 129.494, 60.184),
    "Qwen-VLM 8B baseline": (0.014, 0.031, 0.022, 203.214, 111.271),
    "BERT-based text encoder": (0.106, 0.502, 0.651, 84.403, 23.891),
    "3D ResNet-18 vision encoder": (0.086, 0.422, 0.609, 113.613, 24.329),
    "cross-attention decoder": (0.085, 0.443, 0.571, 108.039, 28.736),
    "w/o augmentation": (0.094, 0.491, 0.625, 127.101, 29.181),
    "w/o language": (0.068, 0.205, 0.348, 170.482, 43.135),
    "w/o action in prompt": (0.112, 0.350, 0.542, 104.733, 22.087),
    "w/o previous frames": (0.103, 0.490, 0.635, 85.932, 24.973),
    "w/o tool in prompt": (0.101, 0.320, 0.495, 93.702, 27.302),
}

# variant -> paper row; tables group the rows as the paper's Tables 3-5 do.
VARIANT_ROW = {
    "full": "full model",
    "text_minilm": "BERT-based text encoder",
    "vision_swin3d_t": None,
    "vision_r3d_18": "3D ResNet-18 vision encoder",
    "cross_attn": "cross-attention decoder",
    "no_augmentation": "w/o augmentation",
    "no_language": "w/o language",
    "no_action": "w/o action in prompt",
    "no_previous_frames": "w/o previous frames",
    "no_tool": "w/o tool in prompt",
    "pixels_control": None,
}
# Labels of the variants without a row of their own in the paper's tables.
OWN_LABEL = {"vision_swin3d_t": "Video Swin-T vision encoder (the paper's full model's)"}
TABLES = (
    ("Table 3: encoders and decoder", ("text_minilm", "vision_swin3d_t", "vision_r3d_18", "cross_attn", "pixels_control")),
    ("Table 4: augmentation and language", ("no_augmentation", "no_language")),
    ("Table 5: prompt content and temporal context", ("no_action", "no_tool", "no_previous_frames")),
)


def read_metrics(path):
    p = Path(path)
    return json.loads(p.read_text()) if p.exists() else None


# The per-frame metrics the event bootstrap reads (metrics/*_frames.csv, ablate's "frames").
INTERVAL_METRICS = ("pck@0.1", "assd")
DIGITS = {"pck@0.1": 3, "assd": 1}
LABEL = {"pck@0.1": "PCK@0.1", "assd": "ASSD px"}


def align_frames(ref: list[dict], other: list[dict], ref_name: str, other_name: str) -> list[dict]:
    """`other`'s records in `ref`'s sample_id order; a ValueError naming both when they scored
    other frames (the paired bootstrap needs the same frames of the same events)."""
    by_id = {r["sample_id"]: r for r in other}
    ids = [r["sample_id"] for r in ref]
    missing, extra = [i for i in ids if i not in by_id], sorted(set(by_id) - set(ids))
    if missing or extra or len(by_id) != len(other) or len(set(ids)) != len(ids):
        raise ValueError(f"{other_name} scored other frames than {ref_name} ({len(other)} against {len(ref)}): "
                         f"{len(missing)} of {ref_name}'s missing {missing[:3]}, {len(extra)} not in it {extra[:3]}"
                         + ("; a sample_id repeats" if len(by_id) != len(other) or len(set(ids)) != len(ids) else ""))
    out = [by_id[i] for i in ids]
    bad = [r["sample_id"] for r, o in zip(ref, out) if r["event_id"] != o["event_id"]]
    if bad:
        raise ValueError(f"{other_name} puts {len(bad)} frames in other events than {ref_name} (e.g. {bad[0]!r})")
    return out


def seed_mean_frames(doc: dict, name: str) -> list[dict] | None:
    """Per frame of an ablate runs document, each of INTERVAL_METRICS averaged over its seeds;
    None when its runs hold no "frames" (written before ablate recorded them)."""
    runs = doc.get("runs") or {}
    if not runs or any("frames" not in r for r in runs.values()):
        return None
    per_seed = {s: r["frames"] for s, r in runs.items()}
    try:
        cols = [seed_mean_records(per_seed, m) for m in INTERVAL_METRICS]
    except (KeyError, ValueError) as e:
        raise ValueError(f"{name}: runs.<seed>.frames: {e}") from None
    return [{**first, **{m: c[i][m] for m, c in zip(INTERVAL_METRICS, cols)}} for i, first in enumerate(cols[0])]


def _interval_cell(block: dict, metric: str) -> str:
    return f"{_fmt(block['mean'], metric)} {interval_text(block, DIGITS[metric])}"


def _diff_text(d: dict, metric: str) -> str:
    return f"{d['diff']:+.{DIGITS[metric]}f} {interval_text(d, DIGITS[metric])}"


def _rel(v, ref):
    if ref in (None, 0) or v is None:
        return ""
    return f" ({(v - ref) / abs(ref) * 100:+.1f}%)"


def _fmt(v, m):
    return f"{v:.1f}" if m in ("hd", "assd") else f"{v:.2f}" if m in ("nss", "kld") else f"{v:.3f}"


def row_cells(values: dict, ref: dict | None = None, std: dict | None = None, metrics=METRICS) -> str:
    """One row's metric cells; '–' where a value is missing (the paper's saliency metrics)."""
    cells = []
    for m in metrics:
        v = values.get(m)
        if v is None:
            cells.append("–")
            continue
        s = _fmt(v, m)
        if std is not None:
            s += f" ± {_fmt(std.get(m, 0.0), m)}"
        cells.append(s + (_rel(v, ref.get(m)) if ref else ""))
    return "| " + " | ".join(cells) + " |"


def paper_values(row: str) -> dict:
    return dict(zip(METRICS, PAPER[row]))


def beyond_noise(var: dict, full: dict, metric: str) -> str:
    """'yes' when the variant differs from the full model by more than both seed spreads added."""
    d = var["mean"][metric] - full["mean"][metric]
    spread = var["std"][metric] + full["std"][metric]
    worse = d > 0 if metric in LOWER_IS_BETTER else d < 0
    if abs(d) <= spread:
        return "no (within spread)"
    return "yes, worse" if worse else "yes, better"


def describe_run(doc: dict) -> str:
    m = doc.get("model") or doc.get("run") or {}
    return (f"text encoder `{m.get('text_encoder')}` (weights: {m.get('text_weights')}), "
            f"vision encoder `{m.get('vision_encoder')}` (weights: {m.get('vision_weights')}), "
            f"decoder `{m.get('decoder')}`")


RUN_KEYS = ("decoder", "text_encoder", "vision_encoder", "vision_weights")


def _base_run(ablation_full: dict) -> dict:
    runs = ablation_full.get("runs") or {}
    return {"run": next(iter(runs.values())).get("run", {})} if runs else {}


def _short(doc: dict) -> str:
    m = doc.get("model") or doc.get("run") or {}
    return f"`{m.get('decoder')}` decoder, `{m.get('text_encoder')}` + `{m.get('vision_encoder')}`"


def differs_from_base(full: dict, ablation_full: dict) -> bool:
    """Whether the main model's decoder or encoders differ from the ablation base's runs."""
    main, base = full.get("model") or {}, _base_run(ablation_full).get("run") or {}
    return bool(base) and any(k in main and k in base and main[k] != base[k] for k in RUN_KEYS)


def main_label(full: dict) -> str:
    """The main model's row: what it is, from its own metrics file (evaluate's `model`)."""
    return f"main model ({_short(full)}; seed of `train.seed`)"


def base_label(ablation_full: dict) -> str:
    """The ablation base's row: what it is, from its own runs (ablate's `run`)."""
    base = _base_run(ablation_full)
    what = _short(base) + "; " if base else ""
    return f"ablation base ({what}`ablations.base`), {len(ablation_full['seeds'])} seeds mean ± sd"


def uncertainty_lines(full: dict, ablations: dict, frames: dict | None) -> list[str]:
    """The "Uncertainty over events" section: per row n and the event-bootstrap interval of
    PCK@0.1 and ASSD, and the main model's paired verdicts against the priors.

    frames: {"main": evaluate's per-frame records, "pair_prior"/"centre_prior": the priors', in
    the main model's frame order (`align_frames`)}; a missing entry leaves its row out."""
    frames = frames or {}
    pct = f"{LEVEL:.0%}"
    lines = ["## Uncertainty over events", ""]
    if "main" not in frames:
        return lines + ["No per-frame records of the main model (evaluate's metrics/full_frames.csv): no intervals.", ""]
    lines += [f"{pct} intervals: percentiles of {BOOTSTRAP_DRAWS:,} bootstrap resamples of the test events (all frames",
              "of a drawn event together: its frames are not independent). The ablation base's per-frame values",
              "are the means over its seeds; its seed sd stays beside them.", "",
              f"| model | events | frames | PCK@0.1 [{pct}] | ASSD px [{pct}] | seed sd PCK@0.1 / ASSD |",
              "|---|---|---|---|---|---|"]
    rows = [(main_label(full), frames["main"], None)]
    if "full" in ablations and (base := seed_mean_frames(ablations["full"], "ablation_runs/full.json")) is not None:
        sd = ablations["full"]["std"]
        rows.append((base_label(ablations["full"]), base, f"{_fmt(sd['pck@0.1'], 'pck@0.1')} / {_fmt(sd['assd'], 'assd')}"))
    rows += [(f"{k.replace('_', ' ')} baseline", frames[k], None) for k in ("pair_prior", "centre_prior") if k in frames]
    for label, recs, sd in rows:
        b = {m: bootstrap_mean(recs, m) for m in INTERVAL_METRICS}
        lines.append(f"| {label} | {b['pck@0.1']['events']} | {b['pck@0.1']['frames']} | "
                     f"{_interval_cell(b['pck@0.1'], 'pck@0.1')} | {_interval_cell(b['assd'], 'assd')} | {sd or '–'} |")
    verdicts = []
    for prior, metric, note in (("pair_prior", "pck@0.1", "higher is better"), ("centre_prior", "assd", "lower is better")):
        if prior not in frames:
            continue
        d = paired_bootstrap(frames["main"], frames[prior], metric)
        verdicts.append(f"- Main model minus {prior.replace('_', ' ')}, {LABEL[metric]} ({note}), paired over the same "
                        f"{d['events']} events ({d['frames']} frames): {_diff_text(d, metric)}: **{d['verdict']}** 0.")
    return lines + ([""] + verdicts if verdicts else []) + [""]


def results_md(full: dict, baselines: dict | None, ablations: dict, externals: dict, figures: str,
               frames: dict | None = None) -> str:
    """frames: the per-frame records of the event intervals (`uncertainty_lines`)."""
    o = full["overall"]
    lines = ["# Results", "",
             "Paper: AffordTissue, Table 2, **real data** (103 videos). This run: **the data this",
             "pipeline ran on** (by default the synthetic benchmark of docs/design.md section 6, not real",
             "surgery), with " + describe_run(full) + ".",
             "The numbers answer the same questions; they are not comparable in absolute value.", "",
             "| model | source " + HEADER + SALIENCY_HEADER, "|---|---|---|---|---|---|---|---|---|---|"]
    cols = METRICS + SALIENCY
    for row in ("full model", "SAM3 baseline", "Molmo-VLM baseline", "Qwen-VLM 8B baseline"):
        lines.append(f"| {row} | paper " + row_cells(paper_values(row), metrics=cols))
    lines.append(f"| {main_label(full)} | this run " + row_cells(o, metrics=cols))
    if "full" in ablations:
        a = ablations["full"]
        lines.append(f"| {base_label(a)} | this run " + row_cells(a["mean"], std=a["std"], metrics=cols))
    for name, doc in (baselines or {}).items():
        lines.append(f"| {name.replace('_', ' ')} baseline | this run " + row_cells(doc["overall"], metrics=cols))
    for name, doc in externals.items():
        lines.append(f"| external: {name} | this run " + row_cells(doc["overall"], metrics=cols))
    if "full" in ablations and differs_from_base(full, ablations["full"]):
        lines += ["", f"The main model ({describe_run(full)}) is not the ablation matrix's base "
                  f"({describe_run(_base_run(ablations['full']))}, `ablations.base` in params.yaml): "
                  "the two rows are different models."]
    lines += [""] + uncertainty_lines(full, ablations, frames)
    lines += ["SIM (histogram intersection, higher is better), NSS (higher) and KLD (lower) are the",
              "saliency metrics of the affordance-hotspot literature (docs/metrics.md); the paper reports",
              "none of them (–).", "", f"Test frames: {o['n']}; empty predicted regions: {o.get('empty', 0):.3f} of frames "
              "(each scored the image diagonal). Normalised by the image diagonal: "
              f"HD {o.get('hd_norm', float('nan')):.4f}, ASSD {o.get('assd_norm', float('nan')):.4f}.", "",
              "## Per tool-action pair (main model)", "",
              "| pair | n " + HEADER + " HD / diag | ASSD / diag |", "|---|---|---|---|---|---|---|---|---|"]
    for pair in PAIR_NAMES:
        p = full["per_pair"].get(pair)
        if p and p.get("n"):  # pairs with no test frames are left out
            lines.append(f"| {pair} | {p['n']} " + row_cells(p) + f" {p.get('hd_norm', 0):.4f} | {p.get('assd_norm', 0):.4f} |")
    lines += ["", "## Figures", "",
              f"- Data: ![contact sheet]({figures}/contact_sheet.png)",
              f"- Predictions (ground truth: green polygon; prediction: heat overlay, colour and opacity relative to each map's peak): ![predictions]({figures}/predictions.png)", ""]
    return "\n".join(lines)


ABLATION_VERDICT = {"below": "below (worse)", "within": "within", "above": "above (better)"}


def paired_cell(doc: dict, full_frames: list[dict] | None, name: str) -> str:
    """The variant minus the full model in PCK@0.1, the paired event bootstrap of their seed-mean
    per-frame values: 'diff [lo, hi] verdict'."""
    mine = seed_mean_frames(doc, name)
    if mine is None or full_frames is None:
        return "no per-frame records"
    d = paired_bootstrap(align_frames(full_frames, mine, "ablation_runs/full.json", name), full_frames, "pck@0.1")
    return f"{_diff_text(d, 'pck@0.1')} {ABLATION_VERDICT[d['verdict']]}"


def ablations_md(ablations: dict) -> str:
    full = ablations.get("full")
    pct = f"{LEVEL:.0%}"
    lines = ["# Ablations", "",
             "Each row: the paper's numbers (real data) with the relative change against the paper's",
             "full model, and this run's (mean ± sd over seeds) with the relative change against this",
             f"run's full model. 'Vs full' is the variant's PCK@0.1 minus the full model's and its {pct} interval",
             f"from a paired bootstrap over the test events ({BOOTSTRAP_DRAWS:,} resamples of the same events for",
             "both, each frame's value first averaged over the seeds): below, within or above 0. 'Beyond seed",
             "spread' compares the PCK@0.1 difference of the seed means with the sum of both seed sds.", ""]
    if full is None:
        return "\n".join(lines + ["No `full` variant was run.", ""])
    full_frames = seed_mean_frames(full, "ablation_runs/full.json")
    if full_frames is None:
        n_text = "no per-frame records of the full model: no paired intervals"
    else:
        b = bootstrap_mean(full_frames, "pck@0.1")
        n_text = f"paired over {b['events']} test events ({b['frames']} frames)"
    lines += [f"Full model here: {describe_run(full['runs'][next(iter(full['runs']))])}; "
              f"seeds {full['seeds']}; {n_text}.", ""]
    paper_full = paper_values("full model")
    full_run = full["runs"][next(iter(full["runs"]))]["run"]
    for title, variants in TABLES:
        lines += [f"## {title}", "", "| variant | source " + HEADER + f" PCK@0.1 vs full [{pct}] | PCK@0.1 beyond seed spread |",
                  "|---|---|---|---|---|---|---|---|---|"]
        lines.append("| full model | paper " + row_cells(paper_full) + " | |")
        lines.append("| full model | this run " + row_cells(full["mean"], std=full["std"]) + " | |")
        for v in variants:
            doc = ablations.get(v)
            prow = VARIANT_ROW.get(v)
            label = prow or OWN_LABEL.get(v) or f"{v} (not in the paper)"
            if doc is None and v == "text_minilm" and full_run.get("text_encoder") == "minilm":
                doc, label = full, f"{label} (= the full model here, which uses MiniLM)"
            if prow:
                lines.append(f"| {label} | paper " + row_cells(paper_values(prow), paper_full) + " | |")
            if doc is None:
                lines.append(f"| {label} | this run | not run | | | | | | |")
                continue
            cells = row_cells(doc["mean"], full["mean"], doc["std"])
            lines.append(f"| {label} | this run " + cells + f" {paired_cell(doc, full_frames, f'ablation_runs/{v}.json')} | "
                         f"{beyond_noise(doc, full, 'pck@0.1')} |")
        lines.append("")
    lines += ["## Variants", "", "| variant | overrides | decoder params | text | vision |", "|---|---|---|---|---|"]
    for v, doc in ablations.items():
        run = doc["runs"][next(iter(doc["runs"]))]["run"]
        lines.append(f"| {v} | `{json.dumps(doc['overrides'])}` | {run['parameters']:,} | "
                     f"{run['text_encoder']} ({run['text_weights']}) | {run['vision_encoder']}/{run['context']} ({run['vision_weights']}) |")
    lines.append("")
    return "\n".join(lines)


def ablation_chart(ablations: dict) -> str:
    """CSV of each variant's mean and sd PCK@0.1 (a bar chart in `dvc plots`; field names
    without '@' or '.', which DVC's Vega templates read as syntax)."""
    lines = ["variant,pck_0_1,pck_0_1_sd,dice,assd"]
    for v, doc in ablations.items():
        m, sd = doc["mean"], doc["std"]
        lines.append(f"{v},{m['pck@0.1']:.6f},{sd['pck@0.1']:.6f},{m['dice']:.6f},{m['assd']:.6f}")
    return "\n".join(lines) + "\n"
