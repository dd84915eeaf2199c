"""affordtissue.evaluation.metrics against MONAI and hand-computed cases."""

import json
import math
import warnings

import numpy as np
import pytest
from scipy import ndimage

from affordtissue.constants import PAIR_NAMES
from affordtissue.data.targets import gaussian_heatmap, resize_heatmap
from affordtissue.evaluation.metrics import (
    METRIC_KEYS,
    boundary_distances,
    kld,
    nss,
    score_frame,
    score_frames,
    sim,
    summarize,
)

TOL = 1e-4  # px; MONAI computes its distances in float32


def monai_hd_assd(pred_region: np.ndarray, target_region: np.ndarray) -> tuple[float, float]:
    torch = pytest.importorskip("torch")
    metrics = pytest.importorskip("monai.metrics")
    p = torch.from_numpy(pred_region[None, None].astype(np.float32))
    g = torch.from_numpy(target_region[None, None].astype(np.float32))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        hd = metrics.compute_hausdorff_distance(p, g, include_background=True).item()
        assd = metrics.compute_average_surface_distance(p, g, include_background=True, symmetric=True).item()
    return hd, assd


def random_maps(rng, n):
    """Pairs of soft maps in [0, 1] whose >= 0.5 regions are blobs, holes, several components."""
    out = []
    while len(out) < n:
        h, w = (int(v) for v in rng.integers(2, 48, 2))
        maps = []
        for _ in range(2):
            a = ndimage.gaussian_filter(rng.random((h, w)), rng.uniform(0.5, 4.0))
            q = np.quantile(a, rng.uniform(0.2, 0.98))
            maps.append(np.clip(0.5 + (a - q) * 10, 0, 1))
        if all((m >= 0.5).any() for m in maps):
            out.append(tuple(maps))
    return out


def special_regions():
    """Touching-border, full-frame and one-pixel regions (H, W = 9, 13)."""
    z = lambda: np.zeros((9, 13), bool)  # noqa: E731
    cases = []
    full = np.ones((9, 13), bool)
    left = z(); left[:, :3] = True                     # a whole border column band
    corner = z(); corner[:4, :5] = True                # the top-left corner
    bottom_right = z(); bottom_right[6:, 9:] = True
    px_mid = z(); px_mid[4, 6] = True
    px_corner = z(); px_corner[0, 0] = True
    px_edge = z(); px_edge[8, 5] = True
    ring = z(); ring[1:8, 2:11] = True; ring[3:6, 4:9] = False
    row = z(); row[0, :] = True                        # one-pixel-thick, along the border
    cases += [(full, left), (left, full), (corner, bottom_right), (full, full), (px_mid, px_corner),
              (px_corner, px_corner), (px_edge, ring), (ring, corner), (row, px_mid), (full, px_mid),
              (row, bottom_right), (px_mid, full)]
    return cases


@pytest.mark.parametrize("seed", [0, 1])
def test_hd_assd_match_monai_on_random_shapes(seed):
    rng = np.random.default_rng(seed)
    for pred, target in random_maps(rng, 40):
        rec = score_frame(pred, target, (0.5, 0.5), threshold=0.5)
        hd, assd = monai_hd_assd(pred >= 0.5, target >= 0.5)
        assert rec["hd"] == pytest.approx(hd, abs=TOL)
        assert rec["assd"] == pytest.approx(assd, abs=TOL)
        assert rec["empty"] == 0.0


def test_hd_assd_match_monai_on_border_and_single_pixel_regions():
    for p, g in special_regions():
        hd, assd = boundary_distances(p, g)
        m_hd, m_assd = monai_hd_assd(p, g)
        assert hd == pytest.approx(m_hd, abs=TOL), (p.astype(int), g.astype(int))
        assert assd == pytest.approx(m_assd, abs=TOL)


