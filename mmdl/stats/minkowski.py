"""Minkowski functionals of 2-D maps versus threshold: area F, boundary length U, Euler characteristic chi.

For each threshold nu, on the excursion set {u > nu} of a pixelised patch:
- F: the area fraction (fraction of pixels above nu);
- U: boundary length per unit area [deg^-1], by marching squares with linear interpolation between
  pixel centres (saddle cells resolved by the cell mean);
- chi: Euler characteristic per unit area [deg^-2], by counting the cell complex on pixel centres
  (vertices - edges + faces, diagonal saddles joined when the cell mean is above nu, the same rule
  as for U).
Without a pixel size, U is per pixel and chi per pixel^2. For an isotropic Gaussian field of
variance sigma0^2 and gradient variance sigma1^2 = <|grad u|^2> the expectations are
:func:`gaussian_minkowski`.
"""

from __future__ import annotations

import numpy as np
from scipy.special import erfc

from mmdl.geometry import row_dec
from mmdl.stats._maps import as_map

DEFAULT_THRESHOLDS = np.linspace(-4.0, 4.0, 41)


def gaussian_minkowski(thresholds, sigma0: float, sigma1: float) -> dict:
    """Analytic F, U [per unit length], chi [per unit area] of a Gaussian field (Tomita 1986; Adler):
    F = erfc(nu / sqrt 2) / 2, U = sigma1 / (2 sqrt 2 sigma0) exp(-nu^2/2),
    chi = sigma1^2 / (2 sigma0^2) / (2 pi)^(3/2) nu exp(-nu^2/2), with nu = threshold / sigma0
    (thresholds in map units; units of sigma1: map units per the length unit of U)."""
    nu = np.asarray(thresholds, dtype=float) / sigma0
    g = np.exp(-nu**2 / 2)
    return {"F": 0.5 * erfc(nu / np.sqrt(2)), "U": sigma1 / (2 * np.sqrt(2) * sigma0) * g,
            "chi": sigma1**2 / (2 * sigma0**2) / (2 * np.pi) ** 1.5 * nu * g}


def _corners(u, periodic):
    if periodic:
        return u, np.roll(u, -1, 1), np.roll(u, (-1, -1), (0, 1)), np.roll(u, -1, 0)
    return u[:-1, :-1], u[:-1, 1:], u[1:, 1:], u[1:, :-1]


def _functionals_one(u, t, corners, periodic, dy, dx, cell_ok):
    a = u > t
    v00, v01, v11, v10 = corners
    b00, b01, b11, b10 = (c > t for c in corners)
    with np.errstate(invalid="ignore"):
        centre = 0.25 * (v00 + v01 + v11 + v10) > t
    ok = cell_ok
    # Euler characteristic: V - E + F of the complex on pixel centres, restricted to valid cells
    if periodic:
        nv = a.sum()
        ne = (a & np.roll(a, -1, 1)).sum() + (a & np.roll(a, -1, 0)).sum()
    else:
        nv = a.sum()
        ne = (a[:, :-1] & a[:, 1:]).sum() + (a[:-1, :] & a[1:, :]).sum()
    nf = (b00 & b01 & b11 & b10 & ok).sum()
    diag = ((b00 & b11 & ~b01 & ~b10) | (b01 & b10 & ~b00 & ~b11)) & centre & ok
    chi = nv - ne + nf - diag.sum()
    # boundary length: marching squares on the cells the contour crosses, crossing points in cell
    # coordinates (x right, y down)
    cb, cr, ct, cl = b00 != b01, b01 != b11, b10 != b11, b00 != b10
    k = cb.astype(np.int8) + cr + ct + cl
    sel = (k > 0) & ok
    v00, v01, v11, v10 = v00[sel], v01[sel], v11[sel], v10[sel]
    cb, cr, ct, cl, k = cb[sel], cr[sel], ct[sel], cl[sel], k[sel]
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = {"b": ((t - v00) / (v01 - v00), 0.0),   # edge y=0, from (0,0) to (1,0)
               "r": (1.0, (t - v01) / (v11 - v01)),   # edge x=1, from (1,0) to (1,1)
               "t": ((t - v10) / (v11 - v10), 1.0),   # edge y=1, from (0,1) to (1,1)
               "l": (0.0, (t - v00) / (v10 - v00))}   # edge x=0, from (0,0) to (0,1)
    cross = {"b": cb, "r": cr, "t": ct, "l": cl}

    def dist(p, q):
        with np.errstate(invalid="ignore"):
            return np.hypot((pts[p][0] - pts[q][0]) * dx, (pts[p][1] - pts[q][1]) * dy)

    length = np.zeros(v00.shape)
    two = k == 2
    for p, q in (("b", "r"), ("b", "t"), ("b", "l"), ("r", "t"), ("r", "l"), ("t", "l")):
        pair = two & cross[p] & cross[q]
        if pair.any():
            length[pair] = dist(p, q)[pair]
    four = k == 4
    if four.any():
        c4 = centre[sel]
        s00, s01, s11, s10 = (x[sel] for x in (b00, b01, b11, b10))
        iso = (s00 & s11 & c4) | (s01 & s10 & ~c4)   # segments cut off corners 01 and 10
        length[four] = np.where(iso, dist("b", "r") + dist("t", "l"), dist("b", "l") + dist("r", "t"))[four]
    return a, chi, length.sum()


