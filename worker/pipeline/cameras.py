"""Cameras of the project's view convention: world to image and back.

World frame: Y up, as glTF and the prompts' meshes. A camera looks at ``center`` from the
direction given by azimuth and elevation (degrees)::

    d = (cos(el)·sin(az), sin(el), cos(el)·cos(az))      # from center towards the camera
    up = (−sin(el)·sin(az), cos(el), −sin(el)·cos(az))   # image up
    right = forward × up, forward = −d

which gives the named views:

    front   az 0,    el 0    camera on +Z looking −Z, image right +X, up +Y
    back    az 180,  el 0    camera on −Z looking +Z, right −X, up +Y
    left    az −90,  el 0    camera on −X looking +X, right +Z, up +Y
    right   az 90,   el 0    camera on +X looking −X, right −Z, up +Y
    top     az 0,    el 90   camera on +Y looking −Y, right +X, up −Z
    bottom  az 0,    el −90  camera on −Y looking +Y, right +X, up +Z

Image coordinates: ``(col, row)`` in pixels, row 0 at the top, pixel centres at integer + 0.5.
Orthographic: the image height spans ``ortho_scale`` world units (square pixels).
Perspective: the camera sits ``distance`` from ``center``; ``fov_deg`` is the vertical field
of view. ``ortho_scale=None`` means "not known": the views of one prompt then share one
scale and centre (see :func:`worker.pipeline.lift.visual_hull`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from worker.pipeline.types import FloatArray

Projection = Literal["orthographic", "perspective"]

#: view label -> (azimuth, elevation) in degrees
VIEWS: dict[str, tuple[float, float]] = {
    "front": (0.0, 0.0),
    "back": (180.0, 0.0),
    "left": (-90.0, 0.0),
    "right": (90.0, 0.0),
    "top": (0.0, 90.0),
    "bottom": (0.0, -90.0),
}


@dataclass(frozen=True)
class Camera:
    """A pinhole or orthographic camera for an image of ``width`` × ``height`` pixels."""

    width: int
    height: int
    azimuth: float = 0.0
    elevation: float = 0.0
    projection: Projection = "orthographic"
    ortho_scale: float | None = 1.0
    fov_deg: float = 40.0
    distance: float = 2.0
    center: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if self.projection not in ("orthographic", "perspective"):
            raise ValueError(f"unknown projection {self.projection!r}")
        if self.projection == "perspective":
            if not 1.0 <= self.fov_deg <= 170.0:
                raise ValueError(f"fov_deg must be in [1, 170], got {self.fov_deg}")
            if self.distance <= 0:
                raise ValueError(f"distance must be positive, got {self.distance}")
        if self.ortho_scale is not None and self.ortho_scale <= 0:
            raise ValueError(f"ortho_scale must be positive, got {self.ortho_scale}")

    @classmethod
    def view(cls, label: str, width: int, height: int | None = None, **kwargs: object) -> Camera:
        """The named view (front, back, left, right, top, bottom)."""
        try:
            az, el = VIEWS[label]
        except KeyError:
            known = ", ".join(VIEWS)
            raise ValueError(f"unknown view {label!r}; known views: {known}") from None
        return cls(width=width, height=height or width, azimuth=az, elevation=el, **kwargs)  # type: ignore[arg-type]

    def with_size(self, width: int, height: int) -> Camera:
        return replace(self, width=width, height=height)

    # -- frame --------------------------------------------------------------------------

    def basis(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(right, up, d): unit vectors; ``d`` points from the centre towards the camera."""
        az, el = math.radians(self.azimuth), math.radians(self.elevation)
        d = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        up = np.array([-math.sin(el) * math.sin(az), math.cos(el), -math.sin(el) * math.cos(az)])
        right = np.cross(-d, up)
        return right, up, d

    @property
    def eye(self) -> FloatArray:
        """The camera position (perspective), or a point on its axis (orthographic)."""
        _, _, d = self.basis()
        return np.asarray(self.center, dtype=np.float64) + self.distance * d

    def _pixel_size(self) -> float:
        """World units per pixel at the image plane (orthographic)."""
        scale = 1.0 if self.ortho_scale is None else self.ortho_scale
        return scale / self.height

    def _focal(self) -> float:
        return 0.5 * self.height / math.tan(math.radians(self.fov_deg) / 2)

    # -- projection ---------------------------------------------------------------------

    def project(self, points: FloatArray) -> tuple[FloatArray, FloatArray]:
        """World points (n,3) -> (pixels (n,2) float as (col, row), depth (n,) float).

        Depth is the distance along the viewing direction from the eye (larger = farther);
        perspective points behind the camera get depth ≤ 0 and meaningless pixels. Each
        point's answer depends on that point alone, to the last bit: not on the others
        projected with it (a matrix product rounds a batch of one differently).
        """
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (n,3), got {points.shape}")
        right, up, d = self.basis()
        rel = points - self.eye

        def along(axis: FloatArray) -> FloatArray:
            out: FloatArray = rel[:, 0] * axis[0] + rel[:, 1] * axis[1] + rel[:, 2] * axis[2]
            return out

        x, y, z = along(right), along(up), along(-d)
        cx, cy = self.width / 2, self.height / 2
        if self.projection == "orthographic":
            s = self._pixel_size()
            cols, rows = cx + x / s, cy - y / s
        else:
            f = self._focal()
            safe = np.where(np.abs(z) > 1e-12, z, 1e-12)
            cols, rows = cx + f * x / safe, cy - f * y / safe
        return np.stack([cols, rows], axis=1), z

    def unproject(self, pixels: FloatArray, depth: FloatArray) -> FloatArray:
        """Inverse of :meth:`project`: (n,2) pixels and (n,) depths -> (n,3) world points."""
        pixels = np.asarray(pixels, dtype=np.float64)
        depth = np.asarray(depth, dtype=np.float64)
        right, up, d = self.basis()
        cx, cy = self.width / 2, self.height / 2
        if self.projection == "orthographic":
            s = self._pixel_size()
            x, y = (pixels[:, 0] - cx) * s, (cy - pixels[:, 1]) * s
        else:
            f = self._focal()
            x, y = (pixels[:, 0] - cx) * depth / f, (cy - pixels[:, 1]) * depth / f
        out: FloatArray = self.eye + np.outer(x, right) + np.outer(y, up) - np.outer(depth, d)
        return out

    def pixel_footprint(self, depth: FloatArray | float) -> FloatArray:
        """World units covered by one pixel at ``depth`` (constant when orthographic)."""
        if self.projection == "orthographic":
            return np.full(np.shape(depth), self._pixel_size())
        return np.asarray(depth, dtype=np.float64) / self._focal()


