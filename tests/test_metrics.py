"""Tests of eval.metrics: hand-computed cases, edge cases and a brute-force cross-check."""

from __future__ import annotations

import doctest

import numpy as np
import pytest

from eval import metrics
from eval.metrics import edit_score, f1_score, frame_accuracy, score_trials, segments


# --------------------------------------------------------------------------- #
# Independent reference: a literal port of MS-TCN's eval.py loops (with         #
# exclusive segment ends and no background class) and the textbook Levenshtein #
# table. Deliberately written differently from eval.metrics.                   #
# --------------------------------------------------------------------------- #
def _ref_segments(labels):
    out = []
    for i, x in enumerate(labels):
        if out and out[-1][0] == x:
            out[-1][2] = i + 1
        else:
            out.append([x, i, i + 1])
    return out


def _ref_levenshtein(p, y):
    d = [[0] * (len(y) + 1) for _ in range(len(p) + 1)]
    for i in range(len(p) + 1):
        d[i][0] = i
    for j in range(len(y) + 1):
        d[0][j] = j
    for j in range(1, len(y) + 1):
        for i in range(1, len(p) + 1):
            if y[j - 1] == p[i - 1]:
                d[i][j] = d[i - 1][j - 1]
            else:
                d[i][j] = min(d[i - 1][j], d[i][j - 1], d[i - 1][j - 1]) + 1
    return d[-1][-1]


def _ref_drop_unlabelled(pred, gt):
    kept = [(p, g) for p, g in zip(pred, gt) if g != -1]
    return [p for p, _ in kept], [g for _, g in kept]


def _ref_edit(pred, gt):
    pred, gt = _ref_drop_unlabelled(pred, gt)
    p = [s[0] for s in _ref_segments(pred)]
    y = [s[0] for s in _ref_segments(gt)]
    return (1 - _ref_levenshtein(p, y) / max(len(p), len(y))) * 100


def _ref_f1(pred, gt, overlap):
    pred, gt = _ref_drop_unlabelled(pred, gt)
    ps, ys = _ref_segments(pred), _ref_segments(gt)
    tp = fp = 0
    hits = [False] * len(ys)
    for label, start, end in ps:
        ious = []
        for y_label, y_start, y_end in ys:
            inter = min(end, y_end) - max(start, y_start)
            union = max(end, y_end) - min(start, y_start)
            ious.append(inter / union * (label == y_label))
        idx = int(np.argmax(ious))
        if ious[idx] >= overlap and not hits[idx]:
            tp += 1
            hits[idx] = True
        else:
            fp += 1
    fn = len(ys) - sum(hits)
    precision = tp / (tp + fp)
    recall = tp / (tp + fn)
    return 0.0 if tp == 0 else 2 * precision * recall / (precision + recall) * 100


def _random_labels(rng, n_frames, n_labels, mean_run):
    """Piecewise-constant random labels with runs of about ``mean_run`` frames."""
    out = []
    while len(out) < n_frames:
        out += [int(rng.integers(n_labels))] * int(rng.integers(1, 2 * mean_run))
    return np.array(out[:n_frames])


# ----------------------------------- segments ------------------------------ #
def test_segments_end_exclusive_and_python_ints():
    segs = segments(np.array([4, 4, -1, -1, 4], dtype=np.int16))
    assert segs == [(4, 0, 2), (-1, 2, 4), (4, 4, 5)]
    assert all(type(v) is int for seg in segs for v in seg)


def test_segments_single_and_empty():
    assert segments([7, 7, 7]) == [(7, 0, 3)]
    assert segments([3]) == [(3, 0, 1)]
    assert segments([]) == []


