"""Image-space camera effects applied to a rendered image (``SynthConfig.sensor_effects``).

Each effect is applied with probability ``p``, in this order (the order a camera applies them):

1. **exposure**: intensities scaled by ``2 ** U(-0.8, 0.6)`` (about -0.8 to +0.6 stops), in
   linear light (sRGB decoded with gamma 2.2, scaled, encoded again), so highlights clip;
2. **white balance**: per-channel gains ``U(0.8, 1.2)`` normalised to a mean of 1 (a colour cast);
3. **defocus blur**: Gaussian, sigma ``U(0.4, 1.6)`` px;
4. **sensor noise**: signal-dependent shot noise plus read noise, ``sigma^2 = a I + b`` on the
   [0, 1] scale with ``a ~ U(0.0005, 0.01)``, ``b ~ U(1e-5, 4e-4)``;
5. **JPEG**: re-encoded at quality ``U(35, 90)`` (block and ringing artefacts).

Ground truth (masks, depth, poses) is unchanged: the effects only change pixel values. The
generator draws them from a stream of their own, so turning them on or off changes no scene.
"""

from __future__ import annotations

import cv2
import numpy as np

from surfemb_core.errors import ConfigError, ShapeError


def apply_sensor_effects(rgb: np.ndarray, rng: np.random.Generator, p: float) -> np.ndarray:
    """The image through a random camera (module docstring).

    Args:
        rgb: (H, W, 3) uint8 RGB.
        rng: generator of the effects.
        p: probability of each effect, in [0, 1] (0 returns ``rgb`` unchanged).

    Returns:
        (H, W, 3) uint8 RGB (a new array unless ``p == 0``).

    Raises:
        ShapeError: ``rgb`` is not (H, W, 3) uint8.
        ConfigError: ``p`` outside [0, 1].
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ShapeError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if not 0.0 <= p <= 1.0:
        raise ConfigError(f"sensor effect probability must be in [0, 1], got {p!r}")
    if p == 0.0:
        return rgb
    on = rng.random(5) < p
    # draw every parameter always, so that one effect's switch does not shift the others
    stops = rng.uniform(-0.8, 0.6)
    gains = rng.uniform(0.8, 1.2, 3)
    sigma_blur = rng.uniform(0.4, 1.6)
    a, b = rng.uniform(0.0005, 0.01), rng.uniform(1e-5, 4e-4)
    quality = int(rng.integers(35, 91))
    img = rgb.astype(np.float32) / 255.0
    if on[0] or on[1]:
        lin = img ** 2.2
        if on[0]:
            lin = lin * np.float32(2.0 ** stops)
        if on[1]:
            lin = lin * (gains / gains.mean()).astype(np.float32)
        img = np.clip(lin, 0.0, 1.0) ** (1.0 / 2.2)
    if on[2]:
        img = cv2.GaussianBlur(img, (0, 0), sigma_blur)
    if on[3]:
        std = np.sqrt(a * np.clip(img, 0.0, 1.0) + b).astype(np.float32)
        img = img + std * rng.standard_normal(img.shape, dtype=np.float32)
    out = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if on[4]:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(out)
