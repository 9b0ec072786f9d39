"""Band-filtered moments: skewness, kurtosis and cross-moments with kappa in multipole bands, and how
far a realization's are from a reference's compared with a Gaussian field of the reference's spectra
(after Prabhu et al. 2025, who validate diffusion models of Agora foregrounds this way).

For each band b = [lo, hi) the map X and kappa are filtered to their modes with lo <= l < hi (X_b,
kappa_b; mean removed) and

    skewness  S_b = <X_b^3> / sigma_b^3,        kurtosis K_b = <X_b^4> / sigma_b^4 - 3,
    x2k_b = <X_b^2 kappa_b> / (sigma_b^2 sigma_kb),   xk2_b = <X_b kappa_b^2> / (sigma_b sigma_kb^2),

sky averages (area-weighted), all dimensionless. A Gaussian field gives 0 for every one of them,
whatever its spectra and its correlation with kappa: matching spectra and a correlation coefficient
does not match them, and the networks' corrections cannot set them by construction.

Curved sky (full-sky CAR or HEALPix, or alm): top-hat filters on the alm, synthesis on a
Gauss-Legendre grid of 2 hi + 2 rings that integrates the fourth powers exactly. Flat patch: top-hat
filters in |l| on the FFT; the patch is treated as periodic (apodise it first if it is not).

Each moment carries its Gaussian sampling variance from the band's spectra (to linear order in
the Hermite expansion; rho the band's normalised two-point correlation, I[f] the mean of f over
pairs of points: (1/2) int f(mu) dmu on the sphere, the mean over lags on a periodic patch):

    Var S = 6 I[rho_xx^3],   Var K = 24 I[rho_xx^4],
    Var x2k = I[2 rho_xx^2 rho_kk + 4 rho_xx rho_xk^2],   Var xk2 = I[2 rho_kk^2 rho_xx + 4 rho_kk rho_xk^2].

The distance of a realization from a reference (``moment_distance``) is the rms over bands and moments
of z = (m - m_ref) / sqrt(2 Var_ref): about 1 for two skies of the same (near-Gaussian)
statistics, more for different ones or for strongly non-Gaussian skies (whose moments scatter more
than the Gaussian variance). ``compare_to_gaussian`` draws a Gaussian (kappa, X) pair with the
reference's auto and cross spectra (seeded; pixell ``rand_alm`` with the 2x2 spectra matrix), takes
its distance from the reference as the baseline, and calls the realization *closer* when its
distance is below the baseline's by more than 3 / sqrt(n) (n: the number of band-moment terms;
about three standard deviations of the difference of two distances of statistically equal skies).
"""

from __future__ import annotations

import itertools

import ducc0
import healpy as hp
import numpy as np
from pixell import curvedsky

from mmdl.stats._maps import SkyMap, as_map, default_lmax
from mmdl.stats.bispectra import _gauss_legendre, _legendre, _truncate
from mmdl.stats.spectra import flat_lgrid, map2alm

AUTO = ("skewness", "kurtosis")
CROSS = ("x2k", "xk2")
MARGIN_SIGMAS = 3.0
DEFAULT_BANDS = 4
LMIN_FRACTION = 1 / 30  # default lowest multipole: lmax / 30 (42 at the 4' band limit 1250)


def band_edges(lmax: int, n_bands: int = DEFAULT_BANDS, lmin: int | None = None) -> np.ndarray:
    """``n_bands`` logarithmic bands from ``lmin`` (default lmax / 30: 42 for lmax = 1250) to lmax, as
    integer edges [lo, hi) (the last edge is lmax + 1)."""
    lmin = max(2, round(lmax * LMIN_FRACTION)) if lmin is None else int(lmin)
    return np.unique(np.round(np.geomspace(lmin, lmax + 1, n_bands + 1)).astype(int))


# ----------------------------------------------------------------------------- moments of filtered maps

def _moments(x, k, w):
    """The moments of one band from filtered maps ``x`` (and ``k``) with weights ``w``."""
    ws = w.sum()

    def mean(a):
        return float((a * w).sum() / ws)

    x = x - mean(x)
    sx = np.sqrt(mean(x * x))
    out = {"sigma": sx, "skewness": mean(x**3) / sx**3, "kurtosis": mean(x**4) / sx**4 - 3.0}
    if k is not None:
        k = k - mean(k)
        sk = np.sqrt(mean(k * k))
        out |= {"x2k": mean(x * x * k) / (sx * sx * sk), "xk2": mean(x * k * k) / (sx * sk * sk),
                "r": mean(x * k) / (sx * sk)}
    return out