def test_hand_computed_distances():
    a = np.zeros((10, 10), bool); a[2, 3] = True
    b = np.zeros((10, 10), bool); b[5, 7] = True
    assert boundary_distances(a, b) == (5.0, 5.0)
    # A 3x3 square's boundary is its 8 outer pixels; the single centre pixel is 1 or sqrt(2) away.
    sq = np.zeros((10, 10), bool); sq[3:6, 3:6] = True
    c = np.zeros((10, 10), bool); c[4, 4] = True
    hd, assd = boundary_distances(sq, c)
    assert hd == pytest.approx(math.sqrt(2))
    assert assd == pytest.approx((4 * 1 + 4 * math.sqrt(2) + 1) / 9)  # the pixel is 1 from the ring
    # Identical regions: zero. A full frame's boundary is the frame's outer ring (border = background).
    assert boundary_distances(sq, sq) == (0.0, 0.0)
    full = np.ones((5, 5), bool)
    centre = np.zeros((5, 5), bool); centre[2, 2] = True
    want_assd = (4 * 2 + 8 * math.sqrt(5) + 4 * math.sqrt(8) + 2) / 17
    assert boundary_distances(full, centre) == pytest.approx((math.sqrt(8), want_assd))


def test_soft_dice_hand_computed():
    pred = np.array([[1.0, 0.0], [0.5, 0.0]])
    target = np.array([[1.0, 1.0], [0.0, 0.0]])
    assert score_frame(pred, target, (0.5, 0.5))["dice"] == pytest.approx(2 * 1.0 / (1.5 + 2.0))
    assert score_frame(target, target, (0.5, 0.5))["dice"] == pytest.approx(1.0)
    assert score_frame(np.zeros((2, 2)), np.zeros((2, 2)), (0.5, 0.5))["dice"] == 0.0


def test_pck_hand_computed():
    h, w = 100, 200  # max(H, W) = 200: PCK@0.05 radius 10 px, PCK@0.1 radius 20 px
    pred = np.zeros((h, w), np.float32)
    pred[50, 60] = 1.0  # predicted point: pixel centre (60.5, 50.5)
    target = gaussian_heatmap((60.5, 50.5), 5.0, h, w)
    for centroid, hits in [((70.5, 50.5), (1.0, 1.0)),        # exactly 10 px: inclusive
                           ((60.5, 50.5 + 15), (0.0, 1.0)),
                           ((60.5 + 15, 50.5 + 20), (0.0, 0.0)),  # 25 px
                           ((60.5, 50.5), (1.0, 1.0))]:
        rec = score_frame(pred, target, centroid)
        assert (rec["pck@0.05"], rec["pck@0.1"]) == hits, centroid
    # Ties go to the first maximum in raster order.
    flat = np.full((h, w), 0.3, np.float32)
    assert score_frame(flat, target, (0.5, 0.5))["pck@0.05"] == 1.0


def test_empty_prediction_scores_the_diagonal():
    h, w = 30, 40
    target = gaussian_heatmap((20.0, 15.0), 4.0, h, w)
    pred = np.full((h, w), 0.49, np.float32)  # absolute threshold: an unsure map is empty
    rec = score_frame(pred, target, (20.0, 15.0), threshold=0.5)
    assert rec["empty"] == 1.0
    assert rec["hd"] == rec["assd"] == pytest.approx(50.0)
    assert rec["hd_norm"] == rec["assd_norm"] == pytest.approx(1.0)
    # An empty target region scores the diagonal too, without counting as an empty prediction.
    rec = score_frame(target, np.zeros((h, w)), (20.0, 15.0))
    assert (rec["hd"], rec["empty"]) == (pytest.approx(50.0), 0.0)
    rec = score_frame(target, target, (20.0, 15.0))
    assert (rec["hd"], rec["assd"], rec["empty"]) == (0.0, 0.0, 0.0)
    assert set(rec) == set(METRIC_KEYS)


def test_score_frames_matches_per_frame_path():
    rng = np.random.default_rng(3)
    sizes = np.array([[48, 64], [30, 50], [48, 64]])
    centroids = np.array([[20.0, 30.0], [10.0, 12.5], [60.0, 2.0]])
    sigmas = np.array([6.0, 3.0, 8.0])
    preds = rng.random((3, 14, 14)).astype(np.float32)
    square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    polygons = centroids[:, None, :] + 5 * square[None]
    recs = score_frames(preds, polygons, centroids, sigmas, sizes, threshold=0.6)
    for i, rec in enumerate(recs):
        h, w = sizes[i]
        want = score_frame(resize_heatmap(preds[i], h, w), gaussian_heatmap(centroids[i], sigmas[i], h, w),
                           centroids[i], threshold=0.6)
        assert rec == pytest.approx(want)
    with pytest.raises(ValueError, match="sigmas"):
        score_frames(preds, polygons, centroids, sigmas[:2], sizes)


