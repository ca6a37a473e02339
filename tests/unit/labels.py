"""Checks shared by the segmenter tests: which points lie in a box, majority labels."""

from __future__ import annotations

import numpy as np

from worker.pipeline.samples import Box


def in_box(points: np.ndarray, box: Box) -> np.ndarray:
    """(n,) bool: the points inside an axis-aligned box (min corner, max corner)."""
    lo, hi = np.asarray(box[0]), np.asarray(box[1])
    return np.all((points >= lo - 1e-9) & (points <= hi + 1e-9), axis=1)


def majority(labels: np.ndarray) -> tuple[int, float]:
    """(most common label, its share) of a non-empty label array."""
    counts = np.bincount(labels)
    return int(counts.argmax()), float(counts.max() / len(labels))


def assert_valid_labels(labels: np.ndarray, n: int) -> None:
    """(n,) int64, every label in 0..k-1 used, labels ordered by descending size."""
    assert labels.shape == (n,)
    assert labels.dtype == np.int64
    sizes = np.bincount(labels)
    assert np.all(sizes > 0), "every label in 0..k-1 is used"
    assert np.all(np.diff(sizes) <= 0), f"labels by descending size, got {sizes.tolist()}"
