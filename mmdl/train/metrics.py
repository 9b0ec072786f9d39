"""Training metrics on a validation batch: flat-sky power spectra, one-point PDFs and the
cross-correlation with kappa, of generated against real patches (normalised units, (N, 5, T, T))."""

from __future__ import annotations

import numpy as np

from mmdl.products import NETWORK_CHANNELS


def patch_power(x: np.ndarray, nbins: int = 12) -> np.ndarray:
    """Radially binned 2-D FFT power of patches (N, C, T, T), averaged over patches: (C, nbins)."""
    t = x.shape[-1]
    f = np.abs(np.fft.rfft2(x - x.mean(axis=(-2, -1), keepdims=True))) ** 2
    ky = np.fft.fftfreq(t)[:, None]
    kx = np.fft.rfftfreq(t)[None, :]
    k = np.sqrt(ky**2 + kx**2)
    edges = np.linspace(1.0 / t, 0.5, nbins + 1)
    idx = np.digitize(k, edges) - 1
    out = np.zeros((x.shape[1], nbins))
    mean = f.mean(axis=0)
    for b in range(nbins):
        sel = idx == b
        out[:, b] = mean[:, sel].mean(axis=-1)
    return out


def pdf_distance(a: np.ndarray, b: np.ndarray, bins: int = 60) -> float:
    """Half the L1 distance of two histograms on a common range (0: equal, 1: disjoint)."""
    lo, hi = np.percentile(np.concatenate([a.ravel(), b.ravel()]), [0.1, 99.9])
    ha, _ = np.histogram(a, bins=bins, range=(lo, hi))
    hb, _ = np.histogram(b, bins=bins, range=(lo, hi))
    return 0.5 * float(np.abs(ha / max(ha.sum(), 1) - hb / max(hb.sum(), 1)).sum())


def kappa_correlation(x: np.ndarray) -> np.ndarray:
    """Pixel correlation coefficient of each channel with channel 0 (kappa), over all patches (C,)."""
    k = x[:, 0].ravel()
    return np.array([np.corrcoef(k, x[:, c].ravel())[0, 1] if x[:, c].std() > 0 else 0.0
                     for c in range(x.shape[1])])


def compare(real: np.ndarray, fake: np.ndarray) -> dict:
    """Per-channel distances and one summary ``distance`` (mean |ln P_fake / P_real| + PDF distance)."""
    pr, pf = patch_power(real), patch_power(fake)
    dlogp = np.abs(np.log(np.maximum(pf, 1e-30) / np.maximum(pr, 1e-30))).mean(axis=1)
    pdf = np.array([pdf_distance(real[:, c], fake[:, c]) for c in range(real.shape[1])])
    r_real, r_fake = kappa_correlation(real), kappa_correlation(fake)
    out = {"distance": float(dlogp.mean() + pdf.mean())}
    for c, name in enumerate(NETWORK_CHANNELS[: real.shape[1]]):
        out[f"dlnP_{name}"] = float(dlogp[c])
        out[f"pdf_{name}"] = float(pdf[c])
        if c:
            out[f"r_{name}"] = float(r_fake[c])
            out[f"dr_{name}"] = float(r_fake[c] - r_real[c])
    return out