def test_summarize_structure_and_values():
    recs = [dict.fromkeys(METRIC_KEYS, 0.0) for _ in range(3)]
    recs[0].update(dice=0.3, hd=10.0, empty=1.0)
    recs[1].update(dice=0.6, hd=20.0)
    recs[2].update(dice=1.0 / 3.0, hd=30.0)
    s = summarize(recs, [0, "dissect-hook", 4])
    json.dumps(s)
    assert s["overall"]["n"] == 3
    assert s["overall"]["dice"] == round((0.3 + 0.6 + 1 / 3) / 3, 6)
    assert s["overall"]["empty"] == pytest.approx(1 / 3, abs=1e-6)
    assert list(s["per_pair"]) == list(PAIR_NAMES)
    assert s["per_pair"]["dissect-hook"]["n"] == 2 and s["per_pair"]["dissect-hook"]["hd"] == 15.0
    assert s["per_pair"]["clip-clipper"] == {**{k: pytest.approx(v) for k, v in recs[2].items()}, "n": 1}
    assert s["per_pair"]["cut-scissors"]["n"] == 0 and s["per_pair"]["cut-scissors"]["dice"] is None
    with pytest.raises(ValueError, match="unknown pair"):
        summarize(recs[:1], ["hook-dissect"])


def test_non_finite_prediction_is_an_error():
    pred = np.zeros((4, 4), np.float32)
    pred[1, 2] = np.nan
    with pytest.raises(ValueError, match="pred has 1 non-finite"):
        score_frame(pred, np.zeros((4, 4)), (0.5, 0.5))


def test_relative_threshold_normalises_the_prediction():
    """relative=True: the region is pred >= threshold * max(pred), so a faint map has a region."""
    from affordtissue.data.targets import gaussian_heatmap

    g = gaussian_heatmap((50.0, 40.0), 8.0, 100, 120)
    faint = 0.3 * g  # never reaches 0.5: empty in absolute mode
    absolute = score_frame(faint, g, (50.0, 40.0), 0.5, relative=False)
    relative = score_frame(faint, g, (50.0, 40.0), 0.5, relative=True)
    assert absolute["empty"] == 1.0 and absolute["hd"] == pytest.approx(np.hypot(100, 120))
    assert relative["empty"] == 0.0 and relative["hd"] == 0.0 and relative["assd"] == 0.0
    assert relative["dice"] == absolute["dice"]


# ----------------------------------------------------------------------------- saliency metrics
# Expected values below are worked out by hand from the definitions (docs/metrics.md), not by
# calling the code under test.

EPS = 2.2204e-16  # the MIT benchmark's (MATLAB) eps


def test_sim_hand_computed():
    # P = [.75, .25, 0, 0], Q = [.5, .5, 0, 0]: min = [.5, .25, 0, 0]
    assert sim(np.array([[3.0, 1.0], [0.0, 0.0]]), np.array([[1.0, 1.0], [0.0, 0.0]])) == pytest.approx(0.75)
    # P = [.5, 0, .25, .25], Q = [.5, .5, 0, 0]: min = [.5, 0, 0, 0]
    assert sim(np.array([[2.0, 0.0], [1.0, 1.0]]), np.array([[1.0, 1.0], [0.0, 0.0]])) == pytest.approx(0.5)
    # 3x3: P is all at the centre; Q = centre 2/6, four neighbours 1/6 each.
    pred = np.zeros((3, 3)); pred[1, 1] = 9.0
    target = np.array([[0.0, 1.0, 0.0], [1.0, 2.0, 1.0], [0.0, 1.0, 0.0]])
    assert sim(pred, target) == pytest.approx(1 / 3)
    assert sim(target, target) == pytest.approx(1.0)
    # Disjoint supports: no overlap.
    assert sim(np.array([[0.0, 0.0], [0.0, 1.0]]), np.array([[1.0, 0.0], [0.0, 0.0]])) == 0.0