def _gaussian_variances(rho_xx, rho_kk, rho_xk, mean_over_pairs):
    """Gaussian sampling variances of the moments (module docstring) from the normalised
    correlation functions, with ``mean_over_pairs`` the I[.] of the geometry."""
    out = {"skewness": 6 * mean_over_pairs(rho_xx**3), "kurtosis": 24 * mean_over_pairs(rho_xx**4)}
    if rho_kk is not None:
        out["x2k"] = mean_over_pairs(2 * rho_xx**2 * rho_kk + 4 * rho_xx * rho_xk**2)
        out["xk2"] = mean_over_pairs(2 * rho_kk**2 * rho_xx + 4 * rho_kk * rho_xk**2)
    return out


def _gl_map(alm, lmax, ntheta, nphi):
    return ducc0.sht.experimental.synthesis_2d(alm=alm[None].astype(np.complex128), spin=0, lmax=lmax,
                                               geometry="GL", ntheta=ntheta, nphi=nphi)[0]


def _curved_band(alm, kalm, lmax, lo, hi):
    """Moments and Gaussian variances of band [lo, hi) from alm (lmax) on an exact GL grid."""
    top = hi - 1
    ell = np.arange(lmax + 1)
    f = ((ell >= lo) & (ell < hi)).astype(float)
    ntheta, nphi = 2 * top + 2, 4 * top + 2
    mu, wq = _gauss_legendre(ntheta)
    area = np.repeat(wq[:, None], nphi, axis=1)  # GL ring weights, equal in phi

    def synth(a):
        return _gl_map(_truncate(hp.almxfl(a, f), lmax, top), top, ntheta, nphi)

    x = synth(alm)
    k = None if kalm is None else synth(kalm)
    out = _moments(x, k, area)
    leg = _legendre(top, mu)[lo:]  # (2l+1) P_l(mu), l = lo..top

    def rho(a, b):
        c = hp.alm2cl(a, b)[lo:hi]
        xi = c @ leg
        return xi, float(np.sum(c * (2 * np.arange(lo, hi) + 1)))

    xxi, vx = rho(alm, None)
    rk = rxk = None
    if kalm is not None:
        kxi, vk = rho(kalm, None)
        cxi, _ = rho(alm, kalm)
        rk, rxk = kxi / vk, cxi / np.sqrt(vx * vk)
    out["variance"] = _gaussian_variances(xxi / vx, rk, rxk, lambda g: 0.5 * float(np.sum(wq * g)))
    out["l"] = float(np.sum(ell[lo:hi] * (2 * ell[lo:hi] + 1.0)) / np.sum(2 * ell[lo:hi] + 1.0))
    return out


def _flat_band(fx, fk, lmod, lo, hi):
    """Moments and Gaussian variances of band [lo, hi) of a periodic patch from its FFTs."""
    sel = (lmod >= lo) & (lmod < hi)
    x = np.fft.ifft2(fx * sel).real
    k = None if fk is None else np.fft.ifft2(fk * sel).real
    out = _moments(x, k, np.ones(x.shape))

    def corr(a, b):
        xi = np.fft.ifft2(a * np.conj(b) * sel).real
        return xi

    xxi = corr(fx, fx)
    rk = rxk = None
    if fk is not None:
        kxi, cxi = corr(fk, fk), corr(fx, fk)
        rk, rxk = kxi / kxi[0, 0], cxi / np.sqrt(xxi[0, 0] * kxi[0, 0])
    out["variance"] = _gaussian_variances(xxi / xxi[0, 0], rk, rxk, lambda g: float(np.mean(g)))
    out["l"] = float(lmod[sel].mean()) if sel.any() else float("nan")
    return out


