"""PSNR and SSIM (worker.pipeline.metrics) against known answers."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from worker.pipeline.metrics import SSIM_K1, psnr, ssim


@pytest.fixture(params=[(48, 40), (48, 40, 3)], ids=["grey", "rgb"])
def image(request: pytest.FixtureRequest) -> np.ndarray:
    return np.random.default_rng(0).random(request.param)


def test_identical_images_score_inf_and_one(image: np.ndarray) -> None:
    assert psnr(image, image.copy()) == math.inf
    assert ssim(image, image.copy()) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize(("offset", "db"), [(0.1, 20.0), (0.01, 40.0), (0.5, 20 * math.log10(2))])
def test_psnr_of_a_constant_offset(offset: float, db: float) -> None:
    a = np.full((16, 16, 3), 0.25)
    assert psnr(a, a + offset) == pytest.approx(db, abs=1e-9)
    assert psnr(a + offset, a) == pytest.approx(db, abs=1e-9)


def test_psnr_scales_with_data_range() -> None:
    a = np.zeros((8, 8))
    assert psnr(a, a + 25.5, data_range=255.0) == pytest.approx(20.0)


def test_ssim_of_flat_images_is_the_luminance_term() -> None:
    # no variance anywhere: SSIM = (2 μa μb + C1) / (μa² + μb² + C1)
    a, b = np.full((20, 20), 0.2), np.full((20, 20), 0.6)
    c1 = SSIM_K1**2
    expected = (2 * 0.2 * 0.6 + c1) / (0.2**2 + 0.6**2 + c1)
    assert ssim(a, b) == pytest.approx(expected, rel=1e-9)


def test_ssim_drops_with_noise_and_is_symmetric(image: np.ndarray) -> None:
    rng = np.random.default_rng(1)
    scores = []
    for sigma in (0.02, 0.1, 0.3):
        noisy = np.clip(image + rng.normal(0.0, sigma, image.shape), 0.0, 1.0)
        scores.append(ssim(image, noisy))
        assert ssim(noisy, image) == pytest.approx(scores[-1], abs=1e-12)
    assert 1.0 > scores[0] > scores[1] > scores[2] > 0.0


def test_ssim_sees_structure_psnr_does_not() -> None:
    # on a smooth image, a constant offset and ±noise of the same MSE: SSIM prefers the offset
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(2)
    a = gaussian_filter(rng.random((64, 64)), 2.0)
    a = 0.1 + 0.8 * (a - a.min()) / (a.max() - a.min())
    offset = a + 0.05
    noise = a + rng.choice([-0.05, 0.05], a.shape)  # same MSE, structure destroyed
    assert psnr(a, offset) == pytest.approx(psnr(a, noise))
    assert ssim(a, offset) > 0.99 > 0.9 > ssim(a, noise)


@pytest.mark.parametrize("metric", [psnr, ssim])
def test_shape_mismatch_is_refused(metric: Callable[..., float]) -> None:
    with pytest.raises(ValueError, match="same shape"):
        metric(np.zeros((8, 8, 3)), np.zeros((8, 8)))
    with pytest.raises(ValueError, match=r"\(h,w\)"):
        metric(np.zeros(8), np.zeros(8))
    with pytest.raises(ValueError, match="data_range"):
        metric(np.zeros((4, 4)), np.zeros((4, 4)), data_range=0.0)


def _reference_ssim(a: np.ndarray, b: np.ndarray) -> float:
    """Wang et al.'s formula with an explicit 11 × 11 window (σ 1.5), edge-mirrored."""
    x = np.arange(-5, 6)
    g = np.exp(-0.5 * (x / 1.5) ** 2)
    window = np.outer(g, g) / np.outer(g, g).sum()
    pa, pb = np.pad(a, 5, mode="symmetric"), np.pad(b, 5, mode="symmetric")
    c1, c2 = 0.01**2, 0.03**2
    values = []
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            wa, wb = pa[i : i + 11, j : j + 11], pb[i : i + 11, j : j + 11]
            ma, mb = (window * wa).sum(), (window * wb).sum()
            va = (window * (wa - ma) ** 2).sum()
            vb = (window * (wb - mb) ** 2).sum()
            cov = (window * (wa - ma) * (wb - mb)).sum()
            values.append(
                (2 * ma * mb + c1) * (2 * cov + c2) / ((ma**2 + mb**2 + c1) * (va + vb + c2))
            )
    return float(np.mean(values))


def test_ssim_matches_an_explicit_window() -> None:
    rng = np.random.default_rng(3)
    a = rng.random((24, 20))
    b = np.clip(a + rng.normal(0.0, 0.15, a.shape), 0.0, 1.0)
    assert ssim(a, b) == pytest.approx(_reference_ssim(a, b), abs=1e-9)
    # channels are scored apart and averaged
    c = rng.random((24, 20))
    rgb = ssim(np.stack([a, c], axis=2), np.stack([b, c], axis=2))
    assert rgb == pytest.approx((_reference_ssim(a, b) + 1.0) / 2, abs=1e-9)
