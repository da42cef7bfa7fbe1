r"""Error report of a packed BTF against its raw data.

For each view v (subset s) with raw block ``A_v`` (H·W × Lt·3), decoded
layers ``L̂_s`` (H·W × C+1) and weights ``R_v`` (C+1 × Lt·3), the squared error
of the prefix of the first k components follows from Gram matrices without
forming any reconstruction:

.. math::

    \|A - L̂_{:k} R_{:k}\|^2 = \|A\|^2 - 2 \sum_{j \le k} X_{jj}
        + \sum_{i, j \le k} (L̂^\top L̂)_{ij} (R R^\top)_{ij},
    \qquad X = L̂^\top A R^\top .

PSNR uses the largest raw value as the peak: ``20 log10(peak / RMSE)``.
"""
from __future__ import annotations

import math

import numpy as np

from .rate import BYTES_FILL


def prefix_sq_errors(a: np.ndarray | None, lhat: np.ndarray | None, r: np.ndarray, gl: np.ndarray | None = None,
                     x: np.ndarray | None = None, a2: float | None = None):
    """(C+1,) squared errors of prefixes 0..C (0 = mean only) for one block.

    a: (N, M) raw; lhat: (N, C+1) decoded layers; r: (C+1, M) weights;
    gl: optional precomputed lhatᵀ lhat. A caller that accumulates the block in pieces
    passes ``x`` = lhatᵀ a rᵀ and ``a2`` = ‖a‖² (and gl) instead of a and lhat.
    """
    r = r.astype(np.float64)
    if x is None:
        a = a.astype(np.float64, copy=False)
        lhat = lhat.astype(np.float64, copy=False)
        x = lhat.T @ (a @ r.T)
        a2 = float(np.sum(a * a))
    gl = lhat.T @ lhat if gl is None else gl
    quad = gl * (r @ r.T)
    cum_cross = np.cumsum(np.diag(x))
    cum_quad = np.array([quad[: k + 1, : k + 1].sum() for k in range(len(r))])
    return np.maximum(a2 - 2 * cum_cross + cum_quad, 0.0)


def summarize(sq: np.ndarray, count: int, sum_sq: float, peak: float) -> list[dict]:
    """Prefix table: RMSE, relative RMSE (% of the raw RMS value) and PSNR (dB; None
    where the prefix is exact, since JSON has no infinity)."""
    rms = math.sqrt(sum_sq / count)
    rows = []
    for k, e in enumerate(sq):
        rmse = math.sqrt(e / count)
        rows.append({
            "components": k,
            "rmse": rmse,
            "rel_rmse_pct": 100.0 * rmse / rms if rms > 0 else 0.0,
            "psnr_db": 20 * math.log10(peak / rmse) if rmse > 0 and peak > 0 else None,   # None: exact
        })
    return rows


def format_db(psnr) -> str:
    """'31.07dB', or 'exact' for a PSNR stored as null."""
    return "  exact" if psnr is None else f"{psnr:>7.2f}dB"


def format_report(rep: dict) -> str:
    """Human-readable lines of a stored error report."""
    lines = [f"{'components':>10} {'RMSE':>11} {'rel. RMSE':>10} {'PSNR':>9}"]
    for row in rep["prefix"]:
        lines.append(f"{row['components']:>10} {row['rmse']:>11.3e} {row['rel_rmse_pct']:>9.2f}% "
                     f"{format_db(row['psnr_db'])}")
    b = rep["bytes"]
    lines.append(f"payload {b['payload'] / 1e6:.3f} MB (L {b['L'] / 1e6:.3f}, R {b['R'] / 1e6:.3f}, "
                 f"tables {b['tables'] / 1e6:.3f}); ratio {rep['ratio_float32']:.1f}:1 vs float32 raw, "
                 f"{rep['ratio_uint8']:.1f}:1 vs 8-bit raw")
    return "\n".join(lines)


def target_note(meta: dict, nbytes: int) -> str | None:
    """What a rate-controlled file (metadata `meta`, `nbytes` bytes) left of its target, or
    None: a byte target of which less than :data:`compress.rate.BYTES_FILL` is used while
    some subset holds all the components the rate control could give it (``encoder.rate.cap``:
    ``-C``, or the default the encoder raised), or a PSNR target that the error report does
    not reach, or an SNR target that ``encoder.rate.snr_db`` does not."""
    rate = (meta.get("encoder") or {}).get("rate")
    if not rate:
        return None
    cap = rate["cap"]
    ks = rate["subset_components"]
    full = sum(k >= cap for k in ks)
    limit = (f"{full} of {len(ks)} subsets hold all {cap} components -C allows; "
             "a higher -C lets the rate control use more")
    if rate.get("target_bytes") is not None:
        if nbytes >= BYTES_FILL * rate["target_bytes"] or not full:
            return None
        return f"--bytes {rate['target_bytes']}: {nbytes} bytes used, {limit}"
    if rate.get("target_snr") is not None:
        got, target, flag = rate.get("snr_db"), rate["target_snr"], "--snr"
    else:
        got, target, flag = meta["error_report"]["psnr_db"], rate["target_psnr"], "--psnr"
    if got is None or got >= target:
        return None
    return f"{flag} {target:g} not reached: {got:.2f} dB" + (f"; {limit}" if full else "")