def test_kld_hand_computed():
    q = np.array([[1.0, 1.0], [0.0, 0.0]])  # Q = [.5, .5, 0, 0]
    # P = [.75, .25, 0, 0]: .5 log(.5 / .75) + .5 log(.5 / .25) = .5 log(4 / 3)
    assert kld(np.array([[3.0, 1.0], [0.0, 0.0]]), q) == pytest.approx(0.5 * math.log(4 / 3), rel=1e-9)
    # Uniform P = .25: 2 x .5 log(.5 / .25) = log 2
    assert kld(np.full((2, 2), 0.7), q) == pytest.approx(math.log(2), rel=1e-9)
    # P = [.5, 0, .25, .25]: .5 log(1) + .5 log(.5 / eps); the zero-Q pixels add nothing.
    assert kld(np.array([[2.0, 0.0], [1.0, 1.0]]), q) == pytest.approx(0.5 * math.log(0.5 / EPS), rel=1e-9)
    # 3x3: P = 1 at the centre; Q = 1/3 there, 1/6 at four pixels where P = 0.
    pred = np.zeros((3, 3)); pred[1, 1] = 9.0
    target = np.array([[0.0, 1.0, 0.0], [1.0, 2.0, 1.0], [0.0, 1.0, 0.0]])
    want = (1 / 3) * math.log(1 / 3) + 4 * (1 / 6) * math.log((1 / 6) / EPS)
    assert kld(pred, target) == pytest.approx(want, rel=1e-9)
    assert kld(target, target) == pytest.approx(0.0, abs=1e-12)


def test_nss_hand_computed():
    pred = np.array([[3.0, 1.0], [0.0, 0.0]])  # mean 1, deviations [2, 0, -1, -1], std sqrt(6 / 4)
    std = math.sqrt(1.5)
    # Fixations at half the target's maximum: 1.0 and 0.6 (>= 0.5).
    assert nss(pred, np.array([[1.0, 0.6], [0.2, 0.0]])) == pytest.approx((2 + 0) / 2 / std)
    # Relative to the peak: max 0.8, so 0.8 and 0.45 (>= 0.4) are fixations, 0.3 is not.
    assert nss(pred, np.array([[0.8, 0.3], [0.45, 0.0]])) == pytest.approx((2 - 1) / 2 / std)
    # 3x3: mean 1, deviations 8 at the centre and -1 at eight pixels: std sqrt(72 / 9) = 2 sqrt 2.
    p3 = np.zeros((3, 3)); p3[1, 1] = 9.0
    t3 = np.array([[0.0, 0.3, 0.0], [0.3, 1.0, 0.3], [0.0, 0.3, 0.0]])  # only the centre >= 0.5
    assert nss(p3, t3) == pytest.approx(8 / (2 * math.sqrt(2)))
    # A prediction high where the target is not: negative.
    assert nss(p3, 1.0 - t3) == pytest.approx(-1 / (2 * math.sqrt(2)))


def test_saliency_degenerate_maps_are_defined():
    q = np.array([[1.0, 1.0], [0.0, 0.0]])
    zero = np.zeros((2, 2))
    # All-zero prediction: no mass, P = 0. SIM 0, NSS 0, KLD the formula's worst case.
    assert sim(zero, q) == 0.0 and nss(zero, q) == 0.0
    assert kld(zero, q) == pytest.approx(2 * 0.5 * math.log(0.5 / EPS), rel=1e-9)
    # Constant prediction: NSS 0 (std 0); SIM and KLD see the uniform distribution.
    flat = np.full((2, 2), 0.3)
    assert nss(flat, q) == 0.0 and sim(flat, q) == pytest.approx(0.5)
    # A float32 constant over a frame, whose float64 mean is not exactly the value: still 0, no NaN.
    big = np.full((480, 640), 0.1, np.float32)
    t = gaussian_heatmap((300.0, 200.0), 20.0, 480, 640)
    assert nss(big, t) == 0.0
    # All-zero target: no fixations, no mass.
    assert (sim(q, zero), kld(q, zero), nss(q, zero)) == (0.0, 0.0, 0.0)
    assert (sim(zero, zero), kld(zero, zero), nss(zero, zero)) == (0.0, 0.0, 0.0)
    for rec in (score_frame(zero, q, (0.5, 0.5)), score_frame(flat, q, (0.5, 0.5)), score_frame(q, zero, (0.5, 0.5))):
        assert all(math.isfinite(rec[k]) for k in ("sim", "nss", "kld"))
    with pytest.raises(ValueError, match="pred has 1 negative"):
        sim(np.array([[1.0, -0.1], [0.0, 0.0]]), q)


