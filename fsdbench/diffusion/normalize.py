"""Min-max normalisation to [-1, 1] (per dimension), shared by the learned planners."""

from __future__ import annotations


def to_unit(x, lo, hi):
    """Map [lo, hi] to [-1, 1]."""
    return 2 * (x - lo) / (hi - lo).clamp_min(1e-6) - 1


def from_unit(x, lo, hi, clip: bool = False):
    """Map [-1, 1] back to [lo, hi]; `clip` first clamps to [-1, 1] (as MPD's LimitsNormalizer)."""
    if clip:
        x = x.clamp(-1.0, 1.0)
    return (x + 1) / 2 * (hi - lo) + lo
