"""Frame rendering: warp the case's world texture through the camera, draw instruments and effects.

Per frame: one `cv2.warpAffine` of the world (stored RGBA: OpenCV's 4-channel warp is
faster than its 3-channel one), the optional tissue flap, the tools, smoke, blur, sensor noise
and the scope's vignette. All heavy work is cv2 on uint8 images.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from affordtissue.synth.anatomy import WORLD_W, fbm
from affordtissue.synth.scene import EventPlan, rot
from affordtissue.synth.tools import draw_tool

SMOKE = np.array([226, 223, 218], np.float32)
TEXTURE_SCALE = 0.75    # world texture px per world unit at the default frame width (zoom 0.62-0.92)
NOISE_BANK = 8                   # noise frames per level, drawn at random per frame
NOISE_LEVELS = (0.7, 1.0, 1.3)   # x sigma; events pick one


def noise_bank(rng: np.random.Generator, height: int, width: int, sigma: float = 4.0) -> dict:
    """Sensor-noise frames per amplitude level: {level: [(positive, negative) uint8 parts, ...]}.

    Adding the positive and subtracting the negative part (saturating uint8) is faster
    than a signed add; an event picks the level nearest its `plan.noise`.
    """
    bank = {}
    for level in NOISE_LEVELS:
        frames = []
        for _ in range(NOISE_BANK):
            z = np.round(sigma * level * rng.standard_normal((height, width, 3))).astype(np.int16)
            frames.append((np.clip(z, 0, 255).astype(np.uint8), np.clip(-z, 0, 255).astype(np.uint8)))
        bank[level] = frames
    return bank


def scope_gain(width: int, height: int, radius: float, exposure: float, white, rng) -> np.ndarray:
    """(H, W, 3) uint8 gain (255 = 1): light falloff towards the rim, black outside the circle."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    cx, cy = width / 2.0, height / 2.0
    r = np.hypot(xx + 0.5 - cx, yy + 0.5 - cy) / radius
    hot = np.hypot(xx + 0.5 - cx - rng.uniform(-0.15, 0.15) * width, yy + 0.5 - cy - rng.uniform(-0.15, 0.15) * height)
    light = 1.0 - 0.45 * r**2 - 0.1 * np.clip(hot / radius, 0, 1)
    edge = np.clip((1.0 - r) * radius / 1.5 + 0.5, 0, 1)  # ~1.5 px soft rim
    g = np.clip(light * edge * exposure, 0, 1)[..., None] * np.asarray(white, np.float32)
    return np.round(g * 255).astype(np.uint8)


def _blend(frame: np.ndarray, alpha: np.ndarray, x0: int, y0: int) -> None:
    """frame[roi] = frame[roi] * (1 - alpha) + SMOKE * alpha, in place; alpha (h, w) float32."""
    h, w = alpha.shape
    roi = frame[y0:y0 + h, x0:x0 + w]
    a = np.ascontiguousarray(alpha, np.float32)
    smoke = np.empty_like(roi)
    smoke[:] = SMOKE.astype(np.uint8)
    roi[:] = cv2.blendLinear(roi, smoke, 1.0 - a, a)


def _smoke_blob(frame, tex, centre, sigma, peak):
    """Local smoke: a Gaussian puff modulated by the turbulent texture `tex` (H, W)."""
    H, W = frame.shape[:2]
    r = 2.6 * sigma
    x0, x1 = int(max(centre[0] - r, 0)), int(min(centre[0] + r + 1, W))
    y0, y1 = int(max(centre[1] - r, 0)), int(min(centre[1] + r + 1, H))
    if x1 <= x0 or y1 <= y0 or peak <= 0:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
    g = np.exp(-((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * sigma**2))
    a = np.clip(peak * g * tex[y0:y1, x0:x1] * 1.25, 0, 0.97).astype(np.float32)
    _blend(frame, a, x0, y0)


def _smokeout(frame, tex, density, ref):
    """Smoke filling the view: the scene scattered (blurred) and veiled; at density 1 the veil's
    opacity is 0.97-0.99, so what shows through is below the sensor noise added afterwards."""
    sigma = 6.0 * ref * density
    if sigma > 0.5:
        cv2.GaussianBlur(frame, (0, 0), sigma, dst=frame)
    _blend(frame, np.clip(density * (0.97 + 0.02 * tex), 0, 0.99).astype(np.float32), 0, 0)


def _draw_flap(frame, world, M, flap, t, world_scale):
    """A fold of gallbladder lifted over the target: world texture pasted through a blob mask.

    M maps texture px to view px; the texture has `world_scale` px per world unit.
    """
    H, W = frame.shape[:2]
    beta = flap["beta"][t]
    if beta <= 0.02:
        return
    c, r = flap["centre"][t], flap["radius"][t]
    R = rot(flap["spin"] * beta)
    pts = c + (flap["shape"] @ R.T) * r
    x0, y0 = np.floor(pts.min(axis=0) - 6).astype(int)
    x1, y1 = np.ceil(pts.max(axis=0) + 8).astype(int)
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if x1 <= x0 or y1 <= y0:
        return
    A = R @ M[:, :2]
    Mf = np.concatenate([A, (c - A @ (flap["source"] * world_scale) - [x0, y0])[:, None]], axis=1)
    patch = cv2.warpAffine(world, Mf, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)[..., :3]
    local = np.round((pts - [x0, y0]) * 16).astype(np.int32)
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.fillPoly(mask, [local], 255, cv2.LINE_AA, shift=4)
    soft = cv2.GaussianBlur(mask, (0, 0), max(r / 5.0, 1.0)).astype(np.float32) / 255.0
    shadow = cv2.GaussianBlur(np.roll(mask, (4, 4), axis=(0, 1)), (0, 0), 3.0).astype(np.float32) / 255.0
    a = mask.astype(np.float32)[..., None] / 255.0
    roi = frame[y0:y1, x0:x1].astype(np.float32) * (1 - 0.6 * shadow[..., None])
    # A rounded fold nearer the light: brighter crown, darker rolled rim.
    shade = (0.72 + 0.4 * soft)[..., None]
    lit = patch.astype(np.float32) * shade
    out = roi * (1 - a) + lit * a
    frame[y0:y1, x0:x1] = np.clip(out, 0, 255).astype(np.uint8)


def world_scale(width: int) -> float:
    """Texture px per world unit for a frame this wide (TEXTURE_SCALE at the default 426 px; small
    test views get a small texture, so a 96 px frame does not alias a 1000 px world)."""
    return float(min(TEXTURE_SCALE, 1.2 * width / 426.0))


def world_rgba(rgb: np.ndarray, spec: np.ndarray, scale: float = 1.0, blur: float = 0.0) -> np.ndarray:
    """The world texture as the renderer reads it: RGB plus the specular layer, a pad channel,
    resized by `scale` (for a texture rendered larger than it is sampled), and the scope's base
    softness (Gaussian sigma, px of the result) applied once here instead of per frame."""
    out = cv2.cvtColor(cv2.add(rgb, cv2.cvtColor(spec, cv2.COLOR_GRAY2RGB)), cv2.COLOR_RGB2RGBA)
    if scale != 1.0:
        size = (max(int(round(rgb.shape[1] * scale)), 1), max(int(round(rgb.shape[0] * scale)), 1))
        out = cv2.resize(out, size, interpolation=cv2.INTER_AREA)
    if blur > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur)
    return out