# ------------------------------ hand-computed cases ------------------------ #
def test_hand_example_shifted_boundary():
    # gt   = 0 0 0 1 1 2  -> segments 0[0,3) 1[3,5) 2[5,6)
    # pred = 0 0 1 1 1 2  -> segments 0[0,2) 1[2,5) 2[5,6)
    # accuracy: 5 of 6 frames right               -> 83.333...
    # edit: label sequences [0,1,2] == [0,1,2]    -> 100
    # IoUs: 0: 2/3, 1: 2/3 ([3,5) in [2,5)), 2: 1 -> all pass 0.10, 0.25, 0.50 -> F1 100
    # at 0.75 only segment 2 passes: tp 1, fp 2, fn 2, P = R = 1/3 -> F1 33.333...
    gt = [0, 0, 0, 1, 1, 2]
    pred = [0, 0, 1, 1, 1, 2]
    assert frame_accuracy(pred, gt) == pytest.approx(500 / 6)
    assert edit_score(pred, gt) == 100.0
    for overlap in (0.10, 0.25, 0.50):
        assert f1_score(pred, gt, overlap) == 100.0
    assert f1_score(pred, gt, 0.75) == pytest.approx(100 / 3)


def test_over_segmentation():
    # gt   = 0 0 0 0 0 0  -> one segment 0[0,6)
    # pred = 0 0 1 0 0 0  -> 0[0,2) 1[2,3) 0[3,6)
    # accuracy 5/6 -> 83.333...
    # edit: [0,1,0] vs [0] needs 2 deletions, max(3, 1) = 3 -> (1 - 2/3) * 100 = 33.333...
    # IoUs with gt 0: 2/6, 0 (other label), 3/6.
    # @10, @25: pred 0[0,2) hits gt, pred 0[3,6) finds it taken -> tp 1, fp 2, fn 0:
    #           P = 1/3, R = 1, F1 = 2 (1/3) / (4/3) = 50
    # @50: 2/6 fails, 3/6 passes -> still tp 1, fp 2 -> 50
    gt = [0] * 6
    pred = [0, 0, 1, 0, 0, 0]
    assert frame_accuracy(pred, gt) == pytest.approx(500 / 6)
    assert edit_score(pred, gt) == pytest.approx(100 / 3)
    for overlap in (0.10, 0.25, 0.50):
        assert f1_score(pred, gt, overlap) == pytest.approx(50.0)
    # IoU 3/6 = 0.5 is not >= 0.51: no true positive left.
    assert f1_score(pred, gt, 0.51) == 0.0


def test_all_wrong():
    # gt 0 0 1 1, pred 2 2 3 3: no frame right; [2,3] vs [0,1] = 2 substitutions of
    # at most 2 -> edit 0; no same-label overlap -> F1 0.
    gt = [0, 0, 1, 1]
    pred = [2, 2, 3, 3]
    assert frame_accuracy(pred, gt) == 0.0
    assert edit_score(pred, gt) == 0.0
    assert f1_score(pred, gt, 0.1) == 0.0


def test_single_segment():
    assert frame_accuracy([3, 3, 3], [3, 3, 3]) == 100.0
    assert edit_score([3, 3, 3], [3, 3, 3]) == 100.0
    assert f1_score([3, 3, 3], [3, 3, 3], 1.0) == 100.0
    # One frame, wrong label: everything 0.
    assert frame_accuracy([1], [0]) == 0.0
    assert edit_score([1], [0]) == 0.0
    assert f1_score([1], [0], 0.1) == 0.0


def test_greedy_match_has_no_fallback_to_second_best_gt():
    # gt   = A[0,10) B[10,12) A[12,20)        (A = 0, B = 1)
    # pred = A[0,4)  B[4,5)   A[5,14) B[14,20)
    # pred A[0,4):  IoU with gt A[0,10) = 4/10               -> tp, gt A[0,10) taken
    # pred B[4,5):  overlaps only gt A                         -> fp
    # pred A[5,14): IoU 5/14 with A[0,10) (best, taken), 2/15 with A[12,20)
    #               MS-TCN: fp (no fall-back, although 2/15 >= 0.1)
    # pred B[14,20): overlaps only gt A                        -> fp
    # tp 1, fp 3, fn 2: P = 1/4, R = 1/3, F1 = 2 (1/12) / (7/12) = 2/7 -> 28.571...
    gt = [0] * 10 + [1] * 2 + [0] * 8
    pred = [0] * 4 + [1] + [0] * 9 + [1] * 6
    assert f1_score(pred, gt, 0.1) == pytest.approx(200 / 7)
    assert _ref_f1(pred, gt, 0.1) == pytest.approx(200 / 7)


