"""Builders of the text library's furniture templates: chairs, stools, tables, desks, benches,
beds, bookshelves, sofas and cabinets.

Each builder is ``(params, rng) -> MeshData``: metres, Y up, front +z, standing on y = 0,
shaped by the :class:`TextParams` fields its template declares and varied a little by the
seeded ``rng``. The registry is :data:`templates.TEMPLATES`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from worker.pipeline.lift.shapes import Kit, clamp_count, jitter
from worker.pipeline.types import MeshData

if TYPE_CHECKING:
    from worker.pipeline.lift.text_library import TextParams


def _layout(n: int, hx: float, hz: float, rectangular: bool) -> list[tuple[float, float]]:
    """(x, z) of ``n`` legs under a top of half extents hx, hz: at the corners and along the
    long sides of a rectangle, else evenly round an ellipse; one leg is central."""
    if n == 1:
        return [(0.0, 0.0)]
    if rectangular and n % 2 == 0 and n >= 4:
        xs = np.linspace(-hx, hx, n // 2)
        return [(float(x), s * hz) for x in xs for s in (-1.0, 1.0)]
    offset = np.pi / n if n % 2 == 0 else np.pi / 2
    ang = offset + 2 * np.pi * np.arange(n) / n
    return [(float(hx * math.cos(a)), float(hz * math.sin(a))) for a in ang]


def _legs(
    kit: Kit, spots: list[tuple[float, float]], height: float, t: float, round_: bool
) -> None:
    for x, z in spots:
        if round_:
            kit.cylinder((x, 0.0, z), (x, height, z), t / 2.0, sections=16)
        else:
            kit.slab((x - t / 2, 0.0, z - t / 2), (x + t / 2, height, z + t / 2))


def build_chair(p: TextParams, rng: np.random.Generator, *, padded: bool = False) -> MeshData:
    kit = Kit()
    w = jitter(rng, 0.68 if padded else 0.46) * p.width
    d = jitter(rng, 0.64 if padded else 0.44) * p.length
    seat_y = jitter(rng, 0.30 if padded else 0.44) * p.height
    seat_t = 0.14 if padded else jitter(rng, 0.05)
    leg = jitter(rng, 0.05 if padded else 0.04)
    top = seat_y + seat_t
    n = clamp_count(p.legs, 4, 1, 8)
    if n == 1:  # an office chair's pedestal
        kit.cylinder((0, 0, 0), (0, 0.04, 0), w * 0.45)
        kit.cylinder((0, 0.04, 0), (0, seat_y, 0), leg * 0.8)
    else:
        _legs(kit, _layout(n, w / 2 - leg / 2, d / 2 - leg / 2, True), seat_y, leg, False)
    kit.slab((-w / 2, seat_y, -d / 2), (w / 2, top, d / 2))
    back_h = jitter(rng, 0.45 if padded else 0.42) * p.height
    bt = 0.16 if padded else jitter(rng, 0.035)
    if p.back is not False:
        if padded:
            kit.slab((-w / 2, top, -d / 2), (w / 2, top + back_h, -d / 2 + bt))
        else:
            post_h = jitter(rng, 0.13) * p.height
            for s in (-1, 1):
                x = s * (w / 2 - leg / 2)
                kit.slab((x - leg / 2, top, -d / 2), (x + leg / 2, top + post_h, -d / 2 + bt))
            kit.slab((-w / 2, top + post_h, -d / 2), (w / 2, top + post_h + back_h, -d / 2 + bt))
    if p.arms if p.arms is not None else padded:
        arm_h = jitter(rng, 0.22 if padded else 0.2) * p.height
        aw = 0.14 if padded else 0.045
        for s in (-1, 1):
            xo, xi = s * (w / 2 + aw * (0.9 if padded else 0.6)), s * (w / 2 - aw * 0.4)
            x0, x1 = min(xo, xi), max(xo, xi)
            if padded:  # upholstered side blocks from the seat rail up
                kit.slab((x0, seat_y * 0.4, -d / 2), (x1, top + arm_h, d / 2))
            else:
                kit.slab((x0, top, d / 2 - 0.05), (x1, top + arm_h, d / 2 - 0.01))
                kit.slab((x0, top + arm_h, -d / 2 + bt), (x1, top + arm_h + 0.03, d / 2))
    return kit.mesh()


def build_armchair(p: TextParams, rng: np.random.Generator) -> MeshData:
    return build_chair(p, rng, padded=True)


def build_stool(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    r = jitter(rng, 0.18) * p.width
    seat_y = jitter(rng, 0.62) * p.height
    seat_t = jitter(rng, 0.045)
    leg = jitter(rng, 0.036)
    n = clamp_count(p.legs, 4, 1, 8)
    if n == 1:
        kit.cylinder((0, 0, 0), (0, 0.035, 0), r * 0.9)
        kit.cylinder((0, 0.035, 0), (0, seat_y, 0), leg)
    else:
        _legs(kit, _layout(n, r * 0.72, r * 0.72, False), seat_y, leg, True)
    if p.shape in ("square", "rectangular"):
        kit.slab((-r, seat_y, -r), (r, seat_y + seat_t, r))
    else:
        kit.cylinder((0, seat_y, 0), (0, seat_y + seat_t, 0), r, sections=40)
    if p.back:
        top = seat_y + seat_t
        for s in (-1, 1):
            kit.slab(
                (s * r * 0.55 - 0.015, top, -r * 0.8), (s * r * 0.55 + 0.015, top + 0.12, -r * 0.7)
            )
        kit.slab((-r * 0.75, top + 0.12, -r * 0.82), (r * 0.75, top + 0.25, -r * 0.68))
    return kit.mesh()


def build_table(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    y = jitter(rng, 0.74, 0.03) * p.height
    t = jitter(rng, 0.04)
    leg = jitter(rng, 0.06)
    round_ = p.shape == "round"
    if round_ or p.shape == "square":
        w = jitter(rng, 1.0, 0.04) * p.width * p.length
        d = w
    else:
        w, d = jitter(rng, 1.3) * p.length, jitter(rng, 0.75) * p.width
    n = clamp_count(p.legs, 4, 1, 8)
    if n == 1:
        kit.cylinder((0, 0, 0), (0, 0.04, 0), min(w, d) * 0.32)
        kit.cylinder((0, 0.04, 0), (0, y, 0), leg)
    elif round_:
        _legs(kit, _layout(n, w * 0.34, d * 0.34, False), y, leg, True)
    else:
        inset = leg / 2 + jitter(rng, 0.05)
        _legs(kit, _layout(n, w / 2 - inset, d / 2 - inset, True), y, leg, False)
    if round_:
        kit.cylinder((0, y, 0), (0, y + t, 0), w / 2, sections=64)
    else:
        kit.slab((-w / 2, y, -d / 2), (w / 2, y + t, d / 2))
    return kit.mesh()


def build_desk(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    w, d = jitter(rng, 1.3) * p.length, jitter(rng, 0.65) * p.width
    y, t, leg = jitter(rng, 0.74, 0.03) * p.height, 0.035, 0.05
    kit.slab((-w / 2, y, -d / 2), (w / 2, y + t, d / 2))
    ped = jitter(rng, 0.42)
    x0, x1 = w / 2 - ped - 0.02, w / 2 - 0.02
    kit.slab((x0, 0, -d / 2 + 0.02), (x1, y, d / 2 - 0.04))
    n = clamp_count(p.drawers, 3, 1, 6)
    gap = 0.012
    h = (y - gap * (n + 1)) / n
    for k in range(n):
        lo = gap + k * (h + gap)
        kit.slab((x0 + 0.01, lo, d / 2 - 0.04), (x1 - 0.01, lo + h, d / 2 - 0.02))
        kit.slab(
            (-0.04 + (x0 + x1) / 2, lo + h * 0.7, d / 2 - 0.02),
            (0.04 + (x0 + x1) / 2, lo + h * 0.78, d / 2),
        )
    xl = -w / 2 + 0.02
    for z in (-d / 2 + 0.02, d / 2 - 0.02 - leg):
        kit.slab((xl, 0, z), (xl + leg, y, z + leg))
    kit.slab((xl + leg, y * 0.35, -d / 2 + 0.03), (x0, y, -d / 2 + 0.05))
    return kit.mesh()


def build_bench(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    w, d = jitter(rng, 1.4) * p.length, jitter(rng, 0.38) * p.width
    y, t, leg = jitter(rng, 0.44) * p.height, 0.05, 0.06
    n = clamp_count(p.legs, 4, 2, 8)
    _legs(kit, _layout(n, w / 2 - 0.1, d / 2 - leg / 2 - 0.01, True), y, leg, False)
    kit.slab((-w / 2, y, -d / 2), (w / 2, y + t, d / 2))
    top = y + t
    if p.back:
        for x in (-w / 2 + 0.1, w / 2 - 0.1):
            kit.slab((x - 0.03, top, -d / 2), (x + 0.03, top + 0.12, -d / 2 + 0.04))
        kit.slab((-w / 2, top + 0.12, -d / 2), (w / 2, top + 0.42 * p.height, -d / 2 + 0.04))
    if p.arms:
        for s in (-1, 1):
            x = s * (w / 2 + 0.02)
            kit.slab((x - 0.03, top, -d / 2), (x + 0.03, top + 0.2, d / 2))
    return kit.mesh()


def build_bed(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    w, length = jitter(rng, 1.5) * p.width, jitter(rng, 2.05, 0.03) * p.length
    fy, my = 0.3, jitter(rng, 0.52)
    hz, hx = length / 2, w / 2
    _legs(kit, _layout(4, hx - 0.05, hz - 0.05, True), 0.12, 0.08, False)
    kit.slab((-hx, 0.12, -hz), (hx, fy, hz))
    kit.slab((-hx + 0.03, fy, -hz + 0.06), (hx - 0.03, my, hz - 0.03))
    kit.slab((-hx, 0.0, -hz - 0.07), (hx, jitter(rng, 1.05) * p.height, -hz))
    kit.slab((-hx, 0.0, hz), (hx, jitter(rng, 0.55), hz + 0.06))
    for s in (-1, 1):
        kit.ellipsoid((s * w * 0.23, my + 0.06, -hz + 0.3), (w * 0.2, 0.07, 0.18))
    return kit.mesh()


def build_bookshelf(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    w, h, d = (
        jitter(rng, 0.8) * p.width,
        jitter(rng, 1.8, 0.04) * p.height,
        jitter(rng, 0.3) * p.length,
    )
    t = 0.02
    hx = w / 2
    kit.slab((-hx, 0, -d / 2), (-hx + t, h, d / 2))
    kit.slab((hx - t, 0, -d / 2), (hx, h, d / 2))
    kit.slab((-hx + t, 0, -d / 2), (hx - t, 0.07, d / 2))
    kit.slab((-hx + t, h - t, -d / 2), (hx - t, h, d / 2))
    kit.slab((-hx + t, 0.07, -d / 2), (hx - t, h - t, -d / 2 + 0.01))
    n = clamp_count(p.shelves, 4, 1, 10)
    levels = np.linspace(0.07, h - t, n + 1)
    for k, y in enumerate(levels[:-1]):
        if k > 0:
            kit.slab((-hx + t, y - t, -d / 2 + 0.01), (hx - t, y, d / 2))
        space = levels[k + 1] - y - (t if k < n - 1 else 0.0)
        x = -hx + t + rng.uniform(0.0, 0.05)
        while x < hx - t - 0.06 and rng.random() < 0.92:
            bw = rng.uniform(0.02, 0.045)
            bh = space * rng.uniform(0.6, 0.88)
            kit.slab((x, y, -d / 2 + 0.01), (x + bw, y + bh, d / 2 - rng.uniform(0.02, 0.05)))
            x += bw + (0.0 if rng.random() < 0.7 else rng.uniform(0.02, 0.08))
    return kit.mesh()


def build_sofa(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    n = clamp_count(p.seats, 3, 1, 6)
    w, d = jitter(rng, 0.62 * n + 0.4) * p.length, jitter(rng, 0.9) * p.width
    arm = 0.2 if p.arms is not False else 0.0
    hx, hz = w / 2, d / 2
    base_y, seat_y = 0.1, jitter(rng, 0.4) * p.height
    _legs(kit, _layout(4, hx - 0.06, hz - 0.06, True), base_y, 0.06, True)
    kit.slab((-hx, base_y, -hz), (hx, seat_y, hz))
    back_t = 0.2 if p.back is not False else 0.0
    if back_t:
        kit.slab((-hx, base_y, -hz), (hx, jitter(rng, 0.85) * p.height, -hz + back_t))
    if arm:
        for s in (-1, 1):
            kit.slab(
                (min(s * hx, s * (hx - arm)), base_y, -hz),
                (max(s * hx, s * (hx - arm)), seat_y + 0.22 * p.height, hz),
            )
    inner0, inner1 = -hx + arm, hx - arm
    cw = (inner1 - inner0) / n
    for k in range(n):
        x0 = inner0 + k * cw
        kit.slab((x0 + 0.005, seat_y, -hz + back_t), (x0 + cw - 0.005, seat_y + 0.12, hz - 0.02))
    return kit.mesh()


def build_cabinet(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    w, h, d = jitter(rng, 0.8) * p.width, jitter(rng, 1.0) * p.height, jitter(rng, 0.45) * p.length
    hx, hz, foot = w / 2, d / 2, 0.08
    _legs(kit, _layout(4, hx - 0.04, hz - 0.04, True), foot, 0.04, False)
    kit.slab((-hx, foot, -hz), (hx, h, hz))
    if p.drawers:
        n = clamp_count(p.drawers, 3, 1, 8)
        gap = 0.01
        dh = (h - foot - gap * (n + 1)) / n
        for k in range(n):
            lo = foot + gap + k * (dh + gap)
            kit.slab((-hx + 0.02, lo, hz), (hx - 0.02, lo + dh, hz + 0.02))
            kit.slab((-0.05, lo + dh * 0.6, hz + 0.02), (0.05, lo + dh * 0.7, hz + 0.035))
    else:
        for s in (-1, 1):
            x0, x1 = sorted((s * 0.006, s * (hx - 0.015)))
            kit.slab((x0, foot + 0.02, hz), (x1, h - 0.02, hz + 0.02))
            kit.ellipsoid((s * 0.04, foot + (h - foot) * 0.55, hz + 0.03), (0.012, 0.012, 0.012), 1)
    return kit.mesh()
