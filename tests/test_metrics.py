"""affordtissue.metrics against MONAI and hand-computed cases."""

import json
import math
import warnings

import numpy as np
import pytest
from scipy import ndimage

from affordtissue.constants import PAIR_NAMES
from affordtissue.metrics import METRIC_KEYS, boundary_distances, score_frame, score_frames, summarize
from affordtissue.targets import gaussian_heatmap, resize_heatmap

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
    from affordtissue.targets import gaussian_heatmap

    g = gaussian_heatmap((50.0, 40.0), 8.0, 100, 120)
    faint = 0.3 * g  # never reaches 0.5: empty in absolute mode
    absolute = score_frame(faint, g, (50.0, 40.0), 0.5, relative=False)
    relative = score_frame(faint, g, (50.0, 40.0), 0.5, relative=True)
    assert absolute["empty"] == 1.0 and absolute["hd"] == pytest.approx(np.hypot(100, 120))
    assert relative["empty"] == 0.0 and relative["hd"] == 0.0 and relative["assd"] == 0.0
    assert relative["dice"] == absolute["dice"]