def test_iou_exactly_at_threshold_counts():
    # pred 0[0,1) 1[1,2): IoU 1/2 with gt 0[0,2) -> passes 0.5; pred 1 is fp.
    # tp 1, fp 1, fn 0 -> P 1/2, R 1 -> F1 2/3 -> 66.666...
    assert f1_score([0, 1], [0, 0], 0.5) == pytest.approx(200 / 3)


# --------------------------------- -1 handling ----------------------------- #
def test_unlabelled_frames_are_dropped_from_both():
    # kept frames 1, 2, 4, 5: gt' = 0 0 1 1, pred' = 0 0 1 0 (the 5 and 9 are never seen)
    # accuracy 3/4 = 75
    # edit: [0,1,0] vs [0,1] -> 1 deletion of max 3 -> 66.666...
    # F1: pred 0[0,2) IoU 1 -> tp; pred 1[2,3) IoU 1/2 with gt 1[2,4) -> tp at 0.1 and 0.5;
    #     pred 0[3,4) overlaps only gt 1 -> fp. tp 2, fp 1, fn 0 -> P 2/3, R 1 -> F1 80
    gt = [-1, 0, 0, -1, 1, 1, -1]
    pred = [5, 0, 0, 9, 1, 0, 5]
    assert frame_accuracy(pred, gt) == 75.0
    assert edit_score(pred, gt) == pytest.approx(200 / 3)
    assert f1_score(pred, gt, 0.1) == pytest.approx(80.0)
    assert f1_score(pred, gt, 0.5) == pytest.approx(80.0)


def test_gap_in_gt_joins_segments_of_the_same_label():
    # gt' = 0 0 0 0 is one segment, so pred' = 0 0 0 0 is perfect.
    gt = [0, 0, -1, 0, 0]
    pred = [0, 0, 1, 0, 0]
    assert frame_accuracy(pred, gt) == 100.0
    assert edit_score(pred, gt) == 100.0
    assert f1_score(pred, gt, 0.5) == 100.0


def test_minus_one_in_pred_is_an_ordinary_wrong_label():
    # gt 0 0 0 0, pred -1 -1 0 0: accuracy 50; edit [-1,0] vs [0] -> 50;
    # pred 0[2,4) IoU 2/4 -> tp at 0.5; tp 1, fp 1, fn 0 -> F1 66.666...
    assert frame_accuracy([-1, -1, 0, 0], [0, 0, 0, 0]) == 50.0
    assert edit_score([-1, -1, 0, 0], [0, 0, 0, 0]) == 50.0
    assert f1_score([-1, -1, 0, 0], [0, 0, 0, 0], 0.5) == pytest.approx(200 / 3)


@pytest.mark.parametrize("gt", [[], [-1], [-1, -1, -1]])
@pytest.mark.parametrize("metric", [frame_accuracy, edit_score, lambda p, g: f1_score(p, g, 0.1)])
def test_no_labelled_frames_raises(metric, gt):
    with pytest.raises(ValueError, match="no labelled frames"):
        metric([0] * len(gt), gt)


# ---------------------------------- bad input ------------------------------ #
@pytest.mark.parametrize(
    ("pred", "gt", "message"),
    [
        ([0, 1], [0, 1, 1], r"differ in length \(2 vs 3 frames\)"),
        ([[0, 1]], [[0, 1]], r"pred must be a 1-D label array, got shape \(1, 2\)"),
        (0, 0, r"pred must be a 1-D label array, got shape \(\)"),
        ([0.0, 1.0], [0, 1], "pred must hold integer labels, got dtype float64"),
        ([0, 1], [True, False], "gt must hold integer labels, got dtype bool"),
        ([0, 1], ["a", "b"], "gt must hold integer labels"),
    ],
)
def test_bad_input_raises_one_line_value_error(pred, gt, message):
    for metric in (frame_accuracy, edit_score, lambda p, g: f1_score(p, g, 0.5)):
        with pytest.raises(ValueError, match=message) as info:
            metric(pred, gt)
        assert "\n" not in str(info.value)


@pytest.mark.parametrize("overlap", [0.0, -0.1, 1.5, 50])
def test_overlap_outside_unit_interval_raises(overlap):
    with pytest.raises(ValueError, match=r"overlap must be an IoU fraction in \(0, 1\]"):
        f1_score([0, 1], [0, 1], overlap)