def framing_camera(
    label_or_angles: str | tuple[float, float],
    size: int,
    *,
    projection: Projection = "orthographic",
    margin: float = 1.1,
    extent: float = 1.0,
    fov_deg: float = 40.0,
) -> Camera:
    """A camera that frames a centred object whose longest side is ``extent``.

    Orthographic: the image height spans ``margin · extent`` world units for views along
    an axis, ``√2`` times that for oblique ones (a box seen across its diagonal).
    Perspective: the camera backs off until the object's bounding sphere fits the field of
    view.
    """
    if isinstance(label_or_angles, str):
        if label_or_angles not in VIEWS:
            raise ValueError(f"unknown view {label_or_angles!r}; known views: {', '.join(VIEWS)}")
        az, el = VIEWS[label_or_angles]
    else:
        az, el = label_or_angles
    axis_aligned = az % 90 == 0 and el % 90 == 0
    span = margin * extent * (1.0 if axis_aligned else math.sqrt(2))
    if projection == "orthographic":
        return Camera(size, size, az, el, "orthographic", ortho_scale=span)
    radius = 0.5 * extent * math.sqrt(3) * margin
    distance = radius / math.sin(math.radians(fov_deg) / 2)
    return Camera(size, size, az, el, "perspective", fov_deg=fov_deg, distance=distance)
