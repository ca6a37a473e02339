"""Builders of the text library's other templates: vessels, vehicles, tools, toys and a lamp.

Each builder is ``(params, rng) -> MeshData``: metres, Y up, front +z, standing on y = 0,
shaped by the :class:`TextParams` fields its template declares and varied a little by the
seeded ``rng``. The registry is :data:`templates.TEMPLATES`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from worker.pipeline.lift.shapes import Kit, clamp_count, jitter, rot_y
from worker.pipeline.types import MeshData

if TYPE_CHECKING:
    from worker.pipeline.lift.text_library import TextParams


def _handle_torus(kit: Kit, radius: float, height: float, rng: np.random.Generator) -> None:
    major = jitter(rng, 0.3) * height
    kit.torus((radius, height * 0.52, 0.0), (0, 0, 1), major, jitter(rng, 0.075) * major + 0.004)


def build_mug(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    r, h = jitter(rng, 0.045) * p.width, jitter(rng, 0.1) * p.height
    kit.cylinder((0, 0, 0), (0, h, 0), r, sections=48)
    if p.handle is not False:
        _handle_torus(kit, r, h, rng)
    return kit.mesh()


def build_cup(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    r0, r1, h = (
        jitter(rng, 0.03) * p.width,
        jitter(rng, 0.045) * p.width,
        jitter(rng, 0.09) * p.height,
    )
    kit.cylinder((0, 0, 0), (0, h, 0), r0, r1, sections=48)
    if p.handle:
        _handle_torus(kit, (r0 + r1) / 2 - 0.002, h, rng)
    return kit.mesh()


def build_vase(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    wf, hf = p.width, p.height
    belly, neck = jitter(rng, 0.11, 0.1), jitter(rng, 0.045, 0.1)
    prof = [
        (0.0, 0.0),
        (0.06, 0.0),
        (0.065, 0.02),
        (belly, 0.12),
        (belly * 0.9, 0.2),
        (neck, 0.29),
        (neck * 0.95, 0.33),
        (neck * 1.3, 0.36),
        (neck, 0.36),
        (0.0, 0.32),
    ]
    kit.lathe([(r * wf, y * hf) for r, y in prof], sections=40)
    return kit.mesh()


def build_bottle(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    r, h = jitter(rng, 0.037) * p.width, jitter(rng, 0.16) * p.height
    neck = 0.014 * p.width
    top = h + 0.08
    prof = [
        (0.0, 0.0),
        (r * 0.95, 0.0),
        (r, 0.006),
        (r, h),
        (neck * 1.05, h + 0.045),
        (neck, top),
        (0.0, top),
    ]
    kit.lathe(prof, sections=40)
    kit.cylinder((0, top, 0), (0, top + 0.022, 0), neck * 1.15, sections=24)
    return kit.mesh()


def build_bowl(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    r, h = jitter(rng, 0.12) * p.width, jitter(rng, 0.075) * p.height
    prof = [
        (0.0, 0.0),
        (r * 0.38, 0.0),
        (r * 0.4, h * 0.12),
        (r * 0.8, h * 0.55),
        (r, h),
        (r * 0.92, h),
        (r * 0.72, h * 0.6),
        (r * 0.35, h * 0.28),
        (0.0, h * 0.25),
    ]
    kit.lathe(prof, sections=48)
    return kit.mesh()


def _wheels(
    kit: Kit, n: int, zs_front_to_back: list[float], x: float, y: float, r: float, t: float
) -> None:
    """Wheels (axles along x) on the given axles; an odd count puts one wheel centred on the
    front axle."""
    single = n % 2 == 1
    for k, z in enumerate(zs_front_to_back):
        if k == 0 and single:
            kit.cylinder((-t / 2, y, z), (t / 2, y, z), r)
            continue
        for s in (-1, 1):
            kit.cylinder((s * (x - t / 2), y, z), (s * (x + t / 2), y, z), r)


def _axles(n: int, z_front: float, z_back: float) -> list[float]:
    count = (n + 1) // 2
    return list(np.linspace(z_front, z_back, count)) if count > 1 else [z_front]


def build_car(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    length, w = jitter(rng, 4.2, 0.04) * p.length, jitter(rng, 1.8, 0.03) * p.width
    hz, hx = length / 2, w / 2
    r = jitter(rng, 0.34)
    kit.slab((-hx, 0.28, -hz), (hx, jitter(rng, 0.85) * p.height, hz))
    top = jitter(rng, 1.38) * p.height
    kit.slab((-hx * 0.86, 0.85 * p.height - 0.01, -hz * 0.62), (hx * 0.86, top, hz * 0.22))
    n = clamp_count(p.wheels, 4, 3, 10)
    _wheels(kit, n, _axles(n, hz * 0.66, -hz * 0.64), hx - 0.1, r, r, 0.26)
    return kit.mesh()


def build_truck(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    length, w = jitter(rng, 7.0, 0.04) * p.length, jitter(rng, 2.4, 0.03) * p.width
    hz, hx = length / 2, w / 2
    r = jitter(rng, 0.5)
    kit.slab((-hx * 0.8, 0.55, -hz), (hx * 0.8, 0.95, hz))
    cab = jitter(rng, 1.7)
    kit.slab((-hx, 0.95, hz - cab), (hx, jitter(rng, 2.7) * p.height, hz))
    kit.slab((-hx, 0.95, -hz), (hx, jitter(rng, 3.4) * p.height, hz - cab - 0.15))
    n = clamp_count(p.wheels, 6, 4, 18)
    axles = (n + 1) // 2
    zs = [hz - cab * 0.5, *np.linspace(-hz * 0.25, -hz * 0.75, axles - 1)]
    _wheels(kit, n, [float(z) for z in zs], hx - 0.15, r, r, 0.35)
    return kit.mesh()


def build_airplane(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    length, span = jitter(rng, 10.0, 0.04) * p.length, jitter(rng, 10.5, 0.05) * p.width
    hz, fr = length / 2, jitter(rng, 0.6) * p.height
    kit.capsule((0, fr, -hz + fr), (0, fr, hz - fr), fr)
    kit.slab((-span / 2, fr * 0.7, -0.4), (span / 2, fr * 0.7 + 0.16, 1.2))
    kit.slab((-span * 0.18, fr * 1.2, -hz + 0.1), (span * 0.18, fr * 1.2 + 0.1, -hz + 1.0))
    kit.slab((-0.06, fr * 1.6, -hz + 0.1), (0.06, fr * 1.6 + jitter(rng, 1.9), -hz + 1.3))
    for s in (-1, 1):
        x = s * span * 0.22
        kit.cylinder((x, fr * 0.3, -0.3), (x, fr * 0.3, 1.4), 0.32, 0.3)
    return kit.mesh()


def build_boat(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    length, w, deck = (
        jitter(rng, 5.0, 0.04) * p.length,
        jitter(rng, 1.8) * p.width,
        jitter(rng, 0.9),
    )
    hz, hx = length / 2, w / 2
    kit.convex(
        [
            (-hx, deck, -hz),
            (hx, deck, -hz),
            (-hx, deck, hz * 0.45),
            (hx, deck, hz * 0.45),
            (0, deck + 0.15, hz),
            (-hx * 0.3, 0.0, -hz * 0.85),
            (hx * 0.3, 0.0, -hz * 0.85),
            (-hx * 0.3, 0.0, hz * 0.35),
            (hx * 0.3, 0.0, hz * 0.35),
            (0, deck * 0.45, hz * 0.97),
        ]
    )
    kit.slab((-hx * 0.6, deck, -hz * 0.7), (hx * 0.6, deck + 0.6 * p.height, -hz * 0.1))
    mast = jitter(rng, 4.5) * p.height
    kit.cylinder((0, deck, hz * 0.05), (0, deck + mast, hz * 0.05), 0.06, sections=16)
    kit.convex(
        [
            (-0.02, deck + 0.9, hz * 0.07),
            (0.02, deck + 0.9, hz * 0.07),
            (-0.02, deck + mast * 0.95, hz * 0.07),
            (0.02, deck + mast * 0.95, hz * 0.07),
            (-0.02, deck + 0.9, hz * 0.85),
            (0.02, deck + 0.9, hz * 0.85),
        ]
    )
    return kit.mesh()


def build_hammer(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    h = jitter(rng, 0.32) * p.length * p.height
    kit.cylinder((0, 0, 0), (0, 0.11, 0), 0.018, sections=24)
    kit.cylinder((0, 0.11, 0), (0, h, 0), 0.014, sections=24)
    hw = jitter(rng, 0.065)
    kit.slab((-hw, h - 0.012, -0.014), (hw * 0.8, h + 0.022, 0.014))
    kit.cylinder((hw * 0.8, h + 0.005, 0), (hw * 0.8 + 0.03, h + 0.005, 0), 0.016, sections=24)
    kit.convex(
        [
            (-hw, h - 0.01, -0.012),
            (-hw, h + 0.02, -0.012),
            (-hw, h - 0.01, 0.012),
            (-hw, h + 0.02, 0.012),
            (-hw - 0.05, h - 0.025, 0.0),
        ]
    )
    return kit.mesh()


def build_screwdriver(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    grip, shaft = jitter(rng, 0.1) * p.height, jitter(rng, 0.15) * p.length
    r = jitter(rng, 0.016) * p.width
    kit.capsule((0, r, 0), (0, grip, 0), r)
    kit.cylinder((0, grip, 0), (0, grip + 0.012, 0), r * 0.6, sections=24)
    top = grip + 0.012 + shaft
    kit.cylinder((0, grip + 0.012, 0), (0, top, 0), 0.0035, sections=16)
    kit.cylinder((0, top, 0), (0, top + 0.012, 0), 0.0035, 0.0008, sections=16)
    return kit.mesh()


def build_wrench(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    h, t = jitter(rng, 0.2) * p.length, 0.008
    kit.slab((-0.011 * p.width, 0.02, -t / 2), (0.011 * p.width, h, t / 2))
    kit.torus((0, 0.0, 0), (0, 0, 1), 0.017, 0.007)
    kit.slab((-0.024, h, -t / 2), (0.024, h + 0.016, t / 2))
    for s in (-1, 1):
        kit.slab((s * 0.014 - 0.009, h + 0.016, -t / 2), (s * 0.014 + 0.009, h + 0.045, t / 2))
    return kit.mesh()


def build_axe(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    h = jitter(rng, 0.7) * p.length * p.height
    kit.cylinder((0, 0, 0), (0, h, 0), 0.018, sections=24)
    bw = jitter(rng, 0.16) * p.width
    kit.convex(
        [
            (-0.035, h - 0.1, -0.022),
            (-0.035, h - 0.01, -0.022),
            (-0.035, h - 0.1, 0.022),
            (-0.035, h - 0.01, 0.022),
            (0.03, h - 0.1, -0.02),
            (0.03, h - 0.01, -0.02),
            (0.03, h - 0.1, 0.02),
            (0.03, h - 0.01, 0.02),
            (bw, h - 0.17, -0.002),
            (bw, h + 0.04, -0.002),
            (bw, h - 0.17, 0.002),
            (bw, h + 0.04, 0.002),
        ]
    )
    return kit.mesh()


def build_rocket(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    r, body = jitter(rng, 0.1) * p.width, jitter(rng, 0.85) * p.height * p.length
    y0 = 0.12
    kit.cylinder((0, 0, 0), (0, y0, 0), r * 0.8, r * 0.6)
    kit.cylinder((0, y0, 0), (0, y0 + body, 0), r, sections=40)
    kit.cylinder((0, y0 + body, 0), (0, y0 + body + jitter(rng, 0.3), 0), r, 0.0, sections=40)
    n = clamp_count(p.fins, 4, 2, 8)
    for k in range(n):
        a = 2 * np.pi * k / n
        rot = rot_y(a)
        centre = rot @ np.array([r + 0.05, 0.15, 0.0])
        kit.box(centre, (0.14, 0.3, 0.014), rot)
    return kit.mesh()


def build_teddy_bear(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    hf, wf = p.height, p.width
    kit.ellipsoid((0, 0.22 * hf, 0), (0.15 * wf, 0.19 * hf, 0.13))
    hy, hr = 0.52 * hf, jitter(rng, 0.13)
    kit.ellipsoid((0, hy, 0), (hr, hr, hr))
    for s in (-1, 1):
        kit.ellipsoid((s * hr * 0.72, hy + hr * 0.72, -0.01), (0.045, 0.045, 0.025))
        kit.capsule((s * 0.12 * wf, 0.3 * hf, 0.02), (s * 0.22 * wf, 0.17 * hf, 0.09), 0.045)
        kit.capsule((s * 0.08 * wf, 0.07, 0.04), (s * 0.1 * wf, 0.055, 0.19), 0.055)
    kit.ellipsoid((0, hy - 0.03, hr * 0.85), (0.05, 0.04, 0.045))
    return kit.mesh()


def build_robot(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    hf, wf = p.height, p.width
    leg_h = jitter(rng, 0.42) * hf
    torso = jitter(rng, 0.38) * hf
    tw = 0.32 * wf
    for s in (-1, 1):
        kit.slab((s * 0.09 - 0.05, 0, -0.06), (s * 0.09 + 0.05, leg_h, 0.06))
        x0, x1 = sorted((s * tw / 2, s * (tw / 2 + 0.08)))
        kit.slab((x0, leg_h + torso * 0.25, -0.05), (x1, leg_h + torso - 0.02, 0.05))
    kit.slab((-tw / 2, leg_h, -0.1), (tw / 2, leg_h + torso, 0.1))
    top = leg_h + torso
    kit.cylinder((0, top, 0), (0, top + 0.04, 0), 0.035)
    hs = jitter(rng, 0.2)
    kit.slab((-hs / 2, top + 0.04, -hs / 2), (hs / 2, top + 0.04 + hs, hs / 2))
    ay = top + 0.04 + hs
    kit.cylinder((0, ay, 0), (0, ay + 0.08, 0), 0.008, sections=12)
    kit.ellipsoid((0, ay + 0.1, 0), (0.022, 0.022, 0.022), 1)
    return kit.mesh()


def build_ball(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    r = jitter(rng, 0.11)
    kit.ellipsoid((0, r, 0), (r * p.width, r * p.height, r * p.width), subdivisions=3)
    return kit.mesh()


def build_duck(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    kit.ellipsoid((0, 0.08, 0), (0.1 * p.width, 0.075 * p.height, 0.13 * p.length))
    hr = jitter(rng, 0.06)
    kit.ellipsoid((0, 0.19 * p.height, 0.07), (hr, hr, hr))
    kit.ellipsoid((0, 0.18 * p.height, 0.07 + hr + 0.015), (0.03, 0.011, 0.035))
    kit.ellipsoid((0, 0.13, -0.12 * p.length), (0.04, 0.035, 0.04))
    return kit.mesh()


def build_train(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    length, w = jitter(rng, 3.2, 0.04) * p.length, jitter(rng, 1.0, 0.03) * p.width
    hz, hx = length / 2, w / 2
    kit.slab((-hx, 0.28, -hz), (hx, 0.48, hz))
    br = jitter(rng, 0.34) * p.width
    kit.cylinder((0, 0.48 + br, -hz * 0.35), (0, 0.48 + br, hz), br, sections=40)
    cab_top = jitter(rng, 1.5) * p.height
    kit.slab((-hx, 0.48, -hz), (hx, cab_top, -hz * 0.35))
    kit.slab((-hx - 0.05, cab_top, -hz - 0.05), (hx + 0.05, cab_top + 0.06, -hz * 0.35 + 0.05))
    cz = hz * 0.65
    kit.cylinder((0, 0.48 + br * 1.9, cz), (0, 0.48 + br * 2 + 0.3, cz), 0.09, 0.13, sections=24)
    n = clamp_count(p.wheels, 6, 2, 12)
    per_side = max(1, n // 2)
    for z in np.linspace(hz * 0.75, -hz * 0.75, per_side):
        for s in (-1, 1):
            kit.cylinder((s * (hx - 0.1), 0.24, z), (s * (hx + 0.02), 0.24, z), 0.24)
    return kit.mesh()


def build_lamp(p: TextParams, rng: np.random.Generator) -> MeshData:
    kit = Kit()
    h = jitter(rng, 0.5) * p.height
    base = jitter(rng, 0.1) * p.width
    if p.shape in ("square", "rectangular"):
        kit.slab((-base, 0, -base), (base, 0.03, base))
    else:
        kit.cylinder((0, 0, 0), (0, 0.03, 0), base, sections=40)
    kit.cylinder((0, 0.03, 0), (0, h * 0.75, 0), 0.012, sections=16)
    shade = jitter(rng, 0.17) * p.width
    kit.cylinder((0, h * 0.62, 0), (0, h, 0), shade, shade * 0.55, sections=40)
    return kit.mesh()


# -- the library ----------------------------------------------------------------------------