def render_event(path: Path, world: np.ndarray, plan: EventPlan, width: int, height: int, fps: float,
                 noise: list, rng: np.random.Generator, scale: float | None = None) -> None:
    """Write the event's video (mp4v) frame by frame.

    world: `world_rgba(...)`, `scale` texture px per world unit (None: read from its width).
    """
    if scale is None:
        scale = world.shape[1] / WORLD_W
    if abs(world.shape[1] - WORLD_W * scale) > 2:
        raise ValueError(f"world texture {world.shape[1]} px wide does not match scale {scale} "
                         f"({WORLD_W * scale:.0f} px expected)")
    cam = plan.camera
    n = len(cam.M)
    gain = scope_gain(width, height, cam.radius, plan.exposure, plan.white, rng)
    smoke = (plan.haze is not None or plan.puff is not None or plan.occluder == "smoke"
             or plan.smokeout is not None)
    if smoke:
        pad = max(width, height) // 2
        tex = fbm(rng, height + 2 * pad, width + 2 * pad, [(48, 0.6), (16, 0.3), (6, 0.15)])
        tex = np.clip(0.6 + 0.35 * tex, 0.15, 1.0).astype(np.float32)
        drift = np.cumsum(rng.normal(0, 0.6, (n, 2)) + [0.25, -0.6], axis=0)
        drift = np.mod(drift, 2 * pad).astype(int)
    bank = noise[min(noise, key=lambda lv: abs(lv - plan.noise))]
    noise_idx = rng.integers(0, len(bank), n)
    acting = plan.acting
    ref = width / 426.0
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"cv2.VideoWriter could not open {path} (mp4v, {width}x{height} @ {fps} fps)")
    try:
        for t in range(n):
            M = cam.M[t].copy()
            M[:, :2] /= scale    # world units -> texture px
            frame = cv2.cvtColor(cv2.warpAffine(world, M, (width, height), flags=cv2.INTER_LINEAR,
                                                borderMode=cv2.BORDER_REFLECT_101), cv2.COLOR_RGBA2RGB)
            if plan.occluder == "flap":
                _draw_flap(frame, world, M, plan.occl, t, scale)
            for tp in plan.tools:
                draw_tool(frame, tp.kind, tp.tip[t], tp.entry[t], tp.opening[t], tp.scale[t])
            if smoke:
                oy, ox = drift[t]
                tx = tex[oy:oy + height, ox:ox + width]
                if plan.haze is not None and plan.haze[t] > 0.01:
                    _blend(frame, np.clip(plan.haze[t] * tx, 0, 1), 0, 0)
                if plan.puff is not None and plan.puff[t] > 0.01:
                    tip = acting.tip[t]
                    _smoke_blob(frame, tx, tip + [0, -6 * ref * plan.puff[t]], 9 * ref + 10 * ref * plan.puff[t],
                                plan.puff[t])
                if plan.occluder == "smoke":
                    b = plan.occl["beta"][t]
                    if b > 0.01:
                        r = np.linalg.norm(plan.track[t] - plan.track[t].mean(axis=0), axis=1).max()
                        _smoke_blob(frame, np.maximum(tx, 0.75), cam.target_view[t], 1.3 * r + 9 * ref, 0.95 * b)
                if plan.smokeout is not None and plan.smokeout[t] > 0.01:
                    _smokeout(frame, tx, float(plan.smokeout[t]), ref)
            if plan.blur[t] > 0.25:    # extra blur (motion, defocus) on top of the world's base blur
                k = 2 * int(np.ceil(2 * plan.blur[t])) + 1   # +-2 sigma is plenty at these sigmas
                cv2.GaussianBlur(frame, (k, k), float(plan.blur[t]), dst=frame)
            pos, neg = bank[noise_idx[t]]
            cv2.subtract(cv2.add(frame, pos, dst=frame), neg, dst=frame)
            cv2.multiply(frame, gain, dst=frame, scale=1.0 / 255.0)
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
