"""affordtissue.evaluation.baselines (priors), affordtissue.evaluation.external (the external adapter), both commands,
and affordtissue.evaluation.figures."""

import csv
import json

import cv2
import h5py
import numpy as np
import pytest
import yaml
from conftest import repo_params

from affordtissue import cli
from affordtissue.config import TargetConfig, apply_overrides
from affordtissue.constants import PAIR_NAMES
from affordtissue.data.regions import RegionRule
from affordtissue.data.samples import STR_COLUMNS, SampleIndex, load_index, write_frames
from affordtissue.data.targets import gaussian_heatmap, polygon_heatmap, resize_heatmap
from affordtissue.evaluation.baselines import centre_prior, pair_prior
from affordtissue.evaluation.external import (
    ExternalError,
    external_heatmap,
    external_predictions,
    score_external,
)
from affordtissue.evaluation.figures import caption, figure_grid, overlay, peak_caption

RULE = RegionRule(0.5, "relative")

CFG = TargetConfig(sigma_scale=1.0, sigma_min_px=1.0, px=(8, 8))


def gauss(cx, cy, sigma, h, w):
    """Independent of targets.gaussian_heatmap: pixel (i, j) has centre (j + 0.5, i + 0.5)."""
    y, x = np.mgrid[0:h, 0:w] + 0.5
    return np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma**2))


def tiny_index(heatmaps, pairs, splits, views, frame=(20, 30), sigma=3.0, path="tiny.h5"):
    n = len(pairs)
    cols = {c: np.array([f"{c}{i}" for i in range(n)]) for c in STR_COLUMNS}
    cols.update(sample_id=np.array([f"s{i}" for i in range(n)]), split=np.array(splits), aug=np.array([""] * n))
    cols.update(pair=np.array(pairs), view=np.array(views), t0=np.zeros(n, int), onset=np.ones(n, int),
                first_frame=np.zeros(n, int))
    return SampleIndex(path=path, columns=cols, heatmaps=np.asarray(heatmaps, np.float32),
                       polygons=np.zeros((n, 4, 2), np.float32), centroids=np.full((n, 2), 10.0, np.float32),
                       sigmas=np.full(n, sigma, np.float32), frame_size=np.tile(np.array(frame, np.int32), (n, 1)),
                       frame_indices=np.zeros((n, 1), np.int32), attrs={})


def test_pair_prior_is_the_peak_normalised_mean_of_train_rows():
    a = np.zeros((4, 4)); a[1, 1] = 1.0
    b = np.zeros((4, 4)); b[1, 1] = 0.5; b[2, 3] = 1.0
    c = np.zeros((4, 4)); c[0, 0] = 0.8
    junk = np.full((4, 4), 9.0)  # an augmented view and a test row: must not enter the prior
    idx = tiny_index([a, b, c, junk, junk], pairs=[0, 0, 3, 0, 0], splits=["train"] * 4 + ["test"],
                     views=[0, 0, 0, 1, 0])
    prior = pair_prior(idx, idx.select("train", views=False), (4, 4))
    assert prior.shape == (6, 4, 4) and prior.dtype == np.float32
    np.testing.assert_allclose(prior[0], (a + b) / 2 / 0.75, rtol=1e-6)
    np.testing.assert_allclose(prior[3], c / 0.8, rtol=1e-6)
    overall = (a + b + c) / 3
    np.testing.assert_allclose(prior[1], overall / overall.max(), rtol=1e-6)  # no train rows: all-pairs mean
    assert pair_prior(idx, [0, 1], (8, 8)).shape == (6, 8, 8)


def test_centre_prior():
    # Per-axis fractions: sigma_y = 0.3 * 10 = 3 px, sigma_x = 0.1 * 20 = 2 px, centre (10, 5).
    y, x = np.mgrid[0:10, 0:20] + 0.5
    want = np.exp(-((x - 10) ** 2) / (2 * 2.0**2) - ((y - 5) ** 2) / (2 * 3.0**2))
    np.testing.assert_allclose(centre_prior(10, 20, (0.3, 0.1)), want, rtol=1e-5)
    np.testing.assert_allclose(centre_prior(9, 9, 0.25), gauss(4.5, 4.5, 2.25, 9, 9), rtol=1e-5)


