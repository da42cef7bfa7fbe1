r"""Rate–distortion control: the configuration of a packed file for a byte or PSNR target.

Given the PCA of every subset s to C_max components (texel means m_s, L-parts
U Σ with column energies σ²_sj, weights V_sᵀ) and the energy E_s = ‖A_s − m_s 1ᵀ‖²
of its centred data, a configuration is a layer step Δ (value units, one for the
whole file: equal quantization noise in every layer's share of the decoded values is what
minimises the squared error for a given entropy) and a component count k_s per subset. Its squared error
and size are predicted without reading the data again:

.. math::

    \mathrm{SSE} \approx \sum_s \Big[E_s - \sum_{j \le k_s} σ^2_{sj}
        + \sum_{j \le k_s} \tfrac{Δ_{sj}^2}{12} N \|R_{sj}\|^2
        + \sum_{j \le k_s} σ^2_{sj} \sum_{v} n_v \tfrac{δ_{sjv}^2}{12}\Big],
    \qquad
    \mathrm{bytes} \approx \sum_{s, j \le k_s} \big(N\,H_{sj}(Δ) + n\,H^R_{sj}\big)/8 + \text{tables},

with N texels, Δ_sj the layer's actual step (Δ / √columns for the mean, Δ for the
components, :func:`layer_steps`; coarser where 2^bits levels of it do not span the layer),
‖R_s0‖² = columns, ‖R_sj‖² = 1, δ_sjv the R step of view v
(R_SCALE · Δ / σ_sj, coarser where 255 levels do not span the slice), H the order-0
entropies (bits per value) of the quantized layer (the smaller of its values' and its 5/3
wavelet coefficients', :mod:`mi_btf.wavelet`, as the file stores the layer) and weights,
which deflate reaches closely. Component j of subset s is kept where its gain per byte is
at least λ; λ is bisected for the target, for every Δ of a quarter-octave grid, and the
best Δ is kept (:func:`plan`). The encoder then codes the
file and corrects the byte target by what the entropy estimate missed
(:func:`compress.encoder.compress_job`).

Weighting ``views`` (a byte target only) minimises instead the squared error a render sees,
where a view direction v covers a share of a surface's pixels proportional to cos θ_v (the
measured directions have about equal solid angles): subset s counts with weight
w_s = mean over its views of cos θ_v / mean over all views of cos θ_v in SSE and gains, and
its layers are quantized with the step Δ / √w_s (equal weighted noise in every layer).

An SNR target (``--snr``, and the default of ``mi-btf compress``) bounds instead the error a
file adds beyond the raw's recorded noise energy N (of which, for white noise, a file of k_s
components per subset reproduces F, :func:`fitted_noise`), which for white noise is the
error against the raw's noise-free values:
SNR = 10 log10((S − N) / (SSE − N + 2F)) (:func:`snr_of`); components are then ranked by
their gain less the noise they would reproduce (:func:`noise_penalties`).
"""
from __future__ import annotations

import math

import numpy as np

from .quantize import quantize_r, quantize_step

WEIGHTINGS = ("values", "views")      #: every measured value counts alike, or each view by cos θ_view (module doc)

DEFAULT_SNR = 22.0               #: dB: ``mi-btf compress``'s target without -C, --bytes, --psnr or --snr (docs/format.md §3.8)
R_SCALE = 5.0                    #: R step = R_SCALE · Δ / σ_j (measured on cloth and stone: 5 beats 1, 2, 4, 8 and 63 fixed levels)
STREAM_OVERHEAD = 24             #: bytes a zlib stream adds (header, checksum, block headers), about
STEPS_PER_OCTAVE = 4
WAVELET_LEVELS = 3               #: 5/3 levels a layer is stored with where they help (measured: 3 within 0.1 % of 4)


def r_steps(sigma2: np.ndarray, step: float) -> np.ndarray:
    """(1 + K,) R step of each component for layer step `step`: R_SCALE · step / σ_j (an R
    entry multiplies a column of norm σ_j, an L value a unit row, so at R_SCALE = 1 both add
    the same error; the measured optimum of R_SCALE is 5). The mean's R = 1 is exact."""
    return R_SCALE * step / np.sqrt(np.maximum(sigma2, 1e-300))


def layer_steps(step: float, cols: int, n_layers: int) -> np.ndarray:
    """(n_layers,) quantization step of each layer of a subset at layer step Δ = `step`: Δ for
    the components, whose weights have unit norm, and Δ / √cols for the mean, whose weight 1
    multiplies all `cols` values of the subset's rows (views · Lt · 3), so that every layer adds
    the same squared error per texel to the decoded values."""
    out = np.full(n_layers, float(step))
    out[0] = step / math.sqrt(cols)
    return out


