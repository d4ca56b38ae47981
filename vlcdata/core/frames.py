"""Source frames -> the stored square resolution, the same way for every source."""

from __future__ import annotations

import numpy as np
from PIL import Image

ASPECTS = ("crop", "pad")


def to_square(image: Image.Image, size: int, aspect: str = "crop",
              resample: Image.Resampling = Image.Resampling.BICUBIC) -> np.ndarray:
    """RGB image -> size x size uint8: centre crop of the short side (crop) or black borders (pad).

    The crop is taken before resampling, so the discarded margins never bleed into the edge pixels.
    """
    image = image.convert("RGB")
    w, h = image.size
    if aspect == "crop":
        side = min(w, h)
        if w != h:
            left, top = (w - side) // 2, (h - side) // 2
            image = image.crop((left, top, left + side, top + side))
        if side != size:
            image = image.resize((size, size), resample)
        return np.asarray(image, dtype=np.uint8)
    if aspect != "pad":
        raise ValueError(f"aspect must be one of {ASPECTS}, got {aspect!r}")
    scale = size / max(w, h)
    nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
    canvas = Image.new("RGB", (size, size))
    canvas.paste(image.resize((nw, nh), resample) if (nw, nh) != (w, h) else image,
                 ((size - nw) // 2, (size - nh) // 2))
    return np.asarray(canvas, dtype=np.uint8)
