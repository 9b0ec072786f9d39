"""Grid-axis power: how much of a map's Fourier power lies on the axes of its pixel grid.

Stripes (a function of the column or the row alone) and tile seams (a rectangular pattern of edges)
put their power on the grid axes of a patch's 2-D FFT, where an isotropic sky has no reason to put
more than anywhere else. The statistic is the power on the axes over the power off the axes at the
same |l|, so a map with isotropic statistics gives ~1 whatever its spectrum, and no correction of the
spectrum or the one-point PDF can match it by construction.

Per patch (``axis_power_ratio``):

1. subtract the window-weighted mean, multiply by an isotropic window: 1 inside 0.6 of the inscribed
   circle's radius (measured on the sky), a raised cosine down to 0 at the circle. A window's
   transform is the kernel every mode leaks through: a separable (row x column) taper has the tails
   of that kernel on the axes, and so leaks the steep low-l power onto them; an isotropic one leaks
   the same way in every direction;
2. P(k) = |FFT|^2 on the integer index grid (ky, kx); "on the axes" is |kx| <= 1 or |ky| <= 1
   (``axis_width``), k = 0 excluded;
3. whiten every mode by a smooth spectrum S(|l|) (|l| on the sky, from the pixel sizes: CAR pixels
   are cos(dec) narrower in RA): the log-log interpolation of off-axis annulus means. At a fixed
   index radius the axis modes sit at the inner edge of an annulus, so without it a steep spectrum
   would put them above their annulus's mean;
4. in annuli b of |l| (2 fundamentals wide, or 5 % of |l| where wider; ``lmin`` to ``lmax``)
   R = sum_b n_b <P/S>_axis,b / sum_b n_b <P/S>_off,b, with n_b the axis modes in b: the axis
   modes' power over what the off-axis modes of the same |l| predict (a ratio of means over matched
   annuli).

On a full-sky CAR map (``grid_axis_power``) square patches (default 256 px) are cut on a regular grid
of rows and columns within |dec| < ``dec_max`` (default 30 deg) and R is averaged over them; S is
pooled over the patches (one patch's own annulus means would bias its R up by about 1/(modes per
annulus)). The scatter over patches says whether 1.1 differs from 1.5: an isotropic Gaussian field's
R is 1.00 +- 0.08 per 256-px patch (0.11 per 128-px patch), +- 0.01 for the mean of 63 patches.
"""

from __future__ import annotations

import numpy as np

from mmdl.geometry import row_dec
from mmdl.stats._maps import ARCMIN, as_map, default_lmax

DEFAULT_PATCH = 256
DEFAULT_DEC_MAX = 30.0
DEFAULT_N_PATCHES = 64
FLAT_FRACTION = 0.6  # the window is 1 within this fraction of the inscribed circle's radius
ANNULUS_MIN = 2.0  # annulus width: at least this many fundamentals ...
ANNULUS_REL = 0.05  # ... or this fraction of |l|
MIN_OFF_MODES = 20  # annuli with fewer off-axis modes are not used


def radial_taper(shape, pixel_size=(1.0, 1.0), flat: float = FLAT_FRACTION) -> np.ndarray:
    """Isotropic window on a patch: 1 within ``flat`` of the inscribed circle's radius (on the sky:
    ``pixel_size`` (dy, dx) in any unit), a raised cosine to 0 at the circle, 0 outside."""
    ny, nx = shape
    dy, dx = pixel_size
    y = (np.arange(ny) - (ny - 1) / 2) * dy
    x = (np.arange(nx) - (nx - 1) / 2) * dx
    r = np.hypot(y[:, None], x[None, :])
    r1 = min(ny * dy, nx * dx) / 2
    r0 = flat * r1
    t = np.clip((r - r0) / (r1 - r0), 0.0, 1.0)
    return 0.5 * (1 + np.cos(np.pi * t))


def annulus_edges(lmin: float, lmax: float, fund: float) -> np.ndarray:
    """|l| annuli from ``lmin`` to ``lmax``: ``ANNULUS_MIN`` fundamentals wide, or ``ANNULUS_REL`` of |l|
    where that is wider (so the off-axis mean of each holds many modes)."""
    edges = [float(lmin)]
    while edges[-1] < lmax:
        edges.append(edges[-1] + max(ANNULUS_MIN * fund, ANNULUS_REL * edges[-1]))
    edges[-1] = min(edges[-1], float(lmax))
    return np.asarray(edges)


