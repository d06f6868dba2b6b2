"""Feature statistics as LeRobot v3.0 writes them (``meta/stats.json``, ``stats/*`` columns).

Per episode, per feature: ``min``, ``max``, ``mean``, ``std`` (population), ``count`` and the
quantiles ``q01``, ``q10``, ``q50``, ``q90``, ``q99``. LeRobot estimates quantiles from a
histogram of 5,000 equal bins spanning [min - 1e-10, max + 1e-10], interpolating linearly
inside the bin where the cumulative count reaches ``q * count``; this module does the same, so
a policy normalising with these numbers sees what it would see for a dataset LeRobot wrote.

- numeric features, shape ``(N, D)``: per dimension; a 1-D column ``(N,)`` gives shape ``(1,)``;
- images, ``(S, H, W, 3)`` uint8 frames sampled from the episode (:func:`sample_frame_indices`,
  downsampled by :func:`downsample_for_stats`): per channel over all pixels, divided by 255,
  shape ``(3, 1, 1)``, ``count`` = the number of sampled frames.

:func:`aggregate` combines episodes: min of minima, max of maxima, count-weighted mean, pooled
variance (within-episode variance plus the spread of the episode means) and count-weighted
quantiles, as LeRobot's aggregation does.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Final

import numpy as np
import numpy.typing as npt

QUANTILES: Final[tuple[float, ...]] = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS: Final[tuple[str, ...]] = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)
STAT_KEYS: Final[tuple[str, ...]] = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)
HISTOGRAM_BINS: Final[int] = 5000
_EDGE_PAD: Final[float] = 1e-10

Stats = dict[str, npt.NDArray[np.generic]]


def _histogram_quantiles(
    hist: npt.NDArray[np.generic], edges: npt.NDArray[np.float64], n: int
) -> list[float]:
    """The :data:`QUANTILES` of ``n`` values counted in ``hist`` over ``edges``."""
    cum = np.cumsum(hist)
    out = []
    for q in QUANTILES:
        target = q * n
        i = int(np.searchsorted(cum, target))
        if i == 0:
            v = edges[0]
        elif i >= cum.size:
            v = edges[-1]
        else:
            in_bin = cum[i] - cum[i - 1]
            v = (
                edges[i]
                if in_bin == 0
                else edges[i] + (target - cum[i - 1]) / in_bin * (edges[i + 1] - edges[i])
            )
        out.append(float(v))
    return out


def _edges(lo: float, hi: float) -> npt.NDArray[np.float64]:
    return np.linspace(lo - _EDGE_PAD, hi + _EDGE_PAD, HISTOGRAM_BINS + 1)


def _quantiles_from_histogram(
    values: npt.NDArray[np.float64],
) -> dict[str, npt.NDArray[np.float64]]:
    """Histogram quantiles per column of ``values`` (N, D), N >= 2."""
    n, d = values.shape
    lo, hi = values.min(axis=0), values.max(axis=0)
    out = {key: np.empty(d, dtype=np.float64) for key in QUANTILE_KEYS}
    for j in range(d):
        edges = _edges(float(lo[j]), float(hi[j]))
        hist, _ = np.histogram(values[:, j], bins=edges)
        for key, v in zip(QUANTILE_KEYS, _histogram_quantiles(hist, edges, n), strict=True):
            out[key][j] = v
    return out


def _column_stats(values: npt.NDArray[np.generic], count: int) -> Stats:
    """Stats of ``values`` (N, D) per column; ``count`` is what ``count`` reports."""
    stats: Stats = {
        "min": values.min(axis=0),
        "max": values.max(axis=0),
    }
    if values.shape[0] < 2:
        mean = values.mean(axis=0)
        stats["mean"] = mean
        stats["std"] = values.std(axis=0)
        stats["count"] = np.array([count], dtype=np.int64)
        for key in QUANTILE_KEYS:
            stats[key] = mean.copy()
        return stats
    # float64 and the centred form: LeRobot's E[x^2] - E[x]^2 in float32 loses the spread of
    # values far from zero (joint angles ~1 rad are fine, indices ~1e5 are not)
    as64 = values.astype(np.float64)
    mean64 = as64.mean(axis=0)
    stats["mean"] = mean64
    stats["std"] = np.sqrt(((as64 - mean64) ** 2).mean(axis=0))
    stats["count"] = np.array([count], dtype=np.int64)
    stats.update(_quantiles_from_histogram(as64))
    return stats


def feature_stats(values: npt.NDArray[np.generic]) -> Stats:
    """Stats of one numeric feature over an episode: ``values`` is (N,) or (N, D), N >= 1."""
    arr = np.asarray(values)
    if arr.ndim == 1:
        return _column_stats(arr.reshape(-1, 1), arr.shape[0])
    if arr.ndim != 2 or arr.shape[0] == 0:
        raise ValueError(f"feature values of shape {arr.shape}: expected (N,) or (N, D), N >= 1")
    return _column_stats(arr, arr.shape[0])


def image_stats(frames_hwc: npt.NDArray[np.uint8]) -> Stats:
    """Per-channel stats of sampled frames ``(S, H, W, 3)`` uint8, in [0, 1], shape (3, 1, 1).

    From each channel's 256-value histogram: the same numbers as over the pixels one by one
    (the 5,000-bin quantile histogram is filled with the counts), in a fraction of the time.
    """
    if frames_hwc.ndim != 4 or frames_hwc.shape[-1] != 3 or frames_hwc.shape[0] == 0:
        raise ValueError(f"frames of shape {frames_hwc.shape}: expected (S, H, W, 3), S >= 1")
    levels = np.arange(256, dtype=np.float64)
    per_channel: dict[str, list[float]] = {key: [] for key in STAT_KEYS if key != "count"}
    for c in range(3):
        counts = np.bincount(frames_hwc[..., c].ravel(), minlength=256).astype(np.float64)
        n = int(counts.sum())
        present = np.flatnonzero(counts)
        lo, hi = float(present[0]), float(present[-1])
        mean = float((counts * levels).sum() / n)
        per_channel["min"].append(lo)
        per_channel["max"].append(hi)
        per_channel["mean"].append(mean)
        per_channel["std"].append(math.sqrt(float((counts * (levels - mean) ** 2).sum() / n)))
        if n < 2:
            qs = [mean] * len(QUANTILE_KEYS)
        else:
            edges = _edges(lo, hi)
            hist, _ = np.histogram(levels[present], bins=edges, weights=counts[present])
            qs = _histogram_quantiles(hist, edges, n)
        for key, v in zip(QUANTILE_KEYS, qs, strict=True):
            per_channel[key].append(v)
    out: Stats = {
        key: (np.asarray(values, dtype=np.float64) / 255.0).reshape(3, 1, 1)
        for key, values in per_channel.items()
    }
    out["count"] = np.array([frames_hwc.shape[0]], dtype=np.int64)
    return {key: out[key] for key in STAT_KEYS}


def _image_stats_reference(frames_hwc: npt.NDArray[np.uint8]) -> Stats:
    """:func:`image_stats` over the pixels one by one (slow; the tests compare the two)."""
    raw = _column_stats(frames_hwc.reshape(-1, 3), frames_hwc.shape[0])
    return {
        key: value if key == "count" else (value.astype(np.float64) / 255.0).reshape(3, 1, 1)
        for key, value in raw.items()
    }


def sample_frame_indices(n_frames: int) -> list[int]:
    """Which frames of an episode the image stats use: all of them up to 100, then about
    ``n ** 0.75`` (at most 10,000), evenly spread, first and last included (LeRobot's rule)."""
    if n_frames <= 0:
        return []
    lowest = min(100, n_frames)
    count = max(lowest, min(int(n_frames**0.75), 10_000))
    return [int(i) for i in np.round(np.linspace(0, n_frames - 1, count)).astype(np.int64)]


def downsample_for_stats(frame_hwc: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """Frames with a side of 300 px or more are subsampled to about 150 px on the long side
    (every k-th row and column), as LeRobot does before image stats."""
    h, w = frame_hwc.shape[:2]
    if max(h, w) < 300:
        return frame_hwc
    step = int(w / 150) if w > h else int(h / 150)
    return frame_hwc[::step, ::step]


def aggregate(per_episode: Sequence[Mapping[str, Stats]]) -> dict[str, Stats]:
    """Dataset stats from per-episode stats (the union of features)."""
    keys: list[str] = []
    for stats in per_episode:
        keys.extend(k for k in stats if k not in keys)
    return {key: _aggregate_feature([s[key] for s in per_episode if key in s]) for key in keys}


def _aggregate_feature(items: Sequence[Stats]) -> Stats:
    means = np.stack([np.asarray(s["mean"], dtype=np.float64) for s in items])
    variances = np.stack([np.asarray(s["std"], dtype=np.float64) ** 2 for s in items])
    counts = np.stack([np.asarray(s["count"]) for s in items]).astype(np.float64)
    total = counts.sum(axis=0)
    weights = counts.reshape(counts.shape + (1,) * (means.ndim - counts.ndim))
    mean = (means * weights).sum(axis=0) / total.reshape(total.shape + (1,) * (means.ndim - 2))
    spread = variances + (means - mean) ** 2
    var = (spread * weights).sum(axis=0) / total.reshape(total.shape + (1,) * (means.ndim - 2))
    out: Stats = {
        "min": np.min(np.stack([np.asarray(s["min"]) for s in items]), axis=0),
        "max": np.max(np.stack([np.asarray(s["max"]) for s in items]), axis=0),
        "mean": mean,
        "std": np.sqrt(var),
        "count": np.asarray(total.astype(np.int64)),
    }
    for key in QUANTILE_KEYS:
        if all(key in s for s in items):
            qs = np.stack([np.asarray(s[key], dtype=np.float64) for s in items])
            out[key] = (qs * weights).sum(axis=0) / total.reshape(
                total.shape + (1,) * (means.ndim - 2)
            )
    return out


def to_json(stats: Mapping[str, Stats]) -> dict[str, dict[str, object]]:
    """Plain lists and numbers, in :data:`STAT_KEYS` order per feature."""
    return {
        feature: {k: np.asarray(v).tolist() for k, v in sorted(s.items(), key=_stat_order)}
        for feature, s in stats.items()
    }


def _stat_order(item: tuple[str, object]) -> int:
    key = item[0]
    return STAT_KEYS.index(key) if key in STAT_KEYS else len(STAT_KEYS)


__all__ = [
    "QUANTILES",
    "QUANTILE_KEYS",
    "STAT_KEYS",
    "Stats",
    "aggregate",
    "downsample_for_stats",
    "feature_stats",
    "image_stats",
    "sample_frame_indices",
    "to_json",
]
