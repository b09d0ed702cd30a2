"""Moving-pixel masks and the masked future-pointmap errors, on hand-made pointmaps with known answers."""

from __future__ import annotations

import math

import pytest
import torch

from geomola.models.motion_pixels import MOVING_THRESHOLD_M, MotionMasks, pixel_errors

NAN = float("nan")


def frames() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A 2x3 last frame and future frame (metres, NaN invalid), pixel by pixel:

    (0,0) still; (0,1) 2 cm along x: moving; (0,2) 5 mm along z: static;
    (1,0) 1 cm along x, exactly the threshold: static; (1,1) invalid in the last frame only;
    (1,2) moves 5 cm in y but is invalid in the future frame.
    """
    last = torch.tensor(
        [
            [[0.0, 0.0, 0.5], [0.1, 0.0, 0.5], [0.2, 0.0, 0.5]],
            [[0.0, 0.1, 0.5], [NAN, NAN, NAN], [0.2, 0.1, 0.5]],
        ]
    )
    target = torch.tensor(
        [
            [[0.0, 0.0, 0.5], [0.12, 0.0, 0.5], [0.2, 0.0, 0.505]],
            [[0.01, 0.1, 0.5], [0.1, 0.1, 0.4], [NAN, NAN, NAN]],
        ]
    )
    return last, torch.isfinite(last).all(-1), target, torch.isfinite(target).all(-1)


def test_masks_say_which_pixels_move():
    last, lv, target, tv = frames()
    m = MotionMasks.of_frames(last, lv, target, tv)
    assert m.threshold_m == MOVING_THRESHOLD_M == 0.01
    assert m.moving.tolist() == [[False, True, False], [False, False, False]]
    assert m.static.tolist() == [[True, False, True], [True, False, False]]
    assert m.valid.tolist() == [[True, True, True], [True, True, False]]
    assert m.moving_fraction() == pytest.approx(1 / 4)
    # a lower threshold moves the 5 mm and the 1 cm pixels too
    low = MotionMasks.of_frames(last, lv, target, tv, threshold_m=0.004)
    assert low.moving.tolist() == [[False, True, True], [True, False, False]]
    assert low.moving_fraction() == pytest.approx(3 / 4)


def test_copy_last_errors_over_all_moving_and_static_pixels():
    last, lv, target, tv = frames()
    e = pixel_errors(last, lv, target, MotionMasks.of_frames(last, lv, target, tv))
    # moving (0,1): |d| = (20, 0, 0) mm; static (0,0), (0,2), (1,0): (0,0,0), (0,0,5), (10,0,0) mm
    assert e["pm_l1_moving_mm"] == pytest.approx(20 / 3, rel=1e-4)
    assert e["pm_median_moving_mm"] == pytest.approx(20.0, rel=1e-4)
    assert e["pm_l1_static_mm"] == pytest.approx(15 / 9, rel=1e-4)
    # all: the four pixels valid in both (copy-last has nothing at (1,1)); of 0, 5, 10 and 20 mm
    # torch's median is the lower middle value
    assert e["pm_l1_mm"] == pytest.approx(35 / 12, rel=1e-4)
    assert e["pm_median_mm"] == pytest.approx(5.0, rel=1e-4)


def test_a_prediction_valid_everywhere_is_scored_on_every_target_valid_pixel():
    last, lv, target, tv = frames()
    masks = MotionMasks.of_frames(last, lv, target, tv)
    pred = torch.nan_to_num(target) + torch.tensor([0.0, 0.003, 0.0])  # 3 mm off in y everywhere
    pred[0, 1] = target[0, 1]  # the moving pixel exactly right
    e = pixel_errors(pred, torch.ones(2, 3, dtype=torch.bool), target, masks)
    assert e["pm_l1_moving_mm"] == pytest.approx(0.0, abs=1e-4)
    assert e["pm_l1_static_mm"] == pytest.approx(1.0, rel=1e-3)  # (0, 3, 0) mm per static pixel
    # all five target-valid pixels, (1,1) included: four 3 mm off in y, one exact
    assert e["pm_l1_mm"] == pytest.approx(4 * 3 / 15, rel=1e-3)


def test_no_moving_pixel_gives_nan_not_zero():
    last, lv, target, tv = frames()
    m = MotionMasks.of_frames(last, lv, last, lv)  # the future is the last frame: nothing moves
    assert not m.moving.any() and m.moving_fraction() == 0.0
    e = pixel_errors(last, lv, last, m)
    assert math.isnan(e["pm_l1_moving_mm"]) and e["pm_l1_static_mm"] == 0.0
    empty = MotionMasks.of_frames(last, torch.zeros_like(lv), target, tv)
    assert math.isnan(empty.moving_fraction())


def test_masks_broadcast_the_last_frame_over_future_frames():
    last, lv, target, tv = frames()
    futures = torch.stack([last, target])  # (2, 2, 3, 3): one still future, one as above
    m = MotionMasks.of_frames(last, lv, futures, torch.stack([lv, tv]))
    assert m.moving.shape == (2, 2, 3)
    assert int(m.moving[0].sum()) == 0 and int(m.moving[1].sum()) == 1
    assert m.moving_fraction() == pytest.approx(1 / 9)  # of 5 + 4 pixels valid in both frames


def test_threshold_must_be_positive():
    last, lv, target, tv = frames()
    with pytest.raises(ValueError, match="threshold"):
        MotionMasks.of_frames(last, lv, target, tv, threshold_m=0.0)
