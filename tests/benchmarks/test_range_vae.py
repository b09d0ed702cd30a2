"""benchmarks/range_vae.py: the range coding round trip and the point error it reports, by hand."""

from __future__ import annotations

import torch

from benchmarks.range_vae import RangeCoding, errors_mm


def _points(ranges: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    """(N, H, W, 3) points at `ranges` (N, H, W) from `origin`, along the unit ray (0.6, 0, 0.8)."""
    ray = torch.tensor([0.6, 0.0, 0.8])
    return origin + ranges.unsqueeze(-1) * ray


def test_range_coding_round_trip_and_box():
    origin = torch.tensor([0.1, -0.2, 1.5])
    ranges = torch.linspace(1.0, 3.0, 2 * 4 * 4).reshape(2, 4, 4)
    pts = _points(ranges, origin)
    pts[0, 0, 0] = float("nan")
    valid = torch.isfinite(pts).all(dim=-1)
    coding_ranges = ranges[valid]
    coding = RangeCoding(origin, coding_ranges)
    span = float(coding_ranges.quantile(0.999) - coding_ranges.quantile(0.001))
    assert abs(coding.lo - (float(coding_ranges.quantile(0.001)) - 0.05 * span)) < 1e-6
    x, mask = coding.encode(pts, valid)
    assert x.shape == (2, 3, 4, 4) and mask.shape == (2, 1, 4, 4)
    assert torch.equal(x[:, 0], x[:, 2]) and float(x[0, :, 0, 0].abs().max()) == 0.0  # invalid: 0
    assert float(x[valid.unsqueeze(1).expand_as(x)].abs().max()) < 1.0  # inside the padded box
    torch.testing.assert_close(coding.decode(x)[valid], ranges[valid], atol=1e-5, rtol=0)


class _ShiftVAE(torch.nn.Module):
    """Reconstructs its input plus a fixed offset in the normalised space."""

    def __init__(self, offset: float):
        super().__init__()
        self.offset = offset

    def reconstruct(self, x, valid):
        return x + self.offset


def test_errors_are_millimetres_along_the_ray():
    origin = torch.zeros(3)
    ranges = torch.full((1, 2, 2), 2.0)
    ranges[0, 0, 1] = 3.0
    pts = _points(ranges, origin)
    valid = torch.ones(1, 2, 2, dtype=torch.bool)
    coding = RangeCoding(origin, ranges[valid])
    # an offset of 0.01 in [-1, 1] is 0.005 of the box's span in metres
    offset = 0.01
    want_mm = 0.5 * offset * (coding.hi - coding.lo) * 1000.0
    got = errors_mm(_ShiftVAE(offset), coding, pts, valid)
    assert abs(got["median_mm"] - want_mm) < 1e-3 and abs(got["mean_mm"] - want_mm) < 1e-3
    assert abs(errors_mm(_ShiftVAE(0.0), coding, pts, valid)["p90_mm"]) < 1e-3