def test_saliency_invariances():
    rng = np.random.default_rng(7)
    for pred, target in random_maps(rng, 20):
        pred = pred + 0.01  # never all zero
        base = (sim(pred, target), kld(pred, target), nss(pred, target))
        for c in (1e-3, 0.37, 5.0):
            assert sim(c * pred, target) == pytest.approx(base[0], rel=1e-9, abs=1e-12)
            assert kld(c * pred, target) == pytest.approx(base[1], rel=1e-9, abs=1e-12)
        for a, b in ((0.37, 0.2), (5.0, -3.0), (1.0, 100.0)):
            assert nss(a * pred + b, target) == pytest.approx(base[2], rel=1e-7, abs=1e-9)
        # The target's scale does not matter to any of them either (its peak defines the fixations).
        assert sim(pred, 0.5 * target) == pytest.approx(base[0], rel=1e-9, abs=1e-12)
        assert nss(pred, 0.5 * target) == pytest.approx(base[2], rel=1e-9, abs=1e-12)
        assert 0.0 <= base[0] <= 1.0 + 1e-12 and base[1] >= -1e-12


def test_saliency_metrics_rank_a_good_prediction_above_a_bad_one():
    h, w = 60, 80
    target = gaussian_heatmap((30.0, 25.0), 5.0, h, w)
    near = gaussian_heatmap((32.0, 26.0), 6.0, h, w)
    far = gaussian_heatmap((70.0, 50.0), 6.0, h, w)
    good, bad = score_frame(near, target, (30.0, 25.0)), score_frame(far, target, (30.0, 25.0))
    assert good["sim"] > bad["sim"] and good["nss"] > bad["nss"] and good["kld"] < bad["kld"]
    assert {k: good[k] for k in ("sim", "nss", "kld")} == {"sim": sim(near, target), "nss": nss(near, target),
                                                             "kld": kld(near, target)}
    perfect = score_frame(target, target, (30.0, 25.0))
    assert perfect["sim"] == pytest.approx(1.0) and perfect["kld"] == pytest.approx(0.0, abs=1e-9)
    assert perfect["nss"] > 0


def test_summaries_average_the_saliency_metrics():
    recs = [dict.fromkeys(METRIC_KEYS, 0.0) for _ in range(2)]
    recs[0].update(sim=0.2, nss=1.0, kld=3.0)
    recs[1].update(sim=0.4, nss=2.0, kld=1.0)
    s = summarize(recs, [0, 0])["overall"]
    assert (s["sim"], s["nss"], s["kld"]) == (pytest.approx(0.3), pytest.approx(1.5), pytest.approx(2.0))