def band_moments(m=None, edges=None, kappa=None, lmax: int | None = None, alm=None, kappa_alm=None) -> dict:
    """Skewness, kurtosis and (with ``kappa``) the cross-moments x2k, xk2 of ``m`` in multipole bands
    (module docstring). ``m``/``kappa``: full-sky maps (CAR, HEALPix) or flat patches of the same
    shape; or ``alm``/``kappa_alm`` with ``lmax`` for the curved sky. ``edges``: integer band edges
    [lo, hi) (default :func:`band_edges` of the band limit: 42-1250 in 4 log bands at 4').

    Returns {"edges", "l" (mean multipole of each band), "sigma" (std of the filtered map, map units),
    "skewness", "kurtosis", ["x2k", "xk2", "r" (the filtered maps' correlation coefficient)],
    "variance": {moment: Gaussian sampling variance per band}, "kind"}; one value per band.
    """
    sm = None if m is None else as_map(m)
    if sm is not None and sm.kind == "patch":
        return _flat_moments(sm, kappa, edges)
    if alm is None:
        lmax = default_lmax(sm) if lmax is None else int(lmax)
        alm = map2alm(sm, lmax)
        if kappa is not None:
            kappa_alm = map2alm(kappa, lmax)
    elif lmax is None:
        lmax = hp.Alm.getlmax(len(alm))
    edges = band_edges(lmax) if edges is None else np.asarray(edges, dtype=int)
    if edges[-1] > lmax + 1:
        raise ValueError(f"band edges reach l = {edges[-1] - 1}, above the alm's lmax {lmax}")
    bands = [_curved_band(alm, kappa_alm, lmax, lo, hi) for lo, hi in itertools.pairwise(edges)]
    return _collect(bands, edges, "curved")


def _flat_moments(sm, kappa, edges):
    _ly, _lx, lmod = flat_lgrid(sm.shape, sm.pixel_size)
    if edges is None:
        edges = band_edges(default_lmax(sm))
    edges = np.asarray(edges, dtype=float)
    fx = np.fft.fft2(sm.data)
    fk = None if kappa is None else np.fft.fft2(as_map(kappa, pixel_size=sm.pixel_size).data)
    bands = [_flat_band(fx, fk, lmod, lo, hi) for lo, hi in itertools.pairwise(edges)]
    return _collect(bands, edges, "flat")


def _collect(bands, edges, kind):
    keys = [k for k in bands[0] if k != "variance"]
    out = {"edges": np.asarray(edges), "kind": kind}
    out |= {k: np.array([b[k] for b in bands]) for k in keys}
    out["variance"] = {k: np.array([b["variance"][k] for b in bands]) for k in bands[0]["variance"]}
    return out


# ----------------------------------------------------------------------------- the Gaussian baseline

def gaussian_pair_alm(cl_kk, cl_kx, cl_xx, lmax: int | None = None, seed: int = 0):
    """alm (kappa_G, X_G) of a Gaussian pair with auto spectra ``cl_kk``, ``cl_xx`` and cross ``cl_kx``
    (pixell ``rand_alm`` of the 2x2 spectra matrix; its matrix square root is the Cholesky factor's
    equivalent). ``cl_kk``/``cl_kx`` None: X_G alone (returns (None, X_G))."""
    cl_xx = np.asarray(cl_xx, dtype=float)
    lmax = len(cl_xx) - 1 if lmax is None else int(lmax)
    if cl_kk is None:
        return None, curvedsky.rand_alm(cl_xx[: lmax + 1], lmax=lmax, seed=seed)
    kk, xx = np.asarray(cl_kk, float)[: lmax + 1], cl_xx[: lmax + 1]
    kx = np.clip(np.asarray(cl_kx, float)[: lmax + 1], -np.sqrt(kk * xx), np.sqrt(kk * xx))
    ps = np.array([[kk, kx], [kx, xx]])
    a = curvedsky.rand_alm(ps, lmax=lmax, seed=seed)
    return a[0], a[1]


def gaussian_pair(kappa, m, lmax: int | None = None, seed: int = 0):
    """A Gaussian (kappa_G, X_G) pair with the auto and cross spectra of (``kappa``, ``m``), on the same
    geometry (full sky: the harmonic spectra up to ``lmax``; patch: the FFT spectra averaged in |l|
    annuli one fundamental wide; a patch without a WCS comes back as a :class:`SkyMap`). ``kappa``
    None: X_G alone (returns (None, X_G))."""
    sm = as_map(m)
    if sm.kind == "patch":
        return _flat_pair(None if kappa is None else as_map(kappa, pixel_size=sm.pixel_size), sm, seed)
    lmax = default_lmax(sm) if lmax is None else int(lmax)
    ax = map2alm(sm, lmax)
    if kappa is None:
        cl = (None, None, hp.alm2cl(ax))
    else:
        ak = map2alm(kappa, lmax)
        cl = (hp.alm2cl(ak), hp.alm2cl(ak, ax), hp.alm2cl(ax))
    gk, gx = gaussian_pair_alm(*cl, lmax=lmax, seed=seed)
    return (None if gk is None else _to_map(gk, sm, lmax)), _to_map(gx, sm, lmax)