def minkowski_functionals(patch, thresholds=None, pixel_size=None, mask=None, periodic: bool = False,
                          normalise: str | None = "std") -> dict:
    """F, U, chi of a 2-D ``patch`` at each threshold (see the module docstring).

    ``normalise``: ``"std"`` (default) thresholds in units of the patch's standard deviation after
    removing its mean; ``None`` thresholds in map units. ``pixel_size`` [arcmin] scalar or (dy, dx)
    gives U in deg^-1 and chi in deg^-2. ``mask``: only pixels with mask > 0 and cells whose four
    corners are inside count. ``periodic``: the patch wraps (FFT-made fields).
    Returns {"threshold", "F", "U", "chi"} (arrays of len(thresholds)).
    """
    u = np.asarray(patch, dtype=float)
    if u.ndim != 2:
        raise ValueError(f"a patch must be 2-D; got shape {u.shape}")
    inside = np.ones(u.shape, bool) if mask is None else np.asarray(mask) > 0
    if normalise == "std":
        mu = u[inside].mean()
        sd = u[inside].std()
        if not sd > 0:
            raise ValueError("the patch is constant")
        u = (u - mu) / sd
    elif normalise is not None:
        raise ValueError(f"normalise must be 'std' or None; got {normalise!r}")
    thresholds = DEFAULT_THRESHOLDS if thresholds is None else np.asarray(thresholds, dtype=float)
    if pixel_size is None:
        dy = dx = 1.0
    else:
        dy, dx = (p / 60.0 for p in np.broadcast_to(np.asarray(pixel_size, float), (2,)))
    u = np.where(inside, u, -np.inf)
    corners = _corners(u, periodic)
    cell_ok = (np.ones(corners[0].shape, bool) if mask is None
               else np.logical_and.reduce(_corners(inside, periodic)))
    area = cell_ok.sum() * dy * dx
    out = {"threshold": thresholds, "F": [], "U": [], "chi": []}
    for t in thresholds:
        a, chi, length = _functionals_one(u, t, corners, periodic, dy, dx, cell_ok)
        out["F"].append((a & inside).sum() / inside.sum())
        out["U"].append(length / area)
        out["chi"].append(chi / area)
    return {k: np.asarray(v, dtype=float) for k, v in out.items()}


def minkowski_tiles(m, thresholds=None, tile: int = 128, n_tiles: int = 100, dec_max: float = 10.0,
                    seed: int = 0, normalise=None, transform=None) -> dict:
    """Minkowski functionals averaged over up to ``n_tiles`` square ``tile``-pixel tiles of a full-sky
    CAR map (or a CAR patch) with |dec| < ``dec_max`` [deg] (the paper: 100 1x1 degree tiles at the
    equator). ``transform`` (e.g. the network normalisation) is applied to the map first;
    ``normalise`` as in :func:`minkowski_functionals` (default None: thresholds in transformed units).
    Returns the mean {"threshold", "F", "U", "chi"}, the per-tile standard error ("F_err", ...) and
    "n_tiles".
    """
    sm = as_map(m)
    if sm.kind == "healpix":
        raise ValueError("Minkowski tiles need a CAR map (open the product with pixelization='car')")
    data = sm.data if transform is None else np.asarray(transform(sm.data), dtype=float)
    if sm.wcs is not None:
        dec = np.degrees(row_dec(sm.shape, sm.wcs))
        rows = np.flatnonzero(np.abs(dec) < dec_max)
    else:
        rows = np.arange(sm.shape[0])
    if sm.kind == "car":
        res = abs(sm.wcs.wcs.cdelt[1]) * 60
        pixel = (res, res * float(np.cos(np.radians(dec[rows])).mean()))
    else:
        pixel = sm.pixel_size
    tile = int(min(tile, len(rows), sm.shape[1]))
    r0s = rows[0] + np.arange(0, len(rows) - tile + 1, tile)
    c0s = np.arange(0, sm.shape[1] - tile + 1, tile)
    starts = [(r, c) for r in r0s for c in c0s]
    if not starts:
        raise ValueError("no tile fits the selected declination band")
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(starts), size=min(n_tiles, len(starts)), replace=False)
    res = [minkowski_functionals(data[r:r + tile, c:c + tile], thresholds, pixel_size=pixel,
                                 normalise=normalise)
           for r, c in (starts[i] for i in sorted(pick))]
    out = {"threshold": res[0]["threshold"], "n_tiles": len(res)}
    for k in ("F", "U", "chi"):
        stack = np.array([r[k] for r in res])
        out[k] = stack.mean(0)
        out[k + "_err"] = (stack.std(0, ddof=1) / np.sqrt(len(res)) if len(res) > 1
                           else np.zeros(stack.shape[1]))
    return out


def minkowski_distance(mf1: dict, mf2: dict) -> dict:
    """Per functional, max |MF1 - MF2| divided by max |MF2| (the reference) over the thresholds."""
    out = {}
    for k in ("F", "U", "chi"):
        scale = np.max(np.abs(mf2[k]))
        out[k] = float(np.max(np.abs(mf1[k] - mf2[k])) / scale) if scale > 0 else float("nan")
    return out