def patch_power(patch, pixel_size=(1.0, 1.0), axis_width: int = 1, window=None):
    """(P, |l|, on_axis, fundamental) of one patch: the power |FFT|^2 of the tapered, mean-subtracted
    patch on its index grid, |l| [rad^-1] of each mode from ``pixel_size`` (dy, dx) [arcmin], the mask
    of the grid axes (|kx| <= ``axis_width`` or |ky| <= ``axis_width``, k = 0 excluded) and the larger
    of the two fundamental |l|."""
    x = np.asarray(patch, dtype=float)
    ny, nx = x.shape
    dy, dx = (p * ARCMIN for p in pixel_size)
    w = radial_taper((ny, nx), (dy, dx)) if window is None else np.asarray(window, dtype=float)
    x = (x - (x * w).sum() / w.sum()) * w
    p = np.abs(np.fft.fft2(x)) ** 2
    iy = np.rint(np.fft.fftfreq(ny) * ny).astype(int)
    ix = np.rint(np.fft.fftfreq(nx) * nx).astype(int)
    on = (np.abs(iy)[:, None] <= axis_width) | (np.abs(ix)[None, :] <= axis_width)
    on[0, 0] = False
    lmod = np.hypot(2 * np.pi * iy[:, None] / (ny * dy), 2 * np.pi * ix[None, :] / (nx * dx))
    return p, lmod, on, max(2 * np.pi / (ny * dy), 2 * np.pi / (nx * dx))


def _annulus_sums(p, lmod, sel, edges):
    """(sum of P, sum of |l|, count) of the selected modes in each annulus."""
    idx = np.digitize(lmod[sel], edges) - 1
    ok = (idx >= 0) & (idx < len(edges) - 1)
    nb = len(edges) - 1
    return (np.bincount(idx[ok], weights=p[sel][ok], minlength=nb),
            np.bincount(idx[ok], weights=lmod[sel][ok], minlength=nb),
            np.bincount(idx[ok], minlength=nb))


def _whitening(sum_p, sum_l, count):
    """(|l|, P) nodes of the smooth spectrum the modes are divided by: annulus means of the off-axis
    power at their mean |l| (annuli with fewer than ``MIN_OFF_MODES`` modes dropped)."""
    good = (count >= MIN_OFF_MODES) & (sum_p > 0)
    return sum_l[good] / count[good], sum_p[good] / count[good]


def _ratio(p, lmod, on, edges, spectrum):
    """R = sum_b n_b <P/S>_axis,b / sum_b n_b <P/S>_off,b: the axis modes' whitened power over the
    off-axis modes' in the same annuli, weighted by the axis modes' count n_b (module docstring)."""
    sl, sp = spectrum
    if len(sl) < 2:
        return float("nan")
    keep = (lmod >= sl[0]) & (lmod <= sl[-1])
    white = np.zeros_like(p)
    white[keep] = p[keep] / np.exp(np.interp(np.log(lmod[keep]), np.log(sl), np.log(sp)))
    a, _, na = _annulus_sums(white, lmod, on & keep, edges)
    o, _, no = _annulus_sums(white, lmod, ~on & keep, edges)
    use = (na > 0) & (no >= MIN_OFF_MODES)
    if not use.any():
        return float("nan")
    num = np.sum(a[use])  # = sum_b n_b <P/S>_axis,b
    den = np.sum(na[use] * o[use] / no[use])
    return float(num / den) if den > 0 else float("nan")


def _limits(lmin, lmax, pixel_size, fund):
    nyq = np.pi / (max(pixel_size) * ARCMIN)
    lo = ANNULUS_MIN * fund if lmin is None else float(lmin)
    hi = 0.9 * nyq if lmax is None else min(float(lmax), 0.9 * nyq)
    return lo, hi


def axis_power_ratio(patch, pixel_size=(1.0, 1.0), lmin: float | None = None, lmax: float | None = None,
                     axis_width: int = 1, window=None, spectrum=None) -> float:
    """R of one patch (module docstring). ``pixel_size`` (dy, dx) [arcmin]; ``lmin``/``lmax`` bound the
    |l| annuli (default: 2 fundamentals to 0.9 of the lower Nyquist |l|); ``window`` replaces the
    isotropic taper (pass ones for none); ``spectrum`` (|l| nodes, P nodes) is the smooth spectrum the
    modes are whitened by (default: this patch's off-axis annulus means, which biases R up by about
    1/(modes per annulus), ~1 % at 256 px; :func:`grid_axis_power` pools it over its patches instead).
    NaN when no annulus holds both axis and off-axis modes."""
    p, lmod, on, fund = patch_power(patch, pixel_size, axis_width, window)
    lo, hi = _limits(lmin, lmax, pixel_size, fund)
    edges = annulus_edges(lo, hi, fund)
    if len(edges) < 3:
        return float("nan")
    if spectrum is None:
        spectrum = _whitening(*_annulus_sums(p, lmod, ~on, edges))
    return _ratio(p, lmod, on, edges, spectrum)


