"""reports/results.md and reports/ablations.md: this run next to the paper's tables."""

from __future__ import annotations

import json
from pathlib import Path

from affordtissue.constants import PAIR_NAMES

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


def results_md(full: dict, baselines: dict | None, ablations: dict, externals: dict, figures: str) -> str:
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
    lines += ["", "SIM (histogram intersection, higher is better), NSS (higher) and KLD (lower) are the",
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


def ablations_md(ablations: dict) -> str:
    full = ablations.get("full")
    lines = ["# Ablations", "",
             "Each row: the paper's numbers (real data) with the relative change against the paper's",
             "full model, and this run's (mean ± sd over seeds) with the relative change against this",
             "run's full model. 'Beyond spread' compares the PCK@0.1 difference with the sum of both",
             "seed spreads.", ""]
    if full is None:
        return "\n".join(lines + ["No `full` variant was run.", ""])
    lines += [f"Full model here: {describe_run(full['runs'][next(iter(full['runs']))])}; "
              f"seeds {full['seeds']}.", ""]
    paper_full = paper_values("full model")
    full_run = full["runs"][next(iter(full["runs"]))]["run"]
    for title, variants in TABLES:
        lines += [f"## {title}", "", "| variant | source " + HEADER + " PCK@0.1 beyond spread |",
                  "|---|---|---|---|---|---|---|---|"]
        lines.append("| full model | paper " + row_cells(paper_full) + " |")
        lines.append("| full model | this run " + row_cells(full["mean"], std=full["std"]) + " |")
        for v in variants:
            doc = ablations.get(v)
            prow = VARIANT_ROW.get(v)
            label = prow or OWN_LABEL.get(v) or f"{v} (not in the paper)"
            if doc is None and v == "text_minilm" and full_run.get("text_encoder") == "minilm":
                doc, label = full, f"{label} (= the full model here, which uses MiniLM)"
            if prow:
                lines.append(f"| {label} | paper " + row_cells(paper_values(prow), paper_full) + " |")
            if doc is None:
                lines.append(f"| {label} | this run | not run | | | | | |")
                continue
            cells = row_cells(doc["mean"], full["mean"], doc["std"])
            lines.append(f"| {label} | this run " + cells + f" {beyond_noise(doc, full, 'pck@0.1')} |")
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