def test_external_heatmap_polygon_mask_point(tmp_path):
    h, w = 10, 12
    # Square with corners 2..6: centroid (4, 4), RMS corner distance sqrt(8), sigma = 1.0 * sqrt(8).
    poly = [[2, 2], [6, 2], [6, 6], [2, 6]]
    np.testing.assert_allclose(external_heatmap({"polygon": poly}, (h, w), CFG), gauss(4, 4, np.sqrt(8), h, w), rtol=1e-5)
    np.testing.assert_allclose(external_heatmap({"polygon": json.dumps(poly), "mask": "", "point": None}, (h, w), CFG),
                               gauss(4, 4, np.sqrt(8), h, w), rtol=1e-5)
    # Mask rows 2-3, cols 4-7 (8 px): centroid (5.5 + 0.5, 2.5 + 0.5), sigma = sqrt(8 / pi).
    mask = np.zeros((h, w), np.uint8); mask[2:4, 4:8] = 255
    cv2.imwrite(str(tmp_path / "m.png"), mask)
    want = gauss(6.0, 3.0, np.sqrt(8 / np.pi), h, w)
    np.testing.assert_allclose(external_heatmap({"mask": "m.png"}, (h, w), CFG, base_dir=tmp_path), want, rtol=1e-5)
    np.testing.assert_allclose(external_heatmap({"mask": mask}, (h, w), CFG), want, rtol=1e-5)
    # sigma_min_px floors the mask sigma; an empty mask is an empty prediction.
    floored = TargetConfig(sigma_scale=0.1, sigma_min_px=2.0, px=(8, 8))
    np.testing.assert_allclose(external_heatmap({"mask": mask}, (h, w), floored), gauss(6.0, 3.0, 2.0, h, w), rtol=1e-5)
    assert not external_heatmap({"mask": np.zeros((h, w))}, (h, w), CFG).any()
    # Point: sigma_min_px (or point_sigma).
    np.testing.assert_allclose(external_heatmap({"point": [3.0, 7.5]}, (h, w), floored), gauss(3.0, 7.5, 2.0, h, w), rtol=1e-5)
    np.testing.assert_allclose(external_heatmap({"point": "[3, 7.5]"}, (h, w), floored, point_sigma=3.0),
                               gauss(3.0, 7.5, 3.0, h, w), rtol=1e-5)
    with pytest.raises(ExternalError, match="exactly one"):
        external_heatmap({"polygon": poly, "point": [1, 1]}, (h, w), CFG)
    with pytest.raises(ExternalError, match="mask.*10x12"):
        external_heatmap({"mask": np.zeros((5, 5))}, (h, w), CFG)


def write_store(path, n_train=4, n_test=3, frame=(24, 32), size=(8, 8)):
    """A decoded store in samples.py's layout: targets from square polygons, no real clips."""
    rng = np.random.default_rng(0)
    n = n_train + n_test
    H, W = frame
    cents = np.column_stack([rng.uniform(6, W - 6, n), rng.uniform(6, H - 6, n)]).astype(np.float32)
    half = rng.uniform(2, 5, n)
    sq = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float32)
    polys = (cents[:, None] + half[:, None, None] * sq).astype(np.float32)
    sig = np.maximum(0.5 * half * np.sqrt(2), 4.0).astype(np.float32)
    heat = np.stack([resize_heatmap(polygon_heatmap(p, H, W, 0.5, 4.0), *size) for p in polys])
    pairs = np.arange(n) % 6
    with h5py.File(path, "w") as f:
        write_frames(f, np.zeros((1, 4, 4, 3), np.uint8), np.zeros((n, 1), np.int32))
        f["heatmaps"] = heat.astype(np.float16)
        f["polygons"], f["centroids"], f["sigmas"] = polys, cents, sig
        f["frame_size"] = np.tile(np.array(frame, np.int32), (n, 1))
        f["frame_indices"] = np.zeros((n, 1), np.int32)
        g = f.create_group("index")
        strs = {"sample_id": [f"s{i}" for i in range(n)], "split": ["train"] * n_train + ["test"] * n_test}
        for c in STR_COLUMNS:
            g.create_dataset(c, data=strs.get(c, [f"{c}{i}" for i in range(n)]), dtype=h5py.string_dtype())
        for c, v in {"pair": pairs, "view": np.zeros(n), "t0": np.zeros(n), "onset": np.ones(n), "first_frame": np.zeros(n)}.items():
            g[c] = np.asarray(v, np.int64)
        f.attrs["params"] = json.dumps({})
    return load_index(path, TargetConfig(sigma_scale=0.5, sigma_min_px=4.0, px=size))