def _to_map(alm, sm, lmax):
    if sm.kind == "healpix":
        return hp.alm2map(alm, sm.nside, lmax=lmax)
    return curvedsky.alm2map(alm, sm.enmap(np.zeros(sm.shape)))


def _flat_pair(sk, sx, seed):
    ly, lx, lmod = flat_lgrid(sx.shape, sx.pixel_size)
    fund = min(abs(ly[1, 0]), abs(lx[0, 1]))
    idx = np.rint(lmod / fund).astype(int)

    def spectrum(a, b):
        p = (a * np.conj(b)).real
        n = np.bincount(idx.ravel())
        s = np.bincount(idx.ravel(), weights=p.ravel()) / np.maximum(n, 1)
        return s[idx]

    rng = np.random.default_rng(seed)
    w1, w2 = (np.fft.fft2(rng.standard_normal(sx.shape)) for _ in range(2))
    fx = np.fft.fft2(sx.data)
    pxx = spectrum(fx, fx) / fx.size
    if sk is None:
        return None, _like(sx, np.fft.ifft2(w1 * np.sqrt(pxx)).real)
    fk = np.fft.fft2(sk.data)
    pkk, pkx = spectrum(fk, fk) / fx.size, spectrum(fk, fx) / fx.size
    l11 = np.sqrt(pkk)
    l21 = np.divide(pkx, l11, out=np.zeros_like(pkx), where=l11 > 0)
    l22 = np.sqrt(np.clip(pxx - l21**2, 0, None))
    return _like(sx, np.fft.ifft2(w1 * l11).real), _like(sx, np.fft.ifft2(w1 * l21 + w2 * l22).real)


def _like(sm: SkyMap, data):
    """``data`` on the patch geometry of ``sm``: a pixell ndmap where it has a WCS, else a SkyMap."""
    return sm.enmap(data) if sm.wcs is not None else SkyMap(data, "patch", pixel_size=sm.pixel_size)


# ----------------------------------------------------------------------------- distances

def moment_distance(moments: dict, reference: dict, which=None) -> float:
    """rms over bands and moments of z = (m - m_ref) / sqrt(2 Var_ref) (module docstring); ``which``
    names the moments (default: skewness and kurtosis, and x2k, xk2 where both carry them)."""
    names = which or [k for k in AUTO + CROSS if k in moments and k in reference]
    z = [(np.asarray(moments[k]) - reference[k]) / np.sqrt(2 * reference["variance"][k]) for k in names]
    return float(np.sqrt(np.mean(np.concatenate(z) ** 2)))


def compare_moments(moments: dict, reference: dict, gaussian: dict) -> dict:
    """The realization's distance from the reference against the Gaussian baseline's (module
    docstring): {"distance", "gaussian_distance", "margin", "closer", "n_terms"}."""
    names = [k for k in AUTO + CROSS if k in moments and k in reference and k in gaussian]
    n = len(names) * len(reference["edges"][:-1])
    d = moment_distance(moments, reference, names)
    dg = moment_distance(gaussian, reference, names)
    margin = MARGIN_SIGMAS / np.sqrt(n)
    return {"distance": d, "gaussian_distance": dg, "margin": float(margin), "closer": bool(d < dg - margin),
            "n_terms": n, "moments": names}


def compare_to_gaussian(m, reference, kappa=None, reference_kappa=None, edges=None, lmax: int | None = None,
                        seed: int = 0) -> dict:
    """Band moments of ``m`` (with ``kappa``), of ``reference`` (with ``reference_kappa``) and of a
    Gaussian pair with the reference's auto and cross spectra (seeded), and :func:`compare_moments`
    of them; returns that dict plus "realization", "reference", "gaussian" (the three band_moments)."""
    ref = band_moments(reference, edges, kappa=reference_kappa, lmax=lmax)
    edges = ref["edges"]
    real = band_moments(m, edges, kappa=kappa, lmax=lmax)
    gk, gx = gaussian_pair(reference_kappa, reference, lmax=lmax, seed=seed)
    gauss = band_moments(gx, edges, kappa=gk, lmax=lmax)
    return compare_moments(real, ref, gauss) | {"realization": real, "reference": ref, "gaussian": gauss}
