"""From an image prompt's wire form to decoded views with cameras, and the lift itself.

Kept apart from the lifters so the client (at submit) and the worker (at plan) read and
check images the same way.
"""

from __future__ import annotations

from schemas.prompts import CameraSpec, ImagePrompt, ImageViewRef, TextPrompt
from worker.pipeline.cameras import VIEWS, Camera
from worker.pipeline.lift import ImageView, LiftResult, lifter_for
from worker.pipeline.lift.images import ImageLimits, read_image


def camera_for(ref: ImageViewRef, width: int, height: int) -> tuple[Camera, str, bool]:
    """(camera, label, known) for one view of ``width`` × ``height`` pixels.

    A named view is orthographic with the prompt's shared scale; ``unknown`` is guessed
    as a front view and marked not known; an explicit camera is taken as given.
    """
    if ref.camera is not None:
        spec: CameraSpec = ref.camera
        cam = Camera(
            width,
            height,
            azimuth=spec.azimuth,
            elevation=spec.elevation,
            projection=spec.projection,
            ortho_scale=spec.ortho_scale,
            fov_deg=spec.fov_deg,
            distance=spec.distance,
        )
        return cam, "camera", True
    label = ref.view or "unknown"
    if label == "unknown":
        return Camera.view("front", width, height, ortho_scale=None), label, False
    if label not in VIEWS:
        raise ValueError(f"unknown view label {label!r}; known: {', '.join(VIEWS)}, unknown")
    return Camera.view(label, width, height, ortho_scale=None), label, True


def decode_views(
    prompt: ImagePrompt, images: list[bytes], limits: ImageLimits | None = None
) -> list[ImageView]:
    """The prompt's views decoded (``images[i]`` the bytes of ``prompt.views[i]``)."""
    if len(images) != len(prompt.views):
        raise ValueError(f"{len(prompt.views)} views but {len(images)} images")
    out = []
    for n, (ref, data) in enumerate(zip(prompt.views, images, strict=True)):
        name = f"view {n + 1}" + (f" ({ref.filename})" if ref.filename else "")
        rgba = read_image(data, limits, name=name)
        h, w = rgba.shape[:2]
        cam, label, known = camera_for(ref, w, h)
        out.append(ImageView(rgba, cam, label, known))
    return out


def lift(
    prompt: ImagePrompt | TextPrompt,
    lifter: str | None,
    config: dict[str, object] | None,
    seed: int,
    images: list[bytes] | None = None,
    limits: ImageLimits | None = None,
) -> LiftResult:
    """Lift an image or text prompt with the named lifter (the kind's default if None)."""
    from worker.pipeline.lift import LIFTERS

    if isinstance(prompt, TextPrompt):
        name = lifter_for("text", lifter).name
        return LIFTERS.cached(name, config).lift_text(prompt.text, seed)
    views = decode_views(prompt, images or [], limits)
    name = lifter_for("image", lifter).name
    return LIFTERS.cached(name, config).lift_images(views, seed)