def write_params(path, threshold=0.5):
    params = apply_overrides(repo_params(), {"targets.sigma_scale": 0.5, "targets.sigma_min_px": 4.0,
                                             "targets.px": [8, 8], "eval.threshold": threshold,
                                             # a decoder grid that outputs 8x8 (load_params checks it)
                                             "clip.px": [16, 16]})
    path.write_text(yaml.safe_dump(params))


def test_baselines_command(tmp_path):
    write_store(tmp_path / "s.h5")
    write_params(tmp_path / "p.yaml")
    out, frames = tmp_path / "m" / "baselines.json", tmp_path / "m" / "baselines_frames.csv"
    assert cli.main(["baselines", "--params", str(tmp_path / "p.yaml"), "--samples", str(tmp_path / "s.h5"),
                     "--out", str(out), "--frames-out", str(frames)]) == 0
    res = json.loads(out.read_text())
    assert set(res) == {"pair_prior", "centre_prior"}
    for s in res.values():
        assert s["overall"]["n"] == 3 and list(s["per_pair"]) == list(PAIR_NAMES)
        assert 0 <= s["overall"]["dice"] <= 1 and s["overall"]["hd"] > 0
    # Every test frame of both priors, evaluate's CSV layout; their means are the summaries'.
    with open(frames, newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[:4] == ["baseline", "sample_id", "event_id", "pair"] and "pck@0.1" in rows[0]
    for name, s in res.items():
        mine = [r for r in rows if r["baseline"] == name]
        assert [r["sample_id"] for r in mine] == ["s4", "s5", "s6"]
        assert [r["pair"] for r in mine] == [PAIR_NAMES[k] for k in (4, 5, 0)]
        assert np.mean([float(r["assd"]) for r in mine]) == pytest.approx(s["overall"]["assd"], abs=1e-5)
    assert not list(out.parent.glob(".*tmp"))


def test_score_external_command_and_errors(tmp_path):
    idx = write_store(tmp_path / "s.h5")
    write_params(tmp_path / "p.yaml")
    test = idx.select("test", views=False)
    H, W = (int(v) for v in idx.frame_size[0])
    # Perfect polygons (the targets' own) score like the targets; one mask, one point.
    mask = np.zeros((H, W), np.uint8); mask[5:9, 10:20] = 1
    cv2.imwrite(str(tmp_path / "m.png"), mask)
    rows = [{"sample_id": "s4", "polygon": idx.polygons[4].tolist()},
            {"sample_id": "s5", "mask": "m.png"},
            {"sample_id": "s6", "point": idx.centroids[6].tolist()},
            {"sample_id": "s0", "point": [1, 1]}]  # a train sample: ignored
    pred = tmp_path / "molmo.jsonl"
    pred.write_text("".join(json.dumps(r) + "\n" for r in rows))
    targets = TargetConfig(sigma_scale=0.5, sigma_min_px=4.0, px=(8, 8))
    maps = external_predictions(pred, idx, test, targets)
    np.testing.assert_allclose(maps[0], gaussian_heatmap(idx.centroids[4], float(idx.sigmas[4]), H, W), atol=1e-5)
    assert maps[2].argmax() == np.ravel_multi_index((int(idx.centroids[6][1]), int(idx.centroids[6][0])), (H, W))
    s = score_external(pred, idx, targets, RULE)
    g = maps[0].astype(np.float64)  # soft Dice of a heatmap with itself is sum(g^2) / sum(g), not 1
    own = s["per_pair"][PAIR_NAMES[4]]
    assert own["dice"] == pytest.approx((g**2).sum() / g.sum(), abs=1e-5) and own["hd"] == 0.0 and own["pck@0.05"] == 1
    assert s["per_pair"][PAIR_NAMES[0]]["pck@0.05"] == 1.0  # the point at the centroid
    # CSV with JSON cells, through the CLI.
    csv_path = tmp_path / "sam3.csv"
    csv_path.write_text("sample_id,polygon,mask,point\n"
                        f"s4,\"{json.dumps(idx.polygons[4].tolist())}\",,\ns5,,m.png,\ns6,,,\"[3, 4]\"\n")
    out = tmp_path / "ext.json"
    assert cli.main(["score-external", "--predictions", str(csv_path), "--samples", str(tmp_path / "s.h5"),
                     "--params", str(tmp_path / "p.yaml"), "--name", "sam3", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["sam3"]["overall"]["n"] == 3

    def fails(lines, match, name="bad.jsonl"):
        f = tmp_path / name
        f.write_text("".join(json.dumps(r) + "\n" for r in lines))
        with pytest.raises(ExternalError, match=match) as e:
            external_predictions(f, idx, test, targets)
        assert name in str(e.value)

    good = rows[:3]
    fails([*good, {"sample_id": "nope", "point": [1, 1]}], r"row 4: field 'sample_id': unknown sample 'nope'")
    fails(good[:2], r"no prediction for 1 of 3.*s6")
    fails([good[0], good[1], {"sample_id": "s6", "point": [1, 1], "polygon": [[0, 0], [1, 0], [1, 1]]}],
          r"row 3 \(sample 's6'\).*exactly one")
    fails([good[0], good[1], {"sample_id": "s6"}], r"row 3 .*exactly one, got none")
    small = np.zeros((4, 4), np.uint8)
    cv2.imwrite(str(tmp_path / "small.png"), small)
    fails([good[0], {"sample_id": "s5", "mask": "small.png"}, good[2]], r"row 2 .*field 'mask'.*4x4")
    fails([*good, good[0]], r"row 4: field 'sample_id': 's4' already given in row 1")


def test_overlay_and_figure_grid(tmp_path):
    h, w = 40, 60
    frame = np.full((h, w, 3), 90, np.uint8)
    gt = gauss(20, 15, 5, h, w)
    pred = gauss(30, 20, 6, h, w)
    poly = np.array([[15, 10], [25, 10], [25, 20], [15, 20]], float)
    img = overlay(frame, pred[::2, ::2], RULE, poly)  # heatmap resized to the frame
    assert img.shape == (h, w, 3) and img.dtype == np.uint8 and (img != 90).any()
    rows = [[(frame, gt, pred, poly, "dissect-hook -1.0s"), (frame, gt, pred, poly, "-0.5s")],
            [(np.zeros((30, 30, 3), np.uint8), gt, pred, poly, "grasp-grasper")]]
    out = tmp_path / "fig" / "grid.png"
    grid = figure_grid(rows, out, RULE, cell_width=120)
    back = cv2.imread(str(out))
    assert back.shape == grid.shape and grid.shape[1] == 2 * 120 + 3 * 4
    assert figure_grid([], tmp_path / "empty.png", RULE).ndim == 3


@pytest.mark.parametrize("peak", [0.05, 1.0])
def test_overlay_tints_a_low_peak_map_as_visibly_as_a_high_one(peak):
    """The tint follows the heatmap over its own peak: a map peaking at 0.05 (a real video's
    low-confidence prediction) changes the pixels around its peak as much as one peaking at 1,
    not only along the region's contour."""
    h, w = 94, 154
    frame = np.full((h, w, 3), 120, np.uint8)
    hm = gauss(70, 40, 10, h, w) * peak
    img = overlay(frame, hm, RULE)
    change = np.abs(img.astype(int) - frame).sum(axis=2)
    core = hm >= 0.8 * peak  # inside the region, away from its contour
    assert change[core].mean() > 100, change[core].mean()  # of 3 x 255
    far = hm < 1e-3 * peak
    assert change[far].max() <= 3
    ref = overlay(frame, gauss(70, 40, 10, h, w), RULE)
    np.testing.assert_array_equal(img, ref)  # the same picture whatever the peak
    blank = overlay(frame, np.zeros((h, w), np.float32), RULE)
    np.testing.assert_array_equal(blank, frame)  # a zero map tints nothing


def test_overlay_caption_names_the_peak():
    hm = gauss(70, 40, 10, 94, 154) * 0.05
    assert peak_caption(hm) == "tint = heatmap / peak 0.050"
    img = caption(np.full((94, 154, 3), 200, np.uint8), peak_caption(hm))
    assert (img[-6:, :40] != 200).any() and (img[:60] == 200).all()
