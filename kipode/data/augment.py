"""Photometric training augmentations of image crops, as the paper lists them (Sec. 4):
random gamma, Gaussian blur, Gaussian noise, ISO-like noise and colour jitter.

Each works on an ``(H, W, 3)`` float32 RGB image in ``[0, 1]`` and draws from a numpy
``Generator``, so a crop's augmentation is reproducible from its seed. :func:`photometric`
applies each one with its probability, in a random order for the colour ones, and clips to
``[0, 1]``. The geometric augmentations (random scale, rotation and translation of the crop)
are part of the crop itself, see :func:`kipode.data.crops.crop_record`.

Example:
    >>> import numpy as np
    >>> img = np.full((8, 8, 3), 0.5, dtype=np.float32)
    >>> out = photometric(img, np.random.default_rng(0))
    >>> out.shape, out.dtype, bool((out >= 0).all() and (out <= 1).all())
    ((8, 8, 3), dtype('float32'), True)
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["random_gamma", "gaussian_blur", "gaussian_noise", "iso_noise", "colour_jitter", "photometric",
           "coarse_dropout"]


def random_gamma(img: np.ndarray, rng: np.random.Generator, low: float = 0.8,
                 high: float = 1.25) -> np.ndarray:
    """``img ** gamma`` with ``gamma`` uniform in ``[low, high]``."""
    return np.power(np.clip(img, 0, 1), rng.uniform(low, high)).astype(np.float32)


def gaussian_blur(img: np.ndarray, rng: np.random.Generator, max_sigma: float = 1.2) -> np.ndarray:
    """Blur with a Gaussian of standard deviation uniform in ``[0.3, max_sigma]`` pixels."""
    s = rng.uniform(0.3, max_sigma)
    k = 2 * int(np.ceil(2.5 * s)) + 1
    return cv2.GaussianBlur(img, (k, k), s, borderType=cv2.BORDER_REFLECT)


def gaussian_noise(img: np.ndarray, rng: np.random.Generator, max_std: float = 0.05) -> np.ndarray:
    """Add i.i.d. Gaussian noise of standard deviation uniform in ``[0.005, max_std]``."""
    return (img + rng.normal(0, rng.uniform(0.005, max_std), img.shape)).astype(np.float32)


def iso_noise(img: np.ndarray, rng: np.random.Generator, color_shift=(0.01, 0.05),
              intensity=(0.1, 0.5)) -> np.ndarray:
    """Camera-sensor-like noise (like albumentations' ``ISONoise``): Gaussian noise on the hue
    and intensity-dependent (Poisson-like, std ~ sqrt(L)) noise on the lightness."""
    cs = rng.uniform(*color_shift)
    it = rng.uniform(*intensity)
    hls = cv2.cvtColor(np.clip(img, 0, 1).astype(np.float32), cv2.COLOR_RGB2HLS)  # H in [0, 360)
    hls[..., 0] = np.mod(hls[..., 0] + rng.normal(0, cs * 360, hls.shape[:2]), 360)
    L = hls[..., 1]
    hls[..., 1] = np.clip(L + rng.normal(0, 1, L.shape) * it * 0.1 * np.sqrt(np.maximum(L, 0)), 0, 1)
    return cv2.cvtColor(hls.astype(np.float32), cv2.COLOR_HLS2RGB)


def colour_jitter(img: np.ndarray, rng: np.random.Generator, brightness: float = 0.3, contrast: float = 0.3,
                  saturation: float = 0.3, hue: float = 0.03) -> np.ndarray:
    """Random brightness, contrast and saturation factors in ``1 +- value`` and a hue shift of
    ``+- hue`` turns, applied in a random order."""
    out = img.astype(np.float32)
    for op in rng.permutation(4):
        if op == 0:
            out = out * rng.uniform(1 - brightness, 1 + brightness)
        elif op == 1:
            m = out.mean()
            out = (out - m) * rng.uniform(1 - contrast, 1 + contrast) + m
        elif op == 2:
            grey = out @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
            out = grey[..., None] + (out - grey[..., None]) * rng.uniform(1 - saturation, 1 + saturation)
        else:
            hsv = cv2.cvtColor(np.clip(out, 0, 1).astype(np.float32), cv2.COLOR_RGB2HSV)
            hsv[..., 0] = np.mod(hsv[..., 0] + rng.uniform(-hue, hue) * 360, 360)
            out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
        out = out.astype(np.float32)
    return out


def photometric(img: np.ndarray, rng: np.random.Generator, *, p_colour: float = 0.8, p_gamma: float = 0.5,
                p_blur: float = 0.3, p_noise: float = 0.3, p_iso: float = 0.3) -> np.ndarray:
    """The paper's photometric augmentations, each applied with its probability; clipped to [0, 1].

    Args:
        img: ``(H, W, 3)`` float32 RGB in ``[0, 1]``.
        rng: the random generator.
        p_colour, p_gamma, p_blur, p_noise, p_iso: probabilities of colour jitter, random gamma,
            Gaussian blur, Gaussian noise and ISO noise.

    Returns:
        the augmented ``(H, W, 3)`` float32 image in ``[0, 1]``.
    """
    img = np.asarray(img, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"img: expected shape (H, W, 3), got {img.shape}")
    u = rng.random(5)
    if u[0] < p_colour:
        img = np.clip(colour_jitter(img, rng), 0, 1)
    if u[1] < p_gamma:
        img = random_gamma(img, rng)
    if u[2] < p_blur:
        img = gaussian_blur(img, rng)
    if u[3] < p_iso:
        img = iso_noise(img, rng)
    if u[4] < p_noise:
        img = gaussian_noise(img, rng)
    return np.clip(img, 0, 1).astype(np.float32)


def coarse_dropout(img: np.ndarray, rng: np.random.Generator, *, holes: tuple[int, int] = (1, 4),
                   size: tuple[float, float] = (0.1, 0.4)) -> np.ndarray:
    """Coarse dropout (cutout): paint 1 to 4 rectangles over the image, each of sides ``size``
    (a fraction of the image's side) and filled with one random colour or with noise, so the
    network learns to read an object that something unseen in training hides.

    We write our own rather than use albumentations' ``CoarseDropout``: it is a dozen lines, and
    it keeps every draw on the crop's own ``Generator`` (reproducible per crop and epoch).

    Args:
        img: ``(H, W, 3)`` float32 RGB in ``[0, 1]``.
        rng: the random generator.
        holes: inclusive range of rectangles.
        size: range of a rectangle's sides as fractions of the image's height and width.

    Returns:
        a new ``(H, W, 3)`` float32 image in ``[0, 1]``.

    Example:
        >>> img = np.zeros((32, 32, 3), dtype=np.float32)
        >>> out = coarse_dropout(img, np.random.default_rng(1))
        >>> out.shape, bool((out != 0).any()), bool((img == 0).all())
        ((32, 32, 3), True, True)
    """
    if not (1 <= holes[0] <= holes[1] and 0 < size[0] <= size[1] <= 1):
        raise ValueError(f"holes, size: need 1 <= holes[0] <= holes[1] and 0 < size[0] <= size[1] <= 1, "
                         f"got {holes!r}, {size!r}")
    out = np.array(img, dtype=np.float32, copy=True)
    H, W = out.shape[:2]
    for _ in range(int(rng.integers(holes[0], holes[1] + 1))):
        h = max(1, int(round(H * rng.uniform(*size))))
        w = max(1, int(round(W * rng.uniform(*size))))
        y, x = int(rng.integers(0, H - h + 1)), int(rng.integers(0, W - w + 1))
        if rng.random() < 0.5:
            out[y:y + h, x:x + w] = rng.random(3, dtype=np.float32)
        else:
            out[y:y + h, x:x + w] = rng.random((h, w, 3), dtype=np.float32)
    return out
