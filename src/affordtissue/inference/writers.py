"""The outputs of `affordtissue predict`, written into one folder built beside its final place
and renamed there only when complete (so a failure leaves nothing behind): `heatmaps.npy`
(T, H, W) float16 probabilities (or `heatmaps.h5` with a `frames` dataset), `regions.json` (per
frame: the region polygon under the checkpoint's region rule, its area, the peak and its
probability) and `overlay.mp4` (or `overlay/<frame>.png`). An overlay frame tints the heatmap
divided by that frame's own peak (`figures.overlay`) and says so in a caption with the peak
probability, so a low-peak map stays visible and its level stays readable.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

from affordtissue.data.regions import RegionRule, region_record
from affordtissue.data.targets import resize_heatmap
from affordtissue.inference.predictor import FramePrediction, PredictError
from affordtissue.io.atomic import replacing


def _frames_json(doc: dict) -> str:
    """JSON with one line per frame record (a long video stays greppable)."""
    head = json.dumps({k: v for k, v in doc.items() if k != "frames"}, indent=1)[:-2]
    body = ",\n".join("  " + json.dumps(r) for r in doc["frames"])
    return head + ',\n "frames": [\n' + body + "\n ]\n}\n"


def check_output(out, overwrite: bool) -> Path:
    """`out` as a Path; FileExistsError when it holds something and `overwrite` is not set."""
    out = Path(out)
    if out.exists() and not (out.is_dir() and not any(out.iterdir())) and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it")
    return out


def write_prediction(predictions: Iterable[FramePrediction], out, rule: RegionRule, *,
                     heatmap_format: str = "npy", overlay: str = "mp4", fps: float | None = None,
                     meta: dict | None = None, overwrite: bool = False, overlay_fps: float | None = None) -> dict:
    """Write heatmaps, regions.json (regions under `rule`) and an overlay for a stream of
    predictions into folder `out`; returns the regions record.

    Everything is built in a temporary folder beside `out` and renamed into place at the end,
    so an error (a bad video, an interrupt) leaves no partial output. The overlay video plays at
    `overlay_fps` (the rate of the predicted frames: fps / N for every N-th frame; default fps),
    each frame captioned with the pair, its time and the peak.
    """
    from affordtissue.evaluation.figures import caption, peak_caption, write_png
    from affordtissue.evaluation.figures import overlay as draw_overlay

    if heatmap_format not in ("npy", "h5"):
        raise ValueError(f"heatmap format {heatmap_format!r}; choose npy or h5")
    if overlay not in ("mp4", "png", "none"):
        raise ValueError(f"overlay {overlay!r}; choose mp4, png or none")
    out = check_output(out, overwrite)
    writer = None
    with replacing(out, folder=True) as work:
        try:
            lowres, frames_idx, records, size = [], [], [], None
            for p in predictions:
                # regions from the map as stored (float16) and read back: one consistent record
                low = p.probs.astype(np.float16)
                hm = resize_heatmap(low.astype(np.float32), *p.frame.shape[:2])
                if size is None:
                    size = hm.shape
                rec = {"frame": int(p.t0), **region_record(hm, rule)}
                if fps:
                    rec["time_s"] = round(p.t0 / fps, 4)
                records.append(rec)
                lowres.append(low)
                frames_idx.append(int(p.t0))
                if overlay != "none":
                    pair = f"{meta['action']}-{meta['tool']} " if meta and "tool" in meta else ""
                    when = f"t {p.t0 / fps:.2f} s" if fps else f"frame {p.t0}"
                    img = caption(draw_overlay(p.frame, hm, rule), f"{pair}{when}, {peak_caption(hm)}")
                    if overlay == "png":
                        write_png(work / "overlay" / f"{p.t0:06d}.png", img)
                    else:
                        if writer is None:
                            writer = cv2.VideoWriter(str(work / "overlay.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                                                     float(overlay_fps or fps or 25.0), (size[1], size[0]))
                            if not writer.isOpened():
                                raise RuntimeError(f"cannot open an mp4 writer in {work}")
                        writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        finally:
            if writer is not None:
                writer.release()
        if not records:
            raise PredictError("no frames were predicted")
        # The decoder-size maps (read_heatmaps resizes them to the frame).
        (height, width), low = size, np.stack(lowres).astype(np.float16)
        if heatmap_format == "npy":
            np.save(work / "heatmaps.npy", low)
        else:
            import h5py

            with h5py.File(work / "heatmaps.h5", "w") as f:
                f.create_dataset("heatmaps", data=low, chunks=(1, *low.shape[1:]), compression="gzip",
                                 compression_opts=4)
                f.create_dataset("frames", data=np.array(frames_idx, np.int64))
                f.attrs["threshold"] = rule.threshold
                f.attrs["threshold_mode"] = rule.mode
                f.attrs["frame_size"] = [int(height), int(width)]
                f.attrs["meta"] = json.dumps(meta or {})
        doc = {**(meta or {}), **rule.as_dict(), "frame_size": [int(height), int(width)],
               "heatmap_size": [int(v) for v in low.shape[1:]], "heatmaps": f"heatmaps.{heatmap_format}",
               "frames": records}
        (work / "regions.json").write_text(_frames_json(doc))
    return doc


def read_heatmaps(folder, full_size: bool = True) -> np.ndarray:
    """The heatmaps a `write_prediction` folder holds, (T, H, W) float32 at the frame size
    (`targets.resize_heatmap`, as the predictor resizes), or (T, h, w) as stored with
    full_size False."""
    folder = Path(folder)
    doc = json.loads((folder / "regions.json").read_text())
    path = folder / doc["heatmaps"]
    if path.suffix == ".h5":
        import h5py

        with h5py.File(path, "r") as f:
            low = f["heatmaps"][:]
    else:
        low = np.load(path)
    low = low.astype(np.float32)
    if not full_size:
        return low
    H, W = doc["frame_size"]
    return np.stack([resize_heatmap(m, H, W) for m in low]) if len(low) else np.zeros((0, H, W), np.float32)
