"""Event-bootstrap intervals (evaluation.intervals) on cases with known answers."""

import numpy as np
import pytest

from affordtissue.evaluation.intervals import bootstrap_mean, paired_bootstrap, seed_mean_records


def _events(values_per_event, frames=4):
    return [{"event_id": f"e{i}", "sample_id": f"e{i}@{k}", "pck@0.1": float(v)}
            for i, v in enumerate(values_per_event) for k in range(frames)]


def test_interval_resamples_events_not_frames():
    # 50 events hit on all 4 frames, 50 missed: the mean is 0.5 and, resampling the 100 events,
    # its sd is sqrt(0.25 / 100) = 0.05 (a frame bootstrap would give half of it, 0.025).
    recs = _events([1] * 50 + [0] * 50)
    b = bootstrap_mean(recs, "pck@0.1", draws=4000)
    assert b["mean"] == 0.5 and b["events"] == 100 and b["frames"] == 400
    half = (b["hi"] - b["lo"]) / 2
    assert half == pytest.approx(1.96 * 0.05, abs=0.012)
    assert b["lo"] < 0.5 < b["hi"]


def test_pooled_mean_weights_frames():
    recs = _events([1], frames=3) + [{"event_id": "x", "sample_id": "x@0", "pck@0.1": 0.0}]
    assert bootstrap_mean(recs, "pck@0.1")["mean"] == pytest.approx(np.mean([1, 1, 1, 0]))


def test_paired_bootstrap_known_shift_and_no_shift():
    rng = np.random.default_rng(1)
    a = _events(rng.random(40))
    shifted = [dict(r, **{"pck@0.1": r["pck@0.1"] - 0.1}) for r in a]
    d = paired_bootstrap(a, shifted, "pck@0.1")
    assert d["diff"] == pytest.approx(0.1) and d["lo"] == pytest.approx(0.1) and d["hi"] == pytest.approx(0.1)
    assert d["verdict"] == "above"
    # the same scores in another event order of b's frames cannot be paired
    with pytest.raises(ValueError, match="other frames"):
        paired_bootstrap(a, a[::-1], "pck@0.1")
    # independent noise around the same mean: the interval holds 0
    b = [dict(r, **{"pck@0.1": float(rng.random())}) for r in a]
    c = [dict(r, **{"pck@0.1": float(rng.random())}) for r in a]
    assert paired_bootstrap(b, c, "pck@0.1")["verdict"] == "within"


def test_deterministic_and_seed_mean():
    recs = _events(np.linspace(0, 1, 30))
    assert bootstrap_mean(recs, "pck@0.1") == bootstrap_mean(recs, "pck@0.1")
    s0, s1 = _events([1, 0]), _events([0, 0])
    m = seed_mean_records({"0": s0, "1": s1}, "pck@0.1")
    assert [r["pck@0.1"] for r in m] == [0.5] * 4 + [0.0] * 4
    with pytest.raises(ValueError, match="other frames"):
        seed_mean_records({"0": s0, "1": s1[:4]}, "pck@0.1")


def test_non_finite_is_named():
    recs = _events([1, 0])
    recs[2]["pck@0.1"] = float("nan")
    with pytest.raises(ValueError, match="e0@2"):
        bootstrap_mean(recs, "pck@0.1")
