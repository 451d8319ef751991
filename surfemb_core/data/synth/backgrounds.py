"""Procedural background textures and 2D clutter (no image files needed).

A background is one of: multi-octave value noise, a linear or radial gradient, stripes, a
rotated checkerboard, or flat colour; with probability 1/2 a second texture is blended in
through a noise mask; then random filled and outlined shapes (circles, ellipses, rectangles,
polygons, lines) are drawn with OpenCV as clutter, and brightness/contrast are jittered.
Everything is drawn from the caller's generator, so a background is reproducible.
"""

from __future__ import annotations

import cv2
import numpy as np

from surfemb_core.data.synth.scene_sampler import hsv_to_rgb

KINDS = ("noise", "gradient", "stripes", "checker", "flat")
#: further kinds with ``SynthConfig.extra_backgrounds``: wood grain (rings warped by noise),
#: tiles with grout lines, soft colour blobs (out-of-focus photographs), woven fabric
EXTRA_KINDS = ("wood", "tiles", "blobs", "weave")


def _color(rng: np.random.Generator) -> np.ndarray:
    return hsv_to_rgb(rng.uniform(), rng.uniform(0.0, 1.0), rng.uniform(0.05, 1.0))


def _coords(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Coordinate along a random direction, (h, w) float32 pixels."""
    a = rng.uniform(0.0, np.pi)
    x = np.arange(w, dtype=np.float32)[None, :]
    y = np.arange(h, dtype=np.float32)[:, None]
    return np.float32(np.cos(a)) * x + np.float32(np.sin(a)) * y


def value_noise(rng: np.random.Generator, h: int, w: int, channels: int = 3,
                octaves: int = 4) -> np.ndarray:
    """Multi-octave value noise in [0, 1], (h, w, channels) float32."""
    out = np.zeros((h, w, channels), np.float32)
    base = rng.uniform(2.0, 12.0)
    total = 0.0
    for o in range(octaves):
        cells = base * 2.0**o
        gh = max(2, int(round(cells * h / max(h, w))))
        gw = max(2, int(round(cells * w / max(h, w))))
        grid = rng.random((gh, gw, channels), dtype=np.float32)
        up = cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        if channels == 1:
            up = up[..., None]
        amp = 0.5**o
        out += amp * up
        total += amp
    return np.clip(out / total, 0.0, 1.0)


def _two_colors(rng: np.random.Generator, t: np.ndarray) -> np.ndarray:
    """Blend two random colours by t (h, w) in [0, 1] -> (h, w, 3) float32."""
    c0, c1 = _color(rng).astype(np.float32), _color(rng).astype(np.float32)
    return c0 + (c1 - c0) * t[..., None]


def texture(rng: np.random.Generator, h: int, w: int, kind: str | None = None,
            kinds: tuple[str, ...] = KINDS) -> np.ndarray:
    """One procedural texture, (h, w, 3) float32 RGB in [0, 1] (``kind`` None: one of
    ``kinds`` at random)."""
    kind = kind or kinds[int(rng.integers(len(kinds)))]
    if kind == "noise":
        if rng.random() < 0.5:
            return value_noise(rng, h, w, 3)
        return _two_colors(rng, value_noise(rng, h, w, 1)[..., 0])
    if kind == "gradient":
        if rng.random() < 0.5:
            t = _coords(h, w, rng)
        else:
            cy, cx = rng.uniform(0, h), rng.uniform(0, w)
            y, x = np.ogrid[:h, :w]
            t = np.sqrt((x - cx) ** 2 + (y - cy) ** 2).astype(np.float32)
        t = (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
        return _two_colors(rng, t)
    if kind == "stripes":
        period = rng.uniform(6.0, 120.0)
        s = np.sin(_coords(h, w, rng) * np.float32(2 * np.pi / period))
        t = (s > 0).astype(np.float32) if rng.random() < 0.5 else 0.5 + 0.5 * s
        return _two_colors(rng, t)
    if kind == "checker":
        period = rng.uniform(8.0, 120.0)
        u = np.floor(_coords(h, w, rng) / period)
        v = np.floor(_coords(h, w, rng) / period)
        return _two_colors(rng, ((u + v) % 2).astype(np.float32))
    if kind == "flat":
        return np.broadcast_to(_color(rng).astype(np.float32), (h, w, 3)).copy()
    if kind == "wood":
        warp = value_noise(rng, h, w, 1, octaves=3)[..., 0]
        period = rng.uniform(4.0, 30.0)
        t = _coords(h, w, rng) / np.float32(period) + np.float32(rng.uniform(2, 8)) * warp
        ring = (0.5 + 0.5 * np.sin(2 * np.pi * t)).astype(np.float32) ** 3
        base = hsv_to_rgb(rng.uniform(0.03, 0.12), rng.uniform(0.3, 0.8), rng.uniform(0.3, 0.9))
        dark = base * rng.uniform(0.4, 0.8)
        fine = 0.9 + 0.1 * value_noise(rng, h, w, 1, octaves=4)
        return ((base + (dark - base) * ring[..., None]) * fine).astype(np.float32)
    if kind == "tiles":
        period = rng.uniform(16.0, 120.0)
        grout = rng.uniform(0.04, 0.12)
        u = _coords(h, w, rng) / np.float32(period)
        v = _coords(h, w, rng) / np.float32(period)
        line = (np.minimum(u % 1.0, v % 1.0) < grout).astype(np.float32)
        cell = (np.floor(u) * 7.0 + np.floor(v) * 13.0) % 5.0 / 5.0
        c0, c1, cg = (_color(rng).astype(np.float32) for _ in range(3))
        tiles = c0 + (c1 - c0) * (0.3 * cell.astype(np.float32))[..., None]
        return tiles * (1.0 - line[..., None]) + cg * line[..., None]
    if kind == "blobs":
        img = np.broadcast_to(_color(rng).astype(np.float32), (h, w, 3)).copy()
        for _ in range(int(rng.integers(4, 16))):
            cy, cx = rng.uniform(0, h), rng.uniform(0, w)
            r = rng.uniform(0.05, 0.4) * max(h, w)
            y, x = np.ogrid[:h, :w]
            m = np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * r * r)).astype(np.float32)
            img = img * (1.0 - m[..., None]) + _color(rng).astype(np.float32) * m[..., None]
        return img
    if kind == "weave":
        period = rng.uniform(3.0, 14.0)
        u = _coords(h, w, rng) * np.float32(2 * np.pi / period)
        v = _coords(h, w, rng) * np.float32(2 * np.pi / period)
        t = 0.5 + 0.25 * (np.sin(u) * np.sign(np.sin(v / 2)) + np.sin(v) *
                          np.sign(np.cos(u / 2)))
        return _two_colors(rng, np.clip(t, 0.0, 1.0).astype(np.float32))
    raise ValueError(f"unknown texture kind {kind!r}")


def draw_clutter(rng: np.random.Generator, img: np.ndarray, n: int) -> None:
    """Draw n random OpenCV shapes into img (h, w, 3) uint8, in place."""
    h, w = img.shape[:2]
    s = max(h, w)
    for _ in range(n):
        color = tuple(int(c) for c in (_color(rng) * 255.0).round())
        kind = int(rng.integers(5))
        thick = -1 if rng.random() < 0.6 else int(rng.integers(1, 8))
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        if kind == 0:
            cv2.circle(img, (cx, cy), int(rng.uniform(0.01, 0.15) * s), color, thick, cv2.LINE_AA)
        elif kind == 1:
            axes = (int(rng.uniform(0.01, 0.2) * s), int(rng.uniform(0.01, 0.1) * s))
            cv2.ellipse(img, (cx, cy), axes, float(rng.uniform(0, 180)), 0.0, 360.0, color,
                        thick, cv2.LINE_AA)
        elif kind == 2:
            dx, dy = int(rng.uniform(0.02, 0.3) * s), int(rng.uniform(0.02, 0.3) * s)
            cv2.rectangle(img, (cx, cy), (cx + dx, cy + dy), color, thick, cv2.LINE_AA)
        elif kind == 3:
            k = int(rng.integers(3, 8))
            r = rng.uniform(0.02, 0.2) * s
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            rad = r * rng.uniform(0.4, 1.0, k)
            pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1)
            pts = pts.round().astype(np.int32)
            if thick < 0:
                cv2.fillPoly(img, [pts], color, cv2.LINE_AA)
            else:
                cv2.polylines(img, [pts], True, color, thick, cv2.LINE_AA)
        else:
            x2, y2 = int(rng.integers(0, w)), int(rng.integers(0, h))
            cv2.line(img, (cx, cy), (x2, y2), color, int(rng.integers(1, 10)), cv2.LINE_AA)


def random_background(rng: np.random.Generator, h: int, w: int,
                      kinds: tuple[str, ...] = KINDS) -> np.ndarray:
    """A random procedural background with clutter, (h, w, 3) uint8 RGB.

    Textures (of ``kinds``; ``KINDS + EXTRA_KINDS`` for more variety) are computed at half
    resolution and upsampled (bilinear); clutter is drawn at full resolution.
    """
    hs, ws = max(2, h // 2), max(2, w // 2)
    img = texture(rng, hs, ws, kinds=kinds)
    if rng.random() < 0.5:
        other = texture(rng, hs, ws, kinds=kinds)
        m = value_noise(rng, hs, ws, 1, octaves=2)
        if rng.random() < 0.5:
            m = (m > 0.5).astype(np.float32)
        img = img * (1.0 - m) + other * m
    contrast = np.float32(rng.uniform(0.6, 1.2))
    bright = np.float32(rng.uniform(-0.15, 0.15))
    img = (img - 0.5) * contrast + (0.5 + bright)
    small = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    out = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    n_clutter = int(rng.integers(0, 25)) if rng.random() < 0.8 else 0
    draw_clutter(rng, out, n_clutter)
    if rng.random() < 0.3:
        k = int(rng.integers(1, 3)) * 2 + 1
        out = cv2.GaussianBlur(out, (k, k), 0)
    return np.ascontiguousarray(out)