def _known_weighting(weighting: str) -> str:
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting must be one of {WEIGHTINGS}, not {weighting!r}")
    return weighting


def check_weighting(weighting: str, target_bytes, target_snr=None) -> str:
    """`weighting` if it is one of :data:`WEIGHTINGS` and, unless ``values``, comes with a
    byte or SNR target; else ValueError."""
    if _known_weighting(weighting) != "values" and target_bytes is None and target_snr is None:
        raise ValueError(f"--weight {weighting} applies to a byte or SNR target (--bytes, --snr)")
    return weighting


def subset_weights(weighting: str, view_dirs, groups) -> np.ndarray:
    """(S,) weight w_s of each subset (its views' indices in `groups`) for `weighting`
    (:data:`WEIGHTINGS`): 1 for ``values``; for ``views`` the mean cos θ_view of the subset
    over the mean over all (V, 3) `view_dirs`, so that Σ_s |s| w_s = V."""
    if _known_weighting(weighting) == "values":
        return np.ones(len(groups))
    cz = np.clip(np.asarray(view_dirs, np.float64)[:, 2], 1e-3, 1.0)
    return np.array([cz[g].mean() for g in groups]) / cz.mean()


#: _row_stats counts values in a table of n · (max − min + 1) bins up to this many, else sorts
COUNT_BINS = 1 << 22