def patch_corners(shape, wcs=None, patch: int = DEFAULT_PATCH, dec_max: float = DEFAULT_DEC_MAX,
                  n_patches: int | None = DEFAULT_N_PATCHES):
    """(patch size, [(row0, col0), ...]): non-overlapping square patches on a regular grid of rows within
    |dec| < ``dec_max`` [deg] (all rows without a WCS) and columns across the map, thinned evenly to
    at most ``n_patches``. The patch shrinks to fit the band or the map."""
    ny, nx = shape[-2:]
    if wcs is not None:
        rows = np.flatnonzero(np.abs(np.degrees(row_dec((ny, nx), wcs))) < dec_max)
    else:
        rows = np.arange(ny)
    if rows.size == 0:
        raise ValueError(f"no rows within |dec| < {dec_max} degrees")
    size = int(min(patch, rows.size, nx))
    nr, nc = rows.size // size, nx // size
    r0 = rows[0] + (rows.size - nr * size) // 2 + size * np.arange(nr)
    c0 = (nx - nc * size) // 2 + size * np.arange(nc)
    corners = [(int(r), int(c)) for r in r0 for c in c0]
    if n_patches is not None and len(corners) > n_patches:
        keep = np.unique(np.round(np.linspace(0, len(corners) - 1, n_patches)).astype(int))
        corners = [corners[i] for i in keep]
    return size, corners


def _patch_pixel(sm, r0, size):
    if sm.kind == "patch" and sm.wcs is None:
        return sm.pixel_size
    res_y, res_x = abs(sm.wcs.wcs.cdelt[1]) * 60, abs(sm.wcs.wcs.cdelt[0]) * 60
    dec = row_dec(sm.shape, sm.wcs, np.arange(r0, r0 + size))
    return res_y, res_x * float(np.mean(np.cos(dec)))


def grid_axis_power(m, patch: int = DEFAULT_PATCH, dec_max: float = DEFAULT_DEC_MAX,
                    n_patches: int | None = DEFAULT_N_PATCHES, lmin: float | None = None,
                    lmax: float | None = None, axis_width: int = 1) -> dict:
    """Grid-axis power ratio R of a CAR map (full sky or patch; module docstring), over square patches.

    The modes are whitened by one smooth spectrum for all patches: the off-axis annulus means pooled
    over the patches (so the noise of one patch's annulus means does not bias its R). ``lmin``
    defaults to 2 fundamentals of the patch, ``lmax`` to the map's band limit
    (:func:`mmdl.stats.default_lmax`: 1250 at 4') or 0.9 of the patch's Nyquist |l| if lower.
    Returns {"ratio": mean R over patches, "scatter": their standard deviation, "error":
    scatter / sqrt(n), "per_patch": R of each, "dec": each patch's centre declination [deg] (NaN
    without a WCS), "n_patches", "patch" [px], "lmin", "lmax" [the |l| range], "dec_max"}.
    """
    sm = as_map(m)
    if sm.kind == "healpix":
        raise ValueError("grid-axis power needs a CAR map or a patch: the HEALPix grid has no axes")
    size, corners = patch_corners(sm.shape, sm.wcs, patch, dec_max, n_patches)
    band_limit = default_lmax(sm) if lmax is None else float(lmax)
    powers, decs = [], []
    for r0, c0 in corners:
        px = _patch_pixel(sm, r0, size)
        powers.append((px, patch_power(sm.data[..., r0:r0 + size, c0:c0 + size], px, axis_width)))
        decs.append(float(np.degrees(row_dec(sm.shape, sm.wcs, [r0 + size // 2])[0]))
                    if sm.wcs is not None else float("nan"))
    fund = max(f for _, (_, _, _, f) in powers)
    lo = max(_limits(lmin, band_limit, px, fund)[0] for px, _ in powers)
    hi = min(_limits(lmin, band_limit, px, fund)[1] for px, _ in powers)
    edges = annulus_edges(lo, hi, fund)
    pooled = [np.zeros(len(edges) - 1) for _ in range(3)]
    for _, (p, lmod, on, _) in powers:
        for acc, add in zip(pooled, _annulus_sums(p / p[~on].mean(), lmod, ~on, edges), strict=True):
            acc += add
    spectrum = _whitening(*pooled)
    r = np.array([_ratio(p, lmod, on, edges, spectrum) for _, (p, lmod, on, _) in powers])
    good = np.isfinite(r)
    n = int(good.sum())
    scatter = float(r[good].std(ddof=1)) if n > 1 else float("nan")
    return {"ratio": float(r[good].mean()) if n else float("nan"), "scatter": scatter,
            "error": scatter / np.sqrt(n) if n > 1 else float("nan"), "per_patch": r,
            "dec": np.asarray(decs), "n_patches": n, "patch": size, "lmin": lo, "lmax": hi,
            "dec_max": float(dec_max) if sm.wcs is not None else float("nan")}