def test_segments_rejects_non_integer():
    with pytest.raises(ValueError, match="labels must hold integer labels"):
        segments([0.5, 1.5])


# -------------------------------- score_trials ----------------------------- #
def test_score_trials_is_mean_over_trials_not_pooled():
    # trial 0: gt 0 0 0 0 0 0 0 0 | pred all right      -> 100 everywhere, 8 frames
    # trial 1: gt 1 1,            pred 2 2               -> 0 everywhere, 2 frames
    # per-trial mean: 50 for every metric (pooled accuracy would be 80).
    scores = score_trials([[0] * 8, [2, 2]], [[0] * 8, [1, 1]])
    assert scores == {"accuracy": 50.0, "edit": 50.0, "f1@10": 50.0, "f1@25": 50.0, "f1@50": 50.0}
    assert all(type(v) is float for v in scores.values())


def test_score_trials_matches_single_trial_metrics():
    rng = np.random.default_rng(3)
    gts = [_random_labels(rng, 200, 4, 20) for _ in range(5)]
    preds = [_random_labels(rng, 200, 4, 15) for _ in range(5)]
    scores = score_trials(preds, gts)
    assert scores["accuracy"] == pytest.approx(np.mean([frame_accuracy(p, g) for p, g in zip(preds, gts)]))
    assert scores["edit"] == pytest.approx(np.mean([edit_score(p, g) for p, g in zip(preds, gts)]))
    for key, overlap in (("f1@10", 0.1), ("f1@25", 0.25), ("f1@50", 0.5)):
        assert scores[key] == pytest.approx(np.mean([f1_score(p, g, overlap) for p, g in zip(preds, gts)]))


def test_score_trials_errors():
    with pytest.raises(ValueError, match=r"differ in number of trials \(1 vs 2\)"):
        score_trials([[0]], [[0], [1]])
    with pytest.raises(ValueError, match="no trials to score"):
        score_trials([], [])
    with pytest.raises(ValueError, match=r"^trial 1: pred and gt differ in length"):
        score_trials([[0], [0, 1]], [[0], [0]])
    with pytest.raises(ValueError, match="^trial 0: no labelled frames"):
        score_trials([[0]], [[-1]])


# ------------------------------- cross-checks ------------------------------ #
def test_random_sequences_match_reference():
    rng = np.random.default_rng(20261213)
    for _ in range(300):
        n = int(rng.integers(1, 60))
        gt = _random_labels(rng, n, int(rng.integers(1, 5)), int(rng.integers(1, 8)))
        gt[rng.random(n) < 0.1] = -1
        if (gt == -1).all():
            gt[0] = 0
        pred = _random_labels(rng, n, int(rng.integers(1, 5)), int(rng.integers(1, 8)))
        kept = gt != -1
        assert frame_accuracy(pred, gt) == pytest.approx(np.mean(pred[kept] == gt[kept]) * 100)
        assert edit_score(pred, gt) == pytest.approx(_ref_edit(pred.tolist(), gt.tolist()))
        for overlap in (0.1, 0.25, 0.5, 0.75, 1.0):
            assert f1_score(pred, gt, overlap) == pytest.approx(_ref_f1(pred.tolist(), gt.tolist(), overlap))
        assert [tuple(s) for s in _ref_segments(gt.tolist())] == segments(gt)


def test_long_over_segmented_sequence():
    # pred alternates 0/1 every frame against one gt segment of 0: n pred segments, 1 gt
    # segment, distance n - 1 (keep one 0, delete the rest) -> edit 100/n; every 0-segment
    # has IoU 1/n < 0.1 -> F1 0.
    n = 20_000
    pred = np.arange(n) % 2
    gt = np.zeros(n, dtype=np.int64)
    assert edit_score(pred, gt) == pytest.approx(100 / n)
    assert f1_score(pred, gt, 0.1) == 0.0
    assert frame_accuracy(pred, gt) == 50.0


def test_docstring_examples_run():
    result = doctest.testmod(metrics, raise_on_error=False)
    assert result.attempted > 0
    assert result.failed == 0