def test_results_table_has_saliency_columns_with_dashes_for_the_paper():
    from affordtissue.evaluation.report import ablations_md, results_md

    def block(dice, sim_v):
        return {**dict.fromkeys(METRIC_KEYS, 0.5), "dice": dice, "sim": sim_v, "nss": 1.25, "kld": 2.5, "n": 4}

    full = {"overall": block(0.2, 0.4), "per_pair": {PAIR_NAMES[0]: block(0.2, 0.4)},
            "model": {"text_encoder": "minilm", "decoder": "fusion"}}
    run = {"text_encoder": "minilm", "text_weights": "x", "vision_encoder": "pixels", "vision_weights": "y",
           "context": "clip", "parameters": 10}
    ablations = {"full": {"seeds": [0, 1], "overrides": {}, "mean": block(0.3, 0.5),
                          "std": {**dict.fromkeys(METRIC_KEYS, 0.0), "sim": 0.01}, "runs": {"0": {"run": run}}}}
    old = {k: v for k, v in block(0.1, 0.1).items() if k not in ("sim", "nss", "kld")}  # metrics from before
    baselines = {"pair_prior": {"overall": block(0.1, 0.3)}, "centre_prior": {"overall": old}}
    md = results_md(full, baselines, ablations, {}, "figures")
    table = [line for line in md.splitlines() if line.startswith("| ")][:9]
    header, sep = table[0], md.splitlines()[md.splitlines().index(table[0]) + 1]
    assert header.endswith("| ASSD px | SIM | NSS | KLD |") and sep.count("|") == header.count("|") == 11
    rows = {line.split(" | ")[0][2:] + " / " + line.split(" | ")[1]: line for line in table[1:]}
    assert all(line.count("|") == 11 for line in table)
    assert rows["full model / paper"].endswith("| – | – | – |")
    main = "main model (`fusion` decoder, `minilm` + `None`; seed of `train.seed`) / this run"
    base = "ablation base (`None` decoder, `minilm` + `pixels`; `ablations.base`), 2 seeds mean ± sd / this run"
    assert rows[main].endswith("| 0.400 | 1.25 | 2.50 |")
    assert rows[base].endswith("| 0.500 ± 0.010 | 1.25 ± 0.00 | 2.50 ± 0.00 |")
    assert rows["pair prior baseline / this run"].endswith("| 0.300 | 1.25 | 2.50 |")
    assert rows["centre prior baseline / this run"].endswith("| – | – | – |")  # no saliency keys: dashes
    # The ablation tables keep the paper's five columns.
    assert "SIM" not in ablations_md(ablations)


def test_results_name_a_cross_attention_main_model_and_the_ablation_base_apart():
    """After `dvc exp run -S decoder=cross_attn`: the single-seed row is the cross-attention main
    model, the seeds row the adaLN ablation base, and the report says they differ."""
    from affordtissue.evaluation.report import results_md

    def block(pck):
        return {**dict.fromkeys(METRIC_KEYS, 0.5), "pck@0.1": pck, "n": 4}

    model = {"text_encoder": "minilm", "text_weights": "w", "vision_encoder": "efficientnet_lite0",
             "vision_weights": "imagenet", "decoder": "cross_attn"}
    full = {"overall": block(0.715), "per_pair": {}, "model": model}
    base_run = {**model, "decoder": "adaln"}
    ablations = {"full": {"seeds": [0, 1, 2], "mean": block(0.751), "std": dict.fromkeys(METRIC_KEYS, 0.014),
                          "runs": {"0": {"run": base_run}}}}
    md = results_md(full, None, ablations, {}, "figures")
    rows = [line for line in md.splitlines() if "| this run " in line]
    main = next(r for r in rows if "0.715" in r)
    base = next(r for r in rows if "0.751" in r)
    assert main.startswith("| main model (`cross_attn` decoder") and "adaln" not in main
    assert base.startswith("| ablation base (`adaln` decoder") and "3 seeds mean ± sd" in base
    assert not any(r.startswith("| full model") for r in rows)
    assert "is not the ablation matrix's base" in md and "decoder `cross_attn`" in md
    # the same decoder: no such note
    ablations["full"]["runs"]["0"]["run"] = model
    assert "is not the ablation matrix's base" not in results_md(full, None, ablations, {}, "figures")


# ---- event-bootstrap intervals in the reports (evaluation.report with evaluation.intervals) ----


def _frames(pck, assd):
    """Per-frame records of events e0.. with pck[i, k], assd[i, k] on frame k of event i."""
    return [{"sample_id": f"e{i}@{k}", "event_id": f"e{i}", "pck@0.1": float(pck[i, k]), "assd": float(assd[i, k])}
            for i in range(pck.shape[0]) for k in range(pck.shape[1])]


def _shift(records, metric, by):
    return [dict(r, **{metric: r[metric] + by}) for r in records]