def _row_stats(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(entropy in bits per value (n,), distinct values (n,)) of each row of the integers
    q (n, m), m > 0: from one table of counts per row where the rows' value range is
    narrow (at most COUNT_BINS bins in all; the 8-bit layers and their wavelet bands), else
    from the runs of its sorted values (no table as wide as the values)."""
    n, m = q.shape
    lo, hi = int(q.min()), int(q.max())
    if n * (hi - lo + 1) <= COUNT_BINS:
        width = hi - lo + 1
        counts = np.bincount(((q - lo).astype(np.int64) + np.arange(n)[:, None] * width).ravel(),
                             minlength=n * width).reshape(n, width)
        p = counts / m
        return -(p * np.log2(np.where(counts > 0, p, 1.0))).sum(axis=1), (counts > 0).sum(axis=1)
    s = np.sort(q, axis=1)
    starts = np.ones(s.shape, bool)
    starts[:, 1:] = s[:, 1:] != s[:, :-1]
    at = np.flatnonzero(starts)
    p = np.diff(np.append(at, n * m)) / m                  # each run's share of its row
    row = at // m
    return -np.bincount(row, weights=p * np.log2(p), minlength=n), np.bincount(row, minlength=n)


def entropy_rows(q: np.ndarray) -> np.ndarray:
    """(n,) order-0 entropy of each row of the integers q (n, m), in bits per value:
    H = −Σ_x p_x log₂ p_x with p_x the share of value x in the row."""
    q = np.asarray(q).reshape(len(q), -1)
    return _row_stats(q)[0] if q.shape[1] else np.zeros(len(q))


def entropy_bits(q: np.ndarray) -> float:
    """Order-0 entropy of the integers q, in bits per value."""
    return float(entropy_rows(np.reshape(q, (1, -1)))[0])


def band_rows_bits(q: np.ndarray) -> np.ndarray:
    """(n,) bits of each row of the integers q (n, m) under one order-0 code per row:
    m·H plus Miller and Madow's (d − 1) / (2 ln 2) for the d distinct values, which the
    plug-in entropy of a small band leaves out."""
    q = np.asarray(q).reshape(len(q), -1)
    if q.shape[1] == 0:
        return np.zeros(len(q))
    h, distinct = _row_stats(q)
    return h * q.shape[1] + (distinct - 1) / (2 * math.log(2))


def band_bits(q: np.ndarray) -> float:
    """Bits of the integers q under one order-0 code (:func:`band_rows_bits`)."""
    return float(band_rows_bits(np.reshape(q, (1, -1)))[0])


def layer_bits(q: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(n, 2) bits per value of each of the n quantized layers q (n, H·W) of one subset
    stored plain (column 0) and as WAVELET_LEVELS levels of 5/3 coefficients (column 1,
    :mod:`mi_btf.wavelet`, each band one code), by :func:`band_rows_bits`."""
    from mi_btf import wavelet
    q = np.asarray(q).reshape(len(q), *shape)
    z = wavelet.zigzag(wavelet.forward(q, WAVELET_LEVELS), np.int64)
    bands = wavelet.bands(*shape, WAVELET_LEVELS)
    n = shape[0] * shape[1]
    coded = sum(band_rows_bits(z[:, r, c]) for r, c in bands)
    return np.stack([band_rows_bits(q), coded], axis=1) / n


def layer_levels(L: np.ndarray) -> list[int]:
    """(C+1,) wavelet levels for the coder to try on each layer L[k] (C+1, S, H, W):
    WAVELET_LEVELS each (:func:`mi_btf.packed.code_tensors` keeps the smaller stream, and
    the plain one where a coefficient would reach the guard)."""
    return [WAVELET_LEVELS] * len(L)


class Subset:
    """The rate-control view of one subset: its layers and weights as the encoder would
    store them, with their costs and gains."""

    def __init__(self, views, mean, us, vt, energy, lt: int, bits: int, weight: float = 1.0,
                 shape: tuple[int, int] | None = None):
        self.energy, self.bits, self.weight = float(energy), bits, float(weight)
        self.layers = np.vstack([mean[None], np.asarray(us).T]).astype(np.float64)      # (1 + K, N)
        self.sigma2 = np.concatenate([[0.0], (self.layers[1:] ** 2).sum(axis=1)])
        n, cols = self.layers.shape[1], vt.shape[1]
        self.rmat = np.vstack([np.ones((1, cols)), vt]).reshape(len(vt) + 1, len(views), lt * 3)
        self.r_norm2 = np.concatenate([[cols], np.ones(len(vt))])
        self.n = n
        self.shape = (1, n) if shape is None else tuple(shape)      #: (H, W) of a layer
        self._memo = {}

    @property
    def step_scale(self) -> float:
        """Its layer step over the file's Δ: 1 / √weight."""
        return 1.0 / math.sqrt(self.weight)

    def at_step(self, step: float, wavelet: bool = True):
        """(bytes (1 + K,), noise (1 + K,)) of each layer and its weights at layer step `step`;
        a layer's bytes are the fewer of plain and 5/3 coefficients (`wavelet`), else plain.
        Remembered per (step, wavelet): rate control asks for the same steps again."""
        key = (step, wavelet)
        if key in self._memo:
            return self._memo[key]
        q, rng = quantize_step(self.layers, layer_steps(step, self.r_norm2[0], len(self.layers)), self.bits)
        qmax = (1 << self.bits) - 1
        actual = rng[:, 1].astype(np.float64) / qmax
        if wavelet:
            lbytes = layer_bits(q, self.shape).min(axis=1) * self.n / 8
        else:
            lbytes = entropy_rows(q) * self.n / 8
        rq, rr = quantize_r(self.rmat, step=r_steps(self.sigma2, step))
        rbytes = entropy_rows(rq) * rq[0].size / 8
        delta = rr[..., 1].astype(np.float64) / 255.0                          # (1 + K, views)
        r_noise = self.sigma2 * self.rmat.shape[2] * (delta ** 2).sum(axis=1) / 12
        noise = actual ** 2 / 12 * self.n * self.r_norm2 + r_noise
        self._memo[key] = (lbytes + rbytes, noise)
        return self._memo[key]


BYTES_FILL = 0.99              #: the share of a byte target a file that stops the planning fills (less: planned again)
PSNR_MARGIN = 0.1              #: dB a PSNR target is planned above, for what the prediction misses


def _padded(rows, fill: float) -> np.ndarray:
    """(len(rows), longest row) float64 array of the 1-D `rows`, padded with `fill`."""
    out = np.full((len(rows), max(len(r) for r in rows)), fill)
    for i, r in enumerate(rows):
        out[i, :len(r)] = r
    return out


def _scan(steps, wavelet, subsets, quality, fixed_bytes, target_bytes, target_psnr, penalties=None):
    """The best (key, Δ, (λ, ks, bytes, dB, weighted SSE)) over the layer steps `steps` (Δ) for the
    target, λ bisected at each; None where nothing fits. quality(sse, ks): the dB a weighted
    SSE at k_s components gives, which `target_psnr` bounds (a PSNR or an SNR, :func:`plan`).
    penalties: per subset, (1 + K,) what each component costs the error against the
    noise-free values besides its gain (:func:`noise_penalties`); with them, a component is
    kept only where its gain exceeds it (λ ≥ 0). wavelet: layer costs with 5/3 coefficients
    where they are smaller (:meth:`Subset.at_step`)."""
    best = None
    for step in steps:
        costs, noises = zip(*(s.at_step(step * s.step_scale, wavelet) for s in subsets))
        gains = [s.weight * (s.sigma2 - nz) for s, nz in zip(subsets, noises)]
        if penalties is not None:
            gains = [g - pen[:len(g)] for g, pen in zip(gains, penalties)]
        ratios = np.concatenate([g[1:] / np.maximum(c[1:], 1e-9) for g, c in zip(gains, costs)])
        lo = -1.0 if penalties is None else 0.0
        hi = float(ratios.max(initial=0.0)) + 1.0                 # λ = lo keeps every component, hi none
        # (S, 1 + K_max) tables, padded: a missing component has gain −∞ and is never kept;
        # cumulative sums give each subset's bytes and SSE at k_s components in one gather
        cost, gain = _padded(costs, 1.0), _padded(gains, -np.inf)
        cum_bytes = np.cumsum(_padded(costs, 0.0), axis=1)
        cum_kept = np.cumsum(_padded([s.sigma2 for s in subsets], 0.0) - _padded(noises, 0.0), axis=1)
        weight = np.array([s.weight for s in subsets])
        energy = weight * np.array([s.energy for s in subsets])
        rows = np.arange(len(subsets))

        def at(lam):
            """k_s: as many leading components as the subset has components whose gain per
            byte is at least λ (the mean is always kept); the predicted bytes, dB and SSE."""
            ks = (gain[:, 1:] >= lam * cost[:, 1:]).sum(axis=1)
            nbytes = cum_bytes[rows, ks].sum() + STREAM_OVERHEAD * 2 * (int(ks.max()) + 1)
            sse = max(float((energy - weight * cum_kept[rows, ks]).sum()), 0.0)
            return [int(k) for k in ks], float(nbytes) + fixed_bytes, quality(sse, ks), sse

        def fits(r):
            return r[1] <= target_bytes if target_bytes is not None else r[2] >= target_psnr
        if not fits(at(lo)) and target_psnr is not None:
            cand = (lo, *at(lo))                                   # the target is out of reach: all components
        elif not fits(at(hi)) and target_bytes is not None:
            continue                                               # even the means do not fit at this step
        else:
            # bisection: fits(at(hi)) for bytes targets; fits(at(lo)) for PSNR targets
            for _ in range(40):
                mid = (lo + hi) / 2
                if fits(at(mid)) == (target_bytes is not None):
                    hi = mid
                else:
                    lo = mid
            lam = hi if target_bytes is not None else lo
            cand = (lam, *at(lam))
        if target_bytes is not None:
            key = -cand[3]                                         # the best PSNR within the bytes
        elif fits(cand[1:]):
            key = (0, cand[2], -cand[3])                           # the fewest bytes that reach the PSNR
        else:
            key = (1, -cand[3], cand[2])                           # out of reach: the best PSNR there is
        if best is None or (key < best[0]):
            best = (key, step, cand)
    return best


def psnr_of(sse: float, count: int, peak: float) -> float:
    """20 log10(peak / √(sse / count)) dB; ∞ for an exact file."""
    return 20 * math.log10(peak / math.sqrt(sse / count)) if sse > 0 and peak > 0 else math.inf


def fitted_noise(noise, n: int, cols, ks) -> float:
    r"""The share of a raw's noise that a file with k_s components per subset reproduces:

    .. math::  F = \sum_s N_s \, \frac{n + k_s (n + m_s - k_s)}{n\, m_s},

    N_s the subset's (weighted) noise energy, n its texels, m_s its columns: white noise puts
    the same energy in every direction of the n m_s values, and the file's subset (its mean,
    a multiple of one fixed column, and a rank-k_s part) spans n + k_s (n + m_s − k_s) of them.
    0 without noise."""
    noise = np.asarray(noise, np.float64)
    if not noise.any():
        return 0.0
    ks, cols = np.asarray(ks, np.float64), np.asarray(cols, np.float64)
    return float((noise * (n + ks * (n + cols - ks)) / (n * cols)).sum())


def noise_penalties(noise, n: int, cols, k_max) -> list[np.ndarray]:
    """Per subset, (1 + K_s,) 2 × the noise component j of the subset reproduces
    (:func:`fitted_noise`: N_s (n + m_s − 2j + 1) / (n m_s) for j ≥ 1): its gain against the
    raw counts that noise as signal, and against the noise-free values it is error instead."""
    j = [np.arange(k + 1, dtype=np.float64) for k in k_max]
    return [2 * nz * np.where(jj == 0, 0.0, n + m - 2 * jj + 1) / (n * m) for nz, m, jj in zip(noise, cols, j)]


def subset_snr(subsets: list[Subset], sse: float, signal: float, noise, ks) -> float:
    """:func:`snr_of` of a file of k_s components per subset (their texels and columns from
    `subsets`), with each subset's weighted `noise` energy N_s ((S,), or 0)."""
    noise = np.broadcast_to(np.asarray(noise, np.float64), (len(subsets),))
    fitted = fitted_noise(noise, subsets[0].n, [s.r_norm2[0] for s in subsets], ks)
    return snr_of(sse, signal, float(noise.sum()), fitted)


def snr_of(sse: float, signal: float, noise: float = 0.0, fitted: float = 0.0) -> float:
    r"""The file's signal-to-error ratio beyond the raw's own noise, in dB (for white noise,
    against the raw's noise-free values):

    .. math::  \mathrm{SNR} = 10 \log_{10} \frac{S - N}{\mathrm{SSE} - N + 2F},

    SSE the (weighted) squared error against the raw, S the raw's Σ w x², N its own noise
    energy Σ w E[n²] and F the part of white noise the file reproduces (:func:`fitted_noise`):
    against the noise-free values the error is SSE less the noise the file leaves out (N − F)
    plus the noise it keeps (F). Noise correlated across lights (``mi-btf synth``'s) is
    reproduced more than F, and the figure overstates the fidelity to the noise-free values
    (docs/format.md §3.8). With N = 0, 10 log10(S / SSE); ∞ for an exact file."""
    err = sse - noise + 2 * fitted
    return 10 * math.log10((signal - noise) / err) if err > 0 and signal > noise else math.inf


def plan(subsets: list[Subset], count: int, peak: float, fixed_bytes: int, target_bytes: int | None = None,
         target_psnr: float | None = None, target_snr: float | None = None, signal: float = 0.0,
         noise=0.0) -> dict:
    """The step Δ and counts k_s for a target: at most `target_bytes` (best predicted PSNR),
    at least `target_psnr` dB, or at least `target_snr` dB of :func:`snr_of` with the
    raw's weighted `signal` Σ w x² and each subset's weighted `noise` energy N_s ((S,), or 0)
    (fewest predicted bytes). count:
    values in the BTF; peak: its largest value; fixed_bytes: the file's bytes besides layers
    and weights. Each subset's SSE counts with its `weight`, and its layers take the step
    Δ / √weight.

    The quarter-octave grid of Δ is scanned with plain layer costs first, then, with the 5/3
    wavelet's where it is cheaper, the octave either side of the best Δ found.

    Returns {"step", "steps", "lambda", "ks", "bytes", "psnr", "snr"} (Δ, each subset's layer
    step, predicted bytes, PSNR and SNR (None without a `signal`), both of the weighted SSE)."""
    if sum(t is not None for t in (target_bytes, target_psnr, target_snr)) != 1:
        raise ValueError("give exactly one of target_bytes, target_psnr and target_snr")
    if target_snr is not None and not signal > 0:
        raise ValueError("an SNR target needs the raw's signal energy")
    noise = np.broadcast_to(np.asarray(noise, np.float64), (len(subsets),))
    if target_snr is not None:
        quality = lambda sse, ks: subset_snr(subsets, sse, signal, noise, ks)   # noqa: E731
        target_db = target_snr + PSNR_MARGIN
    else:
        quality = lambda sse, ks: psnr_of(sse, count, peak)               # noqa: E731
        target_db = None if target_psnr is None else target_psnr + PSNR_MARGIN
    spread = max(float(np.abs(s.layers).max()) for s in subsets) or 1.0
    steps = [spread * 2.0 ** (-i / STEPS_PER_OCTAVE) for i in range(4 * STEPS_PER_OCTAVE, 16 * STEPS_PER_OCTAVE + 1)]
    args = (subsets, quality, fixed_bytes, target_bytes, target_db)
    pens = (noise_penalties(noise, subsets[0].n, [s.r_norm2[0] for s in subsets],
                            [len(s.sigma2) - 1 for s in subsets])
            if target_snr is not None and noise.any() else None)
    best = _scan(steps, False, *args, penalties=pens)    # plain costs: cheap, to find the octave
    if best is not None:
        i = steps.index(best[1])
        steps = steps[max(i - STEPS_PER_OCTAVE, 0):i + STEPS_PER_OCTAVE + 1]
    best = _scan(steps, True, *args, penalties=pens) or best
    if best is None:
        raise ValueError(f"no configuration fits in {target_bytes} bytes: the mean layers alone need more")
    _, step, (lam, ks, nbytes, _, sse) = best
    return {"step": step, "steps": [step * s.step_scale for s in subsets], "lambda": lam, "ks": ks,
            "bytes": int(nbytes), "psnr": psnr_of(sse, count, peak),
            "snr": subset_snr(subsets, sse, signal, noise, ks) if signal > 0 else None}
