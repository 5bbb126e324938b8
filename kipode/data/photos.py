"""Real photographs for backgrounds and textures: the sample images scikit-image ships.

scikit-image's wheel carries a few dozen photographs and scans in ``skimage/data`` (an astronaut,
a cat, coffee, bricks, grass, gravel, a rocket, a motorcycle, a retina, a page of text, ...), read
here straight from the installed package, so nothing is downloaded and no test image of any
dataset is ever used. :func:`photo_background` turns one of them into a frame-sized background: a
random crop at a random scale, flipped, tinted and brightened at random.

Example:
    >>> import numpy as np
    >>> img = photo_background(np.random.default_rng(0), 64, 48)
    >>> img.shape, img.dtype
    ((48, 64, 3), dtype('uint8'))
"""

from __future__ import annotations

import functools
from importlib import resources

import cv2
import numpy as np

__all__ = ["PHOTO_NAMES", "photos", "photo_background"]

#: The photographs and scans of ``skimage/data`` used (grey ones are repeated into RGB).
PHOTO_NAMES = ("astronaut.png", "brick.png", "camera.png", "chelsea.png", "coffee.png", "coins.png",
               "grass.png", "gravel.png", "hubble_deep_field.jpg", "ihc.png", "motorcycle_left.png",
               "motorcycle_right.png", "page.png", "retina.jpg", "rocket.jpg", "text.png", "moon.png")


@functools.cache
def photos() -> tuple[np.ndarray, ...]:
    """The photographs as ``(H, W, 3)`` uint8 RGB arrays, read once per process.

    Raises:
        FileNotFoundError: scikit-image is not installed, or its wheel lacks a listed image.
    """
    try:
        folder = resources.files("skimage") / "data"
    except ModuleNotFoundError as err:
        raise FileNotFoundError("photos: scikit-image is not installed (pip install scikit-image); "
                                "its sample images are kipode's real photographs") from err
    out = []
    for name in PHOTO_NAMES:
        path = folder / name
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"photos: {path} is missing or unreadable")
        out.append(np.ascontiguousarray(img[..., ::-1]))  # BGR -> RGB
    return tuple(out)


def photo_background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A ``(height, width, 3)`` uint8 background cut from a random photograph.

    A crop of 25 % to 100 % of the photograph's shorter side, with the frame's aspect ratio, resized
    to the frame, flipped left-right with probability 1/2, each channel scaled by a factor in
    ``[0.7, 1.3]`` and the whole shifted by up to 30 grey levels.
    """
    img = photos()[int(rng.integers(len(PHOTO_NAMES)))]
    h, w = img.shape[:2]
    aspect = width / height
    ch = int(min(h, w / aspect) * rng.uniform(0.25, 1.0))
    cw = max(2, int(ch * aspect))
    ch = max(2, ch)
    y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    out = cv2.resize(img[y0:y0 + ch, x0:x0 + cw], (width, height), interpolation=cv2.INTER_LINEAR)
    if rng.random() < 0.5:
        out = out[:, ::-1]
    gain = rng.uniform(0.7, 1.3, 3).astype(np.float32)
    out = out.astype(np.float32) * gain + np.float32(rng.uniform(-30, 30))
    return np.clip(out, 0, 255).astype(np.uint8)