def _runs_doc(per_seed, mean_pck, run):
    block = {**dict.fromkeys(METRIC_KEYS, 0.5), "pck@0.1": mean_pck, "n": len(next(iter(per_seed.values())))}
    return {"seeds": [int(s) for s in per_seed], "overrides": {}, "mean": block,
            "std": {**dict.fromkeys(METRIC_KEYS, 0.02), "assd": 0.75},
            "runs": {s: {"run": run, "frames": f} for s, f in per_seed.items()}}


RUN = {"text_encoder": "minilm", "text_weights": "x", "vision_encoder": "pixels", "vision_weights": "y",
       "context": "clip", "parameters": 10, "decoder": "adaln"}


def test_results_show_event_intervals_and_paired_verdicts_against_the_priors():
    from affordtissue.evaluation.intervals import bootstrap_mean
    from affordtissue.evaluation.report import results_md

    rng = np.random.default_rng(3)
    pck, assd = (rng.random((20, 4)) < 0.7).astype(float), rng.uniform(5, 30, (20, 4))
    main = _frames(pck, assd)
    # Known answers: the pair prior 0.2 below the model in PCK@0.1 on every frame, the centre prior
    # 5 px above it in ASSD: each paired interval is that constant exactly.
    frames = {"main": main, "pair_prior": _shift(main, "pck@0.1", -0.2), "centre_prior": _shift(main, "assd", 5.0)}
    seeds = {"0": _frames(pck, assd), "1": _frames(1 - pck, assd + 1)}
    ablations = {"full": _runs_doc(seeds, 0.5, RUN)}
    full = {"overall": {**dict.fromkeys(METRIC_KEYS, 0.5), "n": 80}, "per_pair": {}, "model": RUN}
    md = results_md(full, None, ablations, {}, "figures", frames)
    assert "## Uncertainty over events" in md and "2,000 bootstrap resamples of the test events" in md
    rows = {line.split(" | ")[0][2:]: line for line in md.split("## Uncertainty over events")[1].splitlines()
            if line.startswith("| ") and "|---" not in line}
    b = bootstrap_mean(main, "pck@0.1")
    main_row = next(v for k, v in rows.items() if k.startswith("main model"))
    assert main_row.startswith("| main model") and f"| 20 | 80 | {b['mean']:.3f} [{b['lo']:.3f}, {b['hi']:.3f}] |" in main_row
    assert main_row.endswith("| – |")
    # the ablation base: each frame the mean over its seeds (0.5 on every frame here), its seed sd beside it
    base_row = next(v for k, v in rows.items() if k.startswith("ablation base"))
    assert "| 20 | 80 | 0.500 [0.500, 0.500] |" in base_row and base_row.endswith("| 0.020 / 0.8 |")
    assert {"pair prior baseline", "centre prior baseline"} <= set(rows)
    assert ("Main model minus pair prior, PCK@0.1 (higher is better), paired over the same 20 events (80 frames): "
            "+0.200 [0.200, 0.200]: **above** 0.") in md
    assert "Main model minus centre prior, ASSD px (lower is better)" in md and "-5.0 [-5.0, -5.0]: **below** 0." in md
    # every row of the section's table has the header's cells
    table = [line for line in md.split("## Uncertainty over events")[1].split("\n\n")[2].splitlines()]
    assert len({line.count("|") for line in table}) == 1 and len(table) == 6
    # without per-frame records: said, no table
    bare = results_md(full, None, {}, {}, "figures")
    assert "No per-frame records of the main model" in bare and "PCK@0.1 [95%]" not in bare


