"""Images in and out: OpenEXR for linear renders, tonemapped PNG for looking, and error metrics."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_path


def write_exr(path, img) -> Path:
    """Write (H, W, 3) linear RGB as a float32, ZIP-compressed EXR, atomically."""
    import OpenEXR
    img = np.ascontiguousarray(np.asarray(img, np.float32)[..., :3])
    with atomic_path(path) as tmp:
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, {"RGB": img}) as f:
            f.write(str(tmp))
    return Path(path)


def read_exr(path) -> np.ndarray:
    """(H, W, 3) float32 RGB of an EXR file."""
    import OpenEXR
    with OpenEXR.File(str(path)) as f:
        ch = f.channels()
        if "RGB" in ch:
            return np.asarray(ch["RGB"].pixels, np.float32)[..., :3]
        if "RGBA" in ch:
            return np.asarray(ch["RGBA"].pixels, np.float32)[..., :3]
        return np.stack([np.asarray(ch[c].pixels, np.float32) for c in "RGB"], -1)


def srgb(img, exposure: float = 0.0) -> np.ndarray:
    """(H, W, 3) uint8 sRGB of linear RGB scaled by 2^exposure, clipped."""
    x = np.clip(np.asarray(img, np.float64) * 2.0 ** exposure, 0, 1)
    x = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    return (x * 255 + 0.5).astype(np.uint8)


def write_png(path, img8) -> Path:
    from PIL import Image
    with atomic_path(path) as tmp:
        Image.fromarray(np.asarray(img8, np.uint8)).save(tmp, format="PNG")
    return Path(path)


def error_map(test, ref, scale: float | None = None) -> np.ndarray:
    """(H, W, 3) uint8 false-colour |test − ref| (mean over RGB), white = `scale`
    (default: the 99th percentile of the difference)."""
    d = np.abs(np.asarray(test, np.float64) - ref).mean(-1)
    scale = scale or max(float(np.percentile(d, 99)), 1e-12)
    t = np.clip(d / scale, 0, 1)[..., None]
    colour = np.concatenate([np.clip(3 * t, 0, 1), np.clip(3 * t - 1, 0, 1), np.clip(3 * t - 2, 0, 1)], -1)
    return (colour * 255 + 0.5).astype(np.uint8)


def metrics(test, ref) -> dict:
    """RMSE, PSNR (peak = max of ref) and mean HDR-FLIP of linear RGB images."""
    import flip_evaluator as flip
    test = np.asarray(test, np.float32)
    ref = np.asarray(ref, np.float32)
    rmse = float(np.sqrt(np.mean((test.astype(np.float64) - ref) ** 2)))
    peak = float(ref.max()) or 1.0
    psnr = float(20 * np.log10(peak / rmse)) if rmse > 0 else float("inf")
    _, mean_flip, _ = flip.evaluate(np.maximum(ref, 0), np.maximum(test, 0), "HDR", applyMagma=False)
    return {"rmse": rmse, "psnr_db": psnr, "flip": float(mean_flip)}