def test_ablation_verdicts_are_paired_event_bootstraps_of_seed_means():
    from affordtissue.evaluation.report import ablations_md

    rng = np.random.default_rng(5)
    pck, assd = (rng.random((18, 4)) < 0.6).astype(float), rng.uniform(5, 30, (18, 4))
    full_seeds = {"0": _frames(pck, assd), "1": _frames(np.clip(pck + rng.normal(0, 0.3, pck.shape), 0, 1), assd)}
    # no_tool: the full model minus 0.1 on every frame of every seed, so its seed mean is too: the
    # interval is exactly -0.1 and the verdict worse.
    worse = {s: _shift(f, "pck@0.1", -0.1) for s, f in full_seeds.items()}
    # no_action: the full model plus per-frame noise of mean 0: the interval holds 0, within.
    noise = rng.normal(0, 0.05, (18, 4))
    noise -= noise.mean()
    same = {s: [dict(r, **{"pck@0.1": r["pck@0.1"] + float(noise.flat[i])}) for i, r in enumerate(f)]
            for s, f in full_seeds.items()}
    ablations = {"full": _runs_doc(full_seeds, 0.6, RUN), "no_tool": _runs_doc(worse, 0.5, RUN),
                 "no_action": _runs_doc(same, 0.6, RUN),
                 "no_language": {**_runs_doc(worse, 0.3, RUN), "runs": {"0": {"run": RUN}}}}  # from before frames
    md = ablations_md(ablations)
    assert "paired over 18 test events (72 frames)" in md and "each frame's value first averaged over the seeds" in md
    row = {line.split(" | ")[0][2:]: line for line in md.splitlines() if "| this run |" in line}
    assert row["w/o tool in prompt"].endswith("| -0.100 [-0.100, -0.100] below (worse) | yes, worse |")
    assert "within |" in row["w/o action in prompt"] and row["w/o action in prompt"].endswith("| no (within spread) |")
    assert row["w/o language"].endswith("| no per-frame records | yes, worse |")
    for table in md.split("## ")[1:4]:
        lines = [line for line in table.splitlines() if line.startswith("|")]
        assert lines[0].endswith("| PCK@0.1 vs full [95%] | PCK@0.1 beyond seed spread |")
        assert len({line.count("|") for line in lines}) == 1, table
    # a variant that scored other frames than the full model cannot be paired: the error names it
    ablations["no_tool"] = _runs_doc({s: f[:-4] for s, f in worse.items()}, 0.5, RUN)
    with pytest.raises(ValueError, match=r"ablation_runs/no_tool.json scored other frames than ablation_runs/full.json"):
        ablations_md(ablations)


def test_the_report_pairs_the_priors_frames_with_evaluates_by_sample_id(tmp_path):
    from affordtissue.io.tables import write_csv
    from affordtissue.pipeline.report import load_frames

    rng = np.random.default_rng(0)
    main = [dict(r, pair="p") for r in _frames((rng.random((5, 2)) < 0.5).astype(float), rng.uniform(5, 9, (5, 2)))]
    priors = [dict(r, baseline=name) for name in ("pair_prior", "centre_prior") for r in main[::-1]]
    write_csv(tmp_path / "full_frames.csv", main)
    write_csv(tmp_path / "baselines_frames.csv", priors)
    frames = load_frames(tmp_path / "full_frames.csv", tmp_path / "baselines_frames.csv")
    assert set(frames) == {"main", "pair_prior", "centre_prior"}
    assert [r["sample_id"] for r in frames["pair_prior"]] == [r["sample_id"] for r in main]  # in evaluate's order
    assert frames["centre_prior"][0]["assd"] == pytest.approx(main[0]["assd"], abs=1e-6)
    assert load_frames(tmp_path / "none.csv", tmp_path / "baselines_frames.csv") == {}
    assert set(load_frames(tmp_path / "full_frames.csv", tmp_path / "none.csv")) == {"main"}
    write_csv(tmp_path / "baselines_frames.csv", priors[1:])  # the pair prior lacks a frame
    with pytest.raises(ValueError, match=r"baselines_frames.csv \(pair_prior\) scored other frames than .*full_frames.csv"
                                         r" \(9 against 10\): 1 of .* missing \['e4@1'\]"):
        load_frames(tmp_path / "full_frames.csv", tmp_path / "baselines_frames.csv")
    bad = [dict(r, assd="x") if i == 3 else r for i, r in enumerate(main)]
    write_csv(tmp_path / "full_frames.csv", bad)
    with pytest.raises(ValueError, match=r"full_frames.csv: line 5: field 'assd' = 'x': not a number"):
        load_frames(tmp_path / "full_frames.csv", tmp_path / "none.csv")
