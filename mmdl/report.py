"""The validation report: the paper's figures (section 4, appendix E) for a realization against a
reference (another realization, the training sky, a mock sky), as PNG files plus one HTML page with a
table of summary distances.

``build_report(seed, reference="mock:0", root=..., out=...)`` reads the products from the store with
:func:`mmdl.open_product` (CAR; HEALPix-only products are converted lazily), computes every statistic
of :mod:`mmdl.stats` the same way for both, and draws them side by side (solid: the realization,
dashed: the reference). A reference lacking a component gets that panel skipped and a note on the
page. ``seeds=[0, ..., 19]`` adds the realization-scatter figure. Beyond the paper, three checks that
the corrections cannot match by construction: the grid-axis power (stripes, tile seams), band moments
against a Gaussian baseline with the reference's spectra, and the source-map pixel fractions (tables
on the page, ``moments.png``), and a side-by-side cutouts figure (``cutouts.png``). Matplotlib Agg;
no torch.
"""

from __future__ import annotations

import html
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import healpy as hp
import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import TwoSlopeNorm
from matplotlib.ticker import NullFormatter
from pixell import enmap

from mmdl import geometry, products
from mmdl import stats as S
from mmdl.products import component as spec
from mmdl.readers.api import open_product
from mmdl.sky import normalize, theory_spectra
from mmdl.stats.lensing import PAPER
from mmdl.store import DEFAULT_RELEASE

COMPONENTS = products.NETWORK_CHANNELS
LABELS = {"kappa": r"$\kappa$", "ksz": "kSZ", "tsz": "tSZ", "cib": "CIB", "radio": "Radio"}
UNITS = {"kappa": "", "ksz": r"$\mu$K", "tsz": r"$\mu$K", "cib": r"$\mu$K", "radio": r"$\mu$K"}
SOURCES = products.SOURCE_MAPS
FOREGROUNDS = tuple(c for c in products.NETWORK_CHANNELS if c != "kappa")
SCATTER_COMPONENTS = ("kappa", "ksz", "cib")  # the paper's figure of the realization scatter
STYLE = {"main": {"ls": "-", "lw": 1.6, "color": "C0"}, "ref": {"ls": "--", "lw": 1.4, "color": "C1"}}
FG_COLORS = {"ksz": "C2", "tsz": "C3", "cib": "C4", "radio": "C5", "all": "k"}


@dataclass
class Dataset:
    """The maps of one (release, seed) at one frequency: {component: pixell ndmap}; ``missing`` names
    the components the store does not have, with the reason."""

    release: str
    seed: int
    label: str
    maps: dict = field(default_factory=dict)
    missing: dict = field(default_factory=dict)


def parse_reference(text: str | None, default_release: str = "mmdl"):
    """'RELEASE:SEED' (or 'SEED' for the default release) -> (release, seed); None stays None."""
    if text is None:
        return None
    release, sep, seed = str(text).rpartition(":")
    try:
        return (release if sep else default_release), int(seed)
    except ValueError:
        raise ValueError(f"--reference must look like RELEASE:SEED (e.g. mock:0); got {text!r}") from None


def load_dataset(seed: int, release: str | None = None, root=None,
                 frequency: int = products.REFERENCE_FREQUENCY_GHZ, components=COMPONENTS) -> Dataset:
    """Read the CAR maps of a realization (components with a frequency axis at ``frequency`` GHz)."""
    release = release or DEFAULT_RELEASE
    ds = Dataset(release, int(seed), f"{release}:{int(seed)}")
    for comp in components:
        try:
            da = open_product(seed, comp, frequency if spec(comp).frequency_axis else None, root=root,
                              release=release)
        except ValueError as err:
            ds.missing[comp] = str(err)
            continue
        sm = S.as_map(da)
        if sm.kind != "car":
            ds.missing[comp] = f"not a full-sky CAR map ({sm.kind})"
            continue
        ds.maps[comp] = enmap.ndmap(sm.data, sm.wcs)
    if not ds.maps:
        raise ValueError(f"release {release!r} seed {seed}: none of {', '.join(components)} is in the store "
                         f"({'; '.join(sorted(set(ds.missing.values())))})")
    return ds


# ----------------------------------------------------------------------------- statistics

@dataclass
class Options:
    """What the report computes (defaults follow the paper where the resolution allows)."""

    lmax: int | None = None            # spectra band limit (default: 1250 at 4', 10000 at 0.5')
    bispectrum_lmax: int = 1000        # band limit of the bispectra (cost grows as lmax^2 per bin)
    bispectrum_bins: int = 10
    squeezed_l1: tuple = (30, 41)      # the paper's l1 = 35
    mf_thresholds: tuple = (-3.0, 5.0, 33)
    mf_tiles: int = 100
    mf_tile: int = 128
    flux_edges_mjy: tuple = (0.05, 10.0, 23)
    lens_patch_deg: float = 20.0       # equatorial patch for the quadratic estimator
    lens_apod_deg: float = 2.0
    lens_seed: int = 1234              # the unlensed CMB and noise (the same for both skies)
    pdf_bins: int = 80
    frequency: int = products.REFERENCE_FREQUENCY_GHZ
    grid_patch: int = 256              # grid-axis power: square patches [px] within |dec| < grid_dec_max
    grid_dec_max: float = 30.0
    moment_bands: int = 4              # band moments: log bands from lmax / 30 to lmax
    moment_seed: int = 4321            # the Gaussian baseline's draw
    cutout_deg: float = 20.0           # side-by-side cutouts: size and centre declinations
    cutout_decs: tuple = (0.0, -30.0, 60.0)

    def thresholds(self):
        a, b, n = self.mf_thresholds
        return np.linspace(a, b, int(n))

    def flux_edges(self):
        a, b, n = self.flux_edges_mjy
        return np.geomspace(a, b, int(n))


def _lmax(ds: Dataset, opts: Options) -> int:
    return min(S.default_lmax(S.as_map(m)) for m in ds.maps.values()) if opts.lmax is None else opts.lmax


def compute_statistics(ds: Dataset, opts: Options | None = None, pdf_ranges: dict | None = None,
                       lmax: int | None = None, timings: dict | None = None) -> dict:
    """Every statistic of the report for one dataset (see the module docstring of :mod:`mmdl.stats`)."""
    opts = opts or Options()
    lmax = _lmax(ds, opts) if lmax is None else lmax
    timings = {} if timings is None else timings
    out: dict = {"lmax": lmax, "components": list(ds.maps)}

    def timed(name, fn):
        t0 = time.perf_counter()
        r = fn()
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0
        return r

    alms = timed("alm", lambda: {c: S.map2alm(m, lmax) for c, m in ds.maps.items()})
    names = list(alms)
    out["cl"] = {f"{a}x{b}": S.alm2cl(alms[a], alms[b]) for i, a in enumerate(names) for b in names[i:]}
    out["pdf"] = {}
    for c, m in ds.maps.items():
        lo, hi = (pdf_ranges or {}).get(c) or _pdf_range(m)
        out["pdf"][c] = timed("pdf", lambda m=m, lo=lo, hi=hi: S.one_point_pdf(
            m, bins=np.linspace(lo, hi, opts.pdf_bins + 1)))
    out["pdf_ranges"] = {c: _edges_range(out["pdf"][c][0]) for c in out["pdf"]}
    out["minkowski"] = {c: timed("minkowski", lambda c=c, m=m: S.minkowski_tiles(
        m, opts.thresholds(), tile=opts.mf_tile, n_tiles=opts.mf_tiles,
        transform=lambda x, c=c: normalize(x, c))) for c, m in ds.maps.items()}
    out["counts"] = {
        c: timed("counts", lambda m=m: S.source_counts(m, opts.flux_edges(), nu_ghz=opts.frequency))
        for c, m in ds.maps.items() if c in SOURCES}
    blmax = min(opts.bispectrum_lmax, lmax)
    edges = S.default_edges(blmax, opts.bispectrum_bins, lmin=20)
    out["bispectrum"] = {c: timed("bispectrum", lambda a=a: S.bispectrum(
        None, edges, alm=_resize(a, lmax, blmax))) for c, a in alms.items()}
    sq_edges = S.default_edges(blmax, opts.bispectrum_bins, lmin=100)
    out["squeezed"] = {c: timed("squeezed", lambda a=a: S.squeezed_bispectrum(
        None, l1_bin=opts.squeezed_l1, edges=sq_edges, alm=_resize(a, lmax, blmax))) for c, a in alms.items()}
    out["grid_axis"] = {c: timed("grid_axis", lambda m=m: S.grid_axis_power(
        m, patch=opts.grid_patch, dec_max=opts.grid_dec_max, lmax=lmax)) for c, m in ds.maps.items()}
    medges = S.band_edges(lmax, opts.moment_bands)
    out["moments"] = {c: timed("moments", lambda c=c, a=a: S.band_moments(
        alm=a, kappa_alm=None if c == "kappa" else alms.get("kappa"), lmax=lmax, edges=medges))
        for c, a in alms.items()}
    out["pixel_fractions"] = {c: S.source_pixel_fractions(m, opts.frequency)
                              for c, m in ds.maps.items() if c in SOURCES}
    if "kappa" in ds.maps:
        out["lensing"] = timed("lensing", lambda: lensing_statistics(ds, opts, lmax))
    return out


def gaussian_moments(ref: dict, opts: Options, timings: dict | None = None) -> dict:
    """Band moments of the Gaussian baseline of every component of the reference's statistics: a
    Gaussian (kappa, X) pair with the reference's C^kk, C^kX, C^XX (X alone where there is no kappa),
    drawn with seed ``opts.moment_seed`` + the component's index."""
    t0 = time.perf_counter()
    cl, lmax, out = ref["cl"], ref["lmax"], {}
    for i, c in enumerate(ref["components"]):
        pair = c != "kappa" and "kappa" in ref["components"]
        gk, gx = S.gaussian_pair_alm(cl["kappaxkappa"] if pair else None, cl[f"kappax{c}"] if pair else None,
                                     cl[f"{c}x{c}"], lmax=lmax, seed=opts.moment_seed + i)
        out[c] = S.band_moments(alm=gx, kappa_alm=gk, lmax=lmax, edges=ref["moments"][c]["edges"])
    if timings is not None:
        timings["moments"] = timings.get("moments", 0.0) + time.perf_counter() - t0
    return out


def moment_comparison(main: dict, ref: dict, gauss: dict) -> dict:
    """Per component shared by both skies: :func:`mmdl.stats.compare_moments` of the realization's band
    moments against the reference's, with the Gaussian baseline's."""
    return {c: S.compare_moments(main["moments"][c], ref["moments"][c], gauss[c])
            for c in main["components"] if c in ref["components"] and c in gauss}


def _edges_range(centres):
    w = centres[1] - centres[0]
    return float(centres[0] - w / 2), float(centres[-1] + w / 2)


def _pdf_range(m):
    x = np.asarray(m, dtype=float)
    x = x / x.std()
    lo, hi = np.quantile(x[::7], [1e-5, 1 - 1e-5]) if x.size > 1e6 else (x.min(), x.max())
    return float(min(lo, -1.0)), float(max(hi, 1.0))


def _resize(alm, lmax_in, lmax_out):
    return alm if lmax_in == lmax_out else hp.resize_alm(alm, lmax_in, lmax_in, lmax_out, lmax_out)


def _equatorial_patch(m, size_deg):
    """The ``size_deg`` x ``size_deg`` equatorial patch of a full-sky CAR ndmap (pixels square at the
    equator)."""
    res = abs(m.wcs.wcs.cdelt[1])
    n = round(size_deg / res)
    ny = m.shape[-2]
    y0 = ny // 2 - n // 2
    return m[..., y0:y0 + n, :n]


def _apodization(shape, width_px):
    def taper(n):
        x = np.arange(n) + 0.5
        d = np.minimum(x, n - x)
        return np.where(d < width_px, 0.5 * (1 - np.cos(np.pi * d / width_px)), 1.0)

    return taper(shape[0])[:, None] * taper(shape[1])[None, :]


def lensing_statistics(ds: Dataset, opts: Options, lmax_kappa: int | None = None) -> dict:
    """Quadratic-estimator lensing on an apodized equatorial patch: a Gaussian unlensed CMB (fixed
    seed) lensed by the dataset's kappa, paper noise and beam; cross spectrum of the reconstruction
    with the input kappa, and the percent bias from adding each foreground (and all) at 148 GHz."""
    kap = _equatorial_patch(ds.maps["kappa"], opts.lens_patch_deg)
    res_arcmin = abs(kap.wcs.wcs.cdelt[1]) * 60
    w = _apodization(kap.shape, opts.lens_apod_deg * 60 / res_arcmin)
    kap_w = enmap.ndmap(np.asarray(kap) * w, kap.wcs)
    nyq = np.pi / (res_arcmin * np.pi / 180 / 60)
    lmax = int(min(PAPER["lmax"], 0.9 * nyq))
    th = theory_spectra(max(6000, 2 * lmax))
    t = enmap.rand_map(kap.shape, kap.wcs, th["unlensed_tt"][None, None], seed=opts.lens_seed)
    lensed = S.lens_patch(t, kap_w)
    lmax_out = min(2000, lmax, int(0.9 * lmax_kappa) if lmax_kappa else lmax)  # the products' band limit
    edges = np.unique(np.round(np.geomspace(40, lmax_out, 13)).astype(int))
    rec = {"lmax_cmb": lmax, "lmin_cmb": PAPER["lmin"], "patch_deg": opts.lens_patch_deg, "edges": edges}

    def reconstruct(extra=None):
        sky = np.asarray(lensed) + (0 if extra is None else extra * w)
        obs = S.observe(enmap.ndmap(sky, kap.wcs), seed=opts.lens_seed + 1)
        kh, norm = S.reconstruct_kappa(enmap.ndmap(obs, kap.wcs), th["lensed_tt"], lmax=lmax,
                                       norm=rec.get("norm"))
        rec["norm"] = norm
        lc, cross, auto = S.reconstruction_cross(kh, kap_w, edges)
        return lc, cross, auto

    lc, cross, auto = reconstruct()
    rec.update({"L": lc, "cross": cross, "auto": auto, "bias": {}})
    fgs = {c: np.asarray(_equatorial_patch(ds.maps[c], opts.lens_patch_deg))
           for c in FOREGROUNDS if c in ds.maps}
    for c, f in fgs.items():
        rec["bias"][c] = S.foreground_bias(reconstruct(f)[1], cross)
    if len(fgs) > 1:
        rec["bias"]["all"] = S.foreground_bias(reconstruct(sum(fgs.values()))[1], cross)
    rec.pop("norm")
    return rec


def scatter_statistics(seeds, release=None, root=None, components=SCATTER_COMPONENTS,
                       frequency=products.REFERENCE_FREQUENCY_GHZ, reference_cl: dict | None = None,
                       lmax=None) -> dict:
    """Power-spectrum variance over ``seeds`` against Knox (with the reference's C_l when given,
    else the realizations' mean), per component."""
    out = {}
    for comp in components:
        cls = []
        for s in seeds:
            try:
                da = open_product(s, comp, frequency if spec(comp).frequency_axis else None, root=root,
                                  release=release)
            except ValueError:
                cls = None
                break
            cls.append(S.power_spectrum(da, lmax=lmax))
            lmax = len(cls[-1]) - 1
        if not cls or len(cls) < 2:
            continue
        cls = np.array(cls)
        edges = np.unique(np.round(np.geomspace(10, lmax + 1, 25)).astype(int))
        ref = None if reference_cl is None or comp not in reference_cl else reference_cl[comp][: lmax + 1]
        out[comp] = S.scatter_ratio(cls, edges, cl_theory=ref) | {"n": len(cls)}
    return out


# ----------------------------------------------------------------------------- distances

def distances(main: dict, ref: dict, lrange=None) -> list[dict]:
    """Summary distances between the statistics of the realization (``main``) and the reference."""
    rows = []
    lmax = min(main["lmax"], ref["lmax"])
    lo, hi = lrange or (max(100, lmax // 20), lmax)

    def add(stat, comp, value, what):
        rows.append({"statistic": stat, "component": comp, "value": float(value), "measure": what})

    for c in main["components"]:
        if c not in ref["components"]:
            continue
        a, b = main["cl"][f"{c}x{c}"][: lmax + 1], ref["cl"][f"{c}x{c}"][: lmax + 1]
        edges = np.unique(np.round(np.geomspace(lo, hi + 1, 21)).astype(int))
        _, ab = S.bin_spectrum(a, edges)
        _, bb = S.bin_spectrum(b, edges)
        add("power spectrum", c, np.nanmean(np.abs(ab / bb - 1)),
            f"mean |dC_l/C_l|, l in [{lo}, {hi}], 20 log bins")
        d = S.pdf_distances(np.linspace(*main["pdf_ranges"][c], len(main["pdf"][c][0]) + 1),
                            main["pdf"][c][1], ref["pdf"][c][1])
        add("one-point PDF", c, d["ks"], "KS distance (max |dCDF|)")
        add("one-point PDF", c, d["l1"], "L1 distance (int |dp| dx)")
        md = S.minkowski_distance(main["minkowski"][c], ref["minkowski"][c])
        for k in ("F", "U", "chi"):
            add(f"Minkowski {k}", c, md[k], "max |dV| / max |V_ref|")
        if c in main["counts"] and c in ref["counts"]:
            na, nb = main["counts"][c][1], ref["counts"][c][1]
            ok = (main["counts"][c][3] >= 10) & (ref["counts"][c][3] >= 10)
            if ok.any():
                add("source counts", c, np.mean(np.abs(np.log(na[ok] / nb[ok]))),
                    "mean |ln(N/N_ref)|, bins with >= 10 sources")
        if c in main["bispectrum"] and c in ref["bispectrum"]:
            add("bispectrum", c, S.bispectrum_distance(main["bispectrum"][c], ref["bispectrum"][c],
                                                       main["cl"][f"{c}x{c}"], ref["cl"][f"{c}x{c}"]),
                "rms of dB / sigma_B over bin triplets (Gaussian errors of both; "
                "~1 for statistically equal skies)")
    for c in main["components"]:
        if c == "kappa" or c not in ref["components"] or "kappa" not in ref["components"]:
            continue
        ra = S.cross_correlation(main["cl"][f"kappax{c}"], main["cl"]["kappaxkappa"], main["cl"][f"{c}x{c}"])
        rb = S.cross_correlation(ref["cl"][f"kappax{c}"], ref["cl"]["kappaxkappa"], ref["cl"][f"{c}x{c}"])
        edges = np.unique(np.round(np.geomspace(lo, hi + 1, 21)).astype(int))
        _, ra_b = S.bin_spectrum(ra[: lmax + 1], edges)
        _, rb_b = S.bin_spectrum(rb[: lmax + 1], edges)
        add("cross-correlation r_l", f"kappa x {c}", np.nanmax(np.abs(ra_b - rb_b)),
            f"max |dr_l|, l in [{lo}, {hi}], 20 log bins")
    if "lensing" in main and "lensing" in ref:
        a, b = main["lensing"], ref["lensing"]
        add("lensing reconstruction", "kappa", np.mean(np.abs(a["cross"] / b["cross"] - 1)),
            "mean |dC_L^(k_hat k) / C_L| over L bins")
        for c in a["bias"]:
            if c in b["bias"]:
                add("lensing foreground bias", c, np.mean(np.abs(a["bias"][c] - b["bias"][c])),
                    "mean |d bias| [percentage points]")
    return rows


# ----------------------------------------------------------------------------- figures

def _plt():
    matplotlib.use("Agg")
    return plt


def _layout(fig, wspace=0.45, hspace=0.5):
    """Fixed margins sized for the labels (tight_layout costs more than the rest of the report)."""
    w, h = fig.get_size_inches()
    fig.subplots_adjust(left=min(0.3, 0.75 / w), right=0.98, bottom=min(0.3, 0.55 / h),
                        top=1 - min(0.2, 0.35 / h), wspace=wspace, hspace=hspace)


def _grid(n, ncols=5, size=(3.2, 2.8), rows=1, sharex=False):
    plt = _plt()
    fig, axes = plt.subplots(rows, n, figsize=(size[0] * n, size[1] * rows), squeeze=False, sharex=sharex)
    return fig, axes


def _legend_labels(labels):
    return labels.get("main", "realization"), labels.get("ref", "reference")


def _downsample(m, factor):
    ny, nx = (m.shape[0] // factor) * factor, (m.shape[1] // factor) * factor
    return np.asarray(m)[:ny, :nx].reshape(ny // factor, factor, nx // factor, factor).mean((1, 3))


def mollweide_image(m, width: int = 800) -> np.ndarray:
    """Reproject a full-sky CAR ndmap onto a Mollweide image (``width`` x ``width``/2, RA increasing to the
    left, centred on RA = 0; NaN outside the ellipse), by nearest-pixel lookup of the inverse projection."""
    h = width // 2
    x = (np.arange(width) + 0.5) / width * 4 * np.sqrt(2) - 2 * np.sqrt(2)
    y = (np.arange(h) + 0.5) / h * 2 * np.sqrt(2) - np.sqrt(2)
    xx, yy = np.meshgrid(x, y)
    theta = np.arcsin(np.clip(yy / np.sqrt(2), -1, 1))
    lat = np.arcsin(np.clip((2 * theta + np.sin(2 * theta)) / np.pi, -1, 1))
    with np.errstate(divide="ignore", invalid="ignore"):
        lon = np.pi * xx / (2 * np.sqrt(2) * np.cos(theta))
    inside = np.abs(lon) <= np.pi
    ra = -np.where(inside, lon, 0.0)
    pix = enmap.sky2pix(m.shape, m.wcs, np.array([lat.ravel(), ra.ravel()]))
    iy = np.clip(np.round(pix[0]).astype(int), 0, m.shape[-2] - 1)
    ix = np.round(pix[1]).astype(int) % m.shape[-1]
    img = np.asarray(m)[iy, ix].reshape(lat.shape).astype(float)
    img[~inside] = np.nan
    return img


def _mollweide(ax, m, vmin, vmax, cmap):
    """A full-sky CAR map drawn as a Mollweide image on plain axes (block-averaged to ~0.25 degree)."""
    res = abs(m.wcs.wcs.cdelt[1])
    f = max(1, round(0.25 / res))
    if f > 1:
        small = _downsample(m, f)
        sub = enmap.ndmap(small, m[..., ::f, ::f].wcs)
        # block means are centred half a block off the strided pixel centres
        sub.wcs.wcs.crpix -= 0.5 * (f - 1) / f
        m = sub
    im = ax.imshow(mollweide_image(m), origin="lower", vmin=vmin, vmax=vmax, cmap=cmap,
                   interpolation="nearest", extent=(2 * np.sqrt(2), -2 * np.sqrt(2), -np.sqrt(2), np.sqrt(2)))
    t = np.linspace(0, 2 * np.pi, 200)
    ax.plot(2 * np.sqrt(2) * np.cos(t), np.sqrt(2) * np.sin(t), color="k", lw=0.6)
    ax.set_axis_off()
    ax.set_aspect("equal")
    return im


def plot_maps(datasets: dict, labels: dict):
    """The paper's map figure: per component, Mollweide views and 1x1 degree equatorial zooms."""
    plt = _plt()
    comps = [c for c in COMPONENTS if any(c in d.maps for d in datasets.values())]
    keys = [k for k in ("ref", "main") if k in datasets]
    fig = plt.figure(figsize=(6.4 * len(keys), 2.7 * len(comps)))
    cmaps = {"kappa": "RdBu_r", "ksz": "RdBu_r", "tsz": "magma", "cib": "inferno", "radio": "inferno"}
    for i, c in enumerate(comps):
        vals = [np.asarray(d.maps[c]) for d in datasets.values() if c in d.maps]
        if c in SOURCES:  # sparse: scale by the bright pixels
            pos = vals[0][vals[0] > 0]
            lo, hi = 0.0, float(np.quantile(pos, 0.9)) if pos.size else 1.0
        elif c == "tsz":  # a decrement at low frequency, an increment above 217 GHz: scale by the haloes
            v = vals[0][::3, ::3]
            lo, hi = min(float(np.quantile(v, 0.001)), 0.0), max(float(np.quantile(v, 0.999)), 0.0)
        else:
            lo, hi = np.quantile(vals[0][::7, ::7], [0.005, 0.995])
        if c in ("kappa", "ksz"):
            lo, hi = -max(abs(lo), abs(hi)), max(abs(lo), abs(hi))
        for j, k in enumerate(keys):
            ds = datasets[k]
            ax = fig.add_subplot(len(comps), 2 * len(keys), 2 * len(keys) * i + 2 * j + 1)
            if c not in ds.maps:
                ax.set_axis_off()
                ax.text(0.5, 0.5, f"{labels[k]}: no {LABELS[c]}", ha="center", va="center", fontsize=9,
                        transform=ax.transAxes)
                continue
            im = _mollweide(ax, ds.maps[c], lo, hi, cmaps[c])
            ax.set_title(f"{labels[k]} {LABELS[c]}", fontsize=9)
            zoom = fig.add_subplot(len(comps), 2 * len(keys), 2 * len(keys) * i + 2 * j + 2)
            m = ds.maps[c]
            res = abs(m.wcs.wcs.cdelt[1])
            n = max(2, round(1.0 / res))
            y0 = m.shape[0] // 2 - n // 2
            zoom.imshow(np.asarray(m)[y0:y0 + n, :n], origin="lower", vmin=lo, vmax=hi, cmap=cmaps[c],
                        extent=(0, n * res, -n * res / 2, n * res / 2), interpolation="nearest")
            zoom.set_xlabel("RA offset [deg]", fontsize=8)
            zoom.set_ylabel("Dec [deg]", fontsize=8)
            zoom.set_title("1x1 deg zoom", fontsize=8)
            zoom.tick_params(labelsize=7)
            cb = fig.colorbar(im, ax=zoom, fraction=0.046, pad=0.04)
            cb.set_label(UNITS[c] or "dimensionless", fontsize=8)
            cb.ax.tick_params(labelsize=7)
    fig.subplots_adjust(left=0.03, right=0.94, bottom=0.04, top=0.97, wspace=0.45, hspace=0.4)
    return fig


def sky_cutout(m, dec_deg: float, size_deg: float):
    """The ``size_deg`` x ``size_deg`` (on the sky) cutout of a full-sky CAR ndmap centred on RA = 0 and
    ``dec_deg``: (array, (dy, dx) pixel size [arcmin], extent (RA offset left, right, dec lo, hi) [deg]
    with RA increasing to the left). The box shrinks to stay within the poles and the map."""
    ny, nx = m.shape[-2:]
    res_y, res_x = abs(m.wcs.wcs.cdelt[1]), abs(m.wcs.wcs.cdelt[0])
    half = min(size_deg / 2, 90 - abs(dec_deg) - res_y)
    dec = np.degrees(geometry.row_dec((ny, nx), m.wcs))
    rows = np.flatnonzero(np.abs(dec - dec_deg) < half)
    cosd = float(np.cos(np.radians(dec_deg)))
    ncol = min(nx, max(2, round(2 * half / cosd / res_x)))
    c0 = round(float(enmap.sky2pix((ny, nx), m.wcs, np.radians([dec_deg, 0.0]))[1])) - ncol // 2
    cols = np.arange(c0, c0 + ncol) % nx
    cut = np.asarray(m)[rows[0]:rows[-1] + 1][:, cols]
    w = ncol * res_x * cosd / 2
    ext = (w, -w, float(dec[rows[0]] - res_y / 2), float(dec[rows[-1]] + res_y / 2))
    return cut, (res_y * 60, res_x * 60 * cosd), ext


def _diverging_limits(values, symmetric):
    """(vmin, vmax) around 0 from pooled values: symmetric for fields with no sign, else the 0.1 and
    99.9 percentiles, each side at least 2 % of the other so that both signs stay visible."""
    v = np.concatenate([np.ravel(x) for x in values])
    lo, hi = np.quantile(v, [0.001, 0.999]) if v.size else (-1.0, 1.0)
    if symmetric:
        a = max(abs(lo), abs(hi)) or 1.0
        return -a, a
    a = max(abs(lo), abs(hi)) or 1.0
    return min(lo, -0.02 * a), max(hi, 0.02 * a)


def plot_cutouts(datasets: dict, labels: dict, stats: dict, opts: Options):
    """Realization and reference side by side: the same cutouts of every component at each of
    ``opts.cutout_decs``, one shared diverging colour scale per component (0 white: negative source
    pixels and a tSZ that is not a decrement show), the cutout's own grid-axis ratio in each title
    and the sky's (mean over patches +- scatter) on the row label."""
    plt = _plt()
    comps = [c for c in COMPONENTS if any(c in d.maps for d in datasets.values())]
    keys = [k for k in ("main", "ref") if k in datasets]
    decs = list(opts.cutout_decs)
    ncol = len(decs) * len(keys)
    fig = plt.figure(figsize=(2.5 * ncol + 0.9, 2.55 * len(comps)))
    gs = fig.add_gridspec(len(comps), ncol + 1, width_ratios=[1.0] * ncol + [0.06], left=0.07, right=0.95,
                          bottom=0.03, top=0.95, wspace=0.35, hspace=0.55)
    axes = np.array([[fig.add_subplot(gs[i, j]) for j in range(ncol)] for i in range(len(comps))])
    for i, c in enumerate(comps):
        cuts = {(k, d): sky_cutout(datasets[k].maps[c], d, opts.cutout_deg)
                for k in keys for d in decs if c in datasets[k].maps}
        vmin, vmax = _diverging_limits([cut[0] for cut in cuts.values()], c in ("kappa", "ksz"))
        norm = TwoSlopeNorm(vcenter=0.0, vmin=vmin, vmax=vmax)
        im = None
        for j, (d, k) in enumerate((d, k) for d in decs for k in keys):
            ax = axes[i, j]
            if (k, d) not in cuts:
                ax.set_axis_off()
                ax.text(0.5, 0.5, f"{labels[k]}: no {LABELS[c]}", ha="center", va="center", fontsize=8,
                        transform=ax.transAxes)
                continue
            cut, px, ext = cuts[(k, d)]
            r = S.axis_power_ratio(cut, px, lmax=stats[k]["lmax"]) if np.ptp(cut) > 0 else float("nan")
            im = ax.imshow(cut, origin="lower", extent=ext, cmap="RdBu_r", norm=norm, interpolation="nearest")
            rtxt = f"{r:.2f}" if np.isfinite(r) else "n/a"
            ax.set_title(f"{labels[k]}\ndec {d:+.0f}: grid-axis {rtxt}", fontsize=7)
            ax.tick_params(labelsize=6)
            if j == 0:
                ga = {kk: stats[kk]["grid_axis"].get(c) for kk in keys if c in stats[kk]["grid_axis"]}
                txt = "\n".join(f"{'ref' if kk == 'ref' else 'real'} {g['ratio']:.2f}+-{g['scatter']:.2f}"
                                 for kk, g in ga.items())
                ax.set_ylabel(f"{LABELS[c]}\ngrid-axis (sky)\n{txt}", fontsize=7)
        if im is not None:
            cb = fig.colorbar(im, cax=fig.add_subplot(gs[i, ncol]))
            cb.set_label(UNITS[c] or "dimensionless", fontsize=7)
            cb.ax.tick_params(labelsize=6)
    return fig


MOMENT_LABELS = {"skewness": "skewness", "kurtosis": "kurtosis",
                 "x2k": r"$\langle X^2\kappa\rangle/\sigma_X^2\sigma_\kappa$",
                 "xk2": r"$\langle X\kappa^2\rangle/\sigma_X\sigma_\kappa^2$"}


def plot_moments(main: dict, ref: dict | None, gauss: dict | None, labels: dict):
    """Band moments per component (columns) and moment (rows): realization solid, reference dashed,
    the Gaussian baseline dotted with the reference's Gaussian 1-sigma band around 0."""
    comps = main["components"]
    names = ("skewness", "kurtosis", "x2k", "xk2")
    fig, axes = _grid(len(comps), rows=len(names), size=(3.2, 2.1))
    lm, lr = _legend_labels(labels)
    for i, c in enumerate(comps):
        for r, k in enumerate(names):
            ax = axes[r, i]
            drawn = False
            for key, st, lab in (("main", main, lm), ("ref", ref, lr)):
                mo = None if st is None else st["moments"].get(c)
                if mo is None or k not in mo:
                    continue
                ax.semilogx(mo["l"], mo[k], marker="o", ms=3, label=lab, **STYLE[key])
                drawn = True
                if key == "ref":
                    sig = np.sqrt(mo["variance"][k])
                    ax.fill_between(mo["l"], -sig, sig, color="gray", alpha=0.3, lw=0)
            g = None if gauss is None else gauss.get(c)
            if g is not None and k in g:
                ax.semilogx(g["l"], g[k], ls=":", color="k", marker=".", label="Gaussian baseline")
            if not drawn:
                ax.set_axis_off()
                continue
            ax.axhline(0, color="gray", lw=0.6)
            ax.set_ylabel(MOMENT_LABELS[k], fontsize=8)
            if r == 0:
                ax.set_title(LABELS[c], fontsize=10)
                ax.legend(fontsize=6)
            if r == len(names) - 1 or k == "kurtosis" and c == "kappa":
                ax.set_xlabel(r"band $\ell$")
    _layout(fig)
    return fig


def plot_power_spectra(main: dict, ref: dict | None, labels: dict):
    """D_l = l(l+1) C_l / 2 pi per component (top) and the ratio to the reference (bottom)."""
    comps = main["components"]
    fig, axes = _grid(len(comps), rows=2 if ref else 1, size=(3.4, 2.9))
    lm, lr = _legend_labels(labels)
    for i, c in enumerate(comps):
        ax = axes[0, i]
        for key, st, lab in (("main", main, lm), ("ref", ref, lr)):
            if st is None or c not in st["components"]:
                continue
            cl = st["cl"][f"{c}x{c}"]
            ell = np.arange(len(cl))
            edges = np.unique(np.round(np.geomspace(2, len(cl), 40)).astype(int))
            lc, cb = S.bin_spectrum(cl, edges)
            ax.loglog(lc, lc * (lc + 1) * cb / (2 * np.pi), label=lab, **STYLE[key])
            if key == "main":
                ax.set_xlim(2, ell[-1])
        ax.set_title(LABELS[c] + (" (148 GHz)" if c in ("tsz", "cib", "radio") else ""), fontsize=10)
        ax.set_xlabel(r"$\ell$")
        ax.set_ylabel(r"$\ell(\ell+1)C_\ell/2\pi$" + (f" [{UNITS[c]}$^2$]" if UNITS[c] else ""))
        ax.legend(fontsize=7)
        if ref is not None:
            ax2 = axes[1, i]
            if c in ref["components"]:
                n = min(len(main["cl"][f"{c}x{c}"]), len(ref["cl"][f"{c}x{c}"]))
                edges = np.unique(np.round(np.geomspace(2, n, 40)).astype(int))
                lc, a = S.bin_spectrum(main["cl"][f"{c}x{c}"][:n], edges)
                _, b = S.bin_spectrum(ref["cl"][f"{c}x{c}"][:n], edges)
                ax2.semilogx(lc, a / b, "k-")
                ax2.axhline(1, color="gray", lw=0.8)
                ax2.set_ylim(0.5, 1.5)
            else:
                ax2.text(0.5, 0.5, "no reference", ha="center", transform=ax2.transAxes)
            ax2.set_xlabel(r"$\ell$")
            ax2.set_ylabel(r"$C_\ell / C_\ell^{\rm ref}$")
    _layout(fig)
    return fig


def plot_cross_correlation(main: dict, ref: dict | None, labels: dict):
    """r_l = C^{kappa X} / sqrt(C^kk C^XX) for X in the foregrounds."""
    comps = [c for c in main["components"] if c != "kappa"] if "kappa" in main["components"] else []
    fig, axes = _grid(max(1, len(comps)), size=(3.4, 2.9))
    lm, lr = _legend_labels(labels)
    for i, c in enumerate(comps):
        ax = axes[0, i]
        for key, st, lab in (("main", main, lm), ("ref", ref, lr)):
            if st is None or c not in st["components"] or "kappa" not in st["components"]:
                continue
            cl = st["cl"]
            edges = np.unique(np.round(np.geomspace(2, len(cl["kappaxkappa"]), 30)).astype(int))
            lc, x = S.bin_spectrum(cl[f"kappax{c}"], edges)
            _, a = S.bin_spectrum(cl["kappaxkappa"], edges)
            _, b = S.bin_spectrum(cl[f"{c}x{c}"], edges)
            ax.semilogx(lc, S.cross_correlation(x, a, b), label=lab, **STYLE[key])
        ax.axhline(0, color="gray", lw=0.6)
        ax.set_ylim(-1, 1)
        ax.set_title(r"$\kappa$ x " + LABELS[c], fontsize=10)
        ax.set_xlabel(r"$\ell$")
        ax.set_ylabel(r"$r_\ell$")
        ax.legend(fontsize=7)
    _layout(fig)
    return fig


def plot_pdfs(main, ref, labels):
    comps = main["components"]
    fig, axes = _grid(len(comps), size=(3.2, 2.8))
    lm, lr = _legend_labels(labels)
    for i, c in enumerate(comps):
        ax = axes[0, i]
        for key, st, lab in (("main", main, lm), ("ref", ref, lr)):
            if st is None or c not in st["pdf"]:
                continue
            x, p = st["pdf"][c]
            ax.semilogy(x, np.where(p > 0, p, np.nan), label=lab, **STYLE[key])
        ax.set_title(LABELS[c], fontsize=10)
        ax.set_xlabel(r"pixel value / $\sigma$")
        ax.set_ylabel("PDF")
        ax.legend(fontsize=7)
    _layout(fig)
    return fig


def plot_minkowski(main, ref, labels):
    comps = main["components"]
    fig, axes = _grid(len(comps), rows=3, size=(3.2, 2.4))
    lm, lr = _legend_labels(labels)
    names = {"F": "F (area fraction)", "U": r"U [deg$^{-1}$]", "chi": r"$\chi$ [deg$^{-2}$]"}
    for i, c in enumerate(comps):
        for r, k in enumerate(("F", "U", "chi")):
            ax = axes[r, i]
            for key, st, lab in (("main", main, lm), ("ref", ref, lr)):
                if st is None or c not in st["minkowski"]:
                    continue
                mf = st["minkowski"][c]
                ax.plot(mf["threshold"], mf[k], label=lab, **STYLE[key])
            ax.set_ylabel(names[k], fontsize=8)
            if r == 0:
                ax.set_title(LABELS[c] + " (network units)", fontsize=9)
                ax.legend(fontsize=7)
            if r == 2:
                ax.set_xlabel("threshold [normalised units]")
    _layout(fig)
    return fig


def plot_counts(main, ref, labels, frequency=products.REFERENCE_FREQUENCY_GHZ):
    comps = [c for c in SOURCES if c in main["counts"]]
    fig, axes = _grid(max(1, len(comps)), size=(3.8, 3.0))
    lm, lr = _legend_labels(labels)
    for i, c in enumerate(comps):
        ax = axes[0, i]
        for key, st, lab in (("main", main, lm), ("ref", ref, lr)):
            if st is None or c not in st["counts"]:
                continue
            s, _, per_bin, _ = st["counts"][c]
            ax.loglog(s, np.where(per_bin > 0, per_bin, np.nan), label=lab, drawstyle="steps-mid",
                      **STYLE[key])
        ax.set_title(f"{LABELS[c]} sources, {frequency} GHz", fontsize=10)
        ax.set_xlabel("S [mJy]")
        ax.set_ylabel(r"N per deg$^2$ per flux bin")
        ax.legend(fontsize=7)
    _layout(fig)
    return fig


def _bispec_sign(c):
    # the paper plots -B for tSZ and |B| for kSZ
    return {"tsz": -1.0}.get(c, 1.0)


def plot_bispectra(main, ref, labels, squeezed=False):
    key_stat = "squeezed" if squeezed else "bispectrum"
    comps = main["components"]
    fig, axes = _grid(len(comps), size=(3.3, 2.9))
    lm, lr = _legend_labels(labels)
    for i, c in enumerate(comps):
        ax = axes[0, i]
        for key, st, lab in (("main", main, lm), ("ref", ref, lr)):
            if st is None or c not in st[key_stat]:
                continue
            r = st[key_stat][c]
            if squeezed:
                lc, b = r["l"], r["B"]
            else:
                edges = np.geomspace(r["l"].min() * 0.99, r["l"].max() * 1.01, 12)
                lc, b = S.bin_by_l(r, edges)
            y = np.abs(b) if c == "ksz" else _bispec_sign(c) * b
            ax.loglog(lc, np.where(y > 0, y, np.nan), marker="o", ms=3, label=lab, **STYLE[key])
        pre = {"tsz": r"$-B$", "ksz": r"$|B|$"}.get(c, r"$B$")
        ax.set_ylabel(pre + (f" [{UNITS[c]}$^3$ sr$^2$]" if UNITS[c] else r" [sr$^2$]"), fontsize=8)
        ax.set_xlabel(r"$\ell_2 = \ell_3$" + f" ($\\ell_1$ = {main[key_stat][c]['l1']:.0f})"
                      if squeezed and c in main[key_stat]
                      else r"$\ell = \sqrt{\ell_1^2+\ell_2^2+\ell_3^2}$", fontsize=8)
        ax.set_title(LABELS[c], fontsize=10)
        ax.legend(fontsize=7)
    _layout(fig)
    return fig


def plot_lensing(main, ref, labels):
    """Left: C_L^{kappa_hat kappa} (no foregrounds) against C_L^kk; right: percent foreground bias."""
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9.5, 3.4))
    lm, lr = _legend_labels(labels)
    for key, st, lab in (("main", main, lm), ("ref", ref, lr)):
        if st is None or "lensing" not in st:
            continue
        rec = st["lensing"]
        a1.loglog(rec["L"], rec["cross"], marker="o", ms=3, label=f"{lab}: " + r"$C_L^{\hat\kappa\kappa}$",
                  **STYLE[key])
        a1.loglog(rec["L"], rec["auto"], alpha=0.5, label=f"{lab}: " + r"$C_L^{\kappa\kappa}$ (input)",
                  **STYLE[key])
        for c, b in rec["bias"].items():
            a2.semilogx(rec["L"], b, label=f"{lab}: {LABELS.get(c, c)}",
                        **(STYLE[key] | {"color": FG_COLORS[c]}))
    L = np.arange(2, 3001)
    a1.loglog(L, theory_spectra(3000)["kk"][2:], color="gray", lw=0.8, label=r"theory $C_L^{\kappa\kappa}$")
    a1.set_xlabel("L")
    a1.set_ylabel(r"$C_L$")
    a1.set_title("TT quadratic estimator x input kappa", fontsize=10)
    a1.legend(fontsize=6)
    for ax in (a1, a2):
        ax.xaxis.set_minor_formatter(NullFormatter())
    a2.axhline(0, color="gray", lw=0.6)
    a2.set_xlabel("L")
    a2.set_ylabel("bias [%]")
    a2.set_title("foreground bias at 148 GHz", fontsize=10)
    a2.legend(fontsize=6, ncol=2)
    _layout(fig)
    return fig


def plot_scatter(scatter: dict):
    comps = list(scatter)
    fig, axes = _grid(max(1, len(comps)), rows=2, size=(3.6, 2.8))
    for i, c in enumerate(comps):
        s = scatter[c]
        ax = axes[0, i]
        ax.loglog(s["ell"], s["var"], "b-", label=f"{s['n']} realizations")
        ax.loglog(s["ell"], s["knox"], "k--", label="Knox")
        ax.set_title(LABELS[c], fontsize=10)
        ax.set_xlabel(r"$\ell$")
        ax.set_ylabel(r"Var($C_\ell$) (binned)")
        ax.legend(fontsize=7)
        ax2 = axes[1, i]
        ax2.semilogx(s["ell"], s["ratio"], "b-")
        ax2.fill_between(s["ell"], 1 - s["ratio_err"], 1 + s["ratio_err"], color="gray", alpha=0.3)
        ax2.axhline(1, color="k", lw=0.6)
        ax2.set_xlabel(r"$\ell$")
        ax2.set_ylabel("variance / Knox")
    _layout(fig)
    return fig


# ----------------------------------------------------------------------------- the page

FIGURES = (
    ("maps.png", ("Maps at 148 GHz: Mollweide views and 1x1 degree equatorial zooms "
                  "(the paper's map figure).")),
    ("cutouts.png", ("Realization and reference side by side: the same cutouts of every component at three "
                     "declinations, one colour scale per component (0 white, negative blue), the cutout's "
                     "grid-axis power ratio in each title and the sky's on the row label.")),
    ("moments.png", ("Band-filtered skewness, kurtosis and cross-moments with kappa; dotted: the Gaussian "
                     "baseline, grey: the reference's Gaussian 1-sigma band.")),
    ("power_spectra.png", "Auto power spectra and their ratio to the reference."),
    ("cross_correlation.png", "Cross-correlation coefficients of kappa with the foregrounds."),
    ("pdf.png", "One-point PDFs of the maps divided by their standard deviation."),
    ("minkowski.png", ("Minkowski functionals F, U, chi of the network-normalised maps, averaged over "
                      "128-pixel tiles within 10 degrees of the equator.")),
    ("source_counts.png", "Source number counts per square degree per flux bin."),
    ("bispectrum.png", "Binned bispectra against l = sqrt(l1^2 + l2^2 + l3^2)."),
    ("bispectrum_squeezed.png", "Squeezed bispectra: l1 fixed, l2 = l3."),
    ("lensing.png", ("Temperature quadratic-estimator lensing: cross spectrum with the input kappa and the "
                    "percent bias from adding foregrounds.")),
    ("scatter.png", "Realization scatter: power-spectrum variance over the seeds against the Knox formula."),
)


def _pm(g):
    return f"{g['ratio']:.3f} +- {g['scatter']:.3f} ({g['n_patches']} patches)" if g else "-"


def check_tables(main: dict, ref: dict | None, moments: dict | None, labels: dict,
                 frequency: int = products.REFERENCE_FREQUENCY_GHZ) -> list:
    """The HTML tables of the checks that spectra and PDFs cannot be tuned to pass: (title, note,
    header, rows) for the grid-axis power, the band moments against the Gaussian baseline and the
    source-map pixel fractions."""
    lm, lr = _legend_labels(labels)
    tables = []
    comps = main["components"]
    ga = main["grid_axis"]
    gb = {} if ref is None else ref["grid_axis"]
    g0 = next(iter(ga.values()))
    tables.append((
        "Grid-axis power (stripes, tile seams)",
        (f"FFT power on the grid axes (|kx| <= 1 or |ky| <= 1) over the off-axis power at the same |l|, "
         f"isotropically tapered {g0['patch']}-px patches within |dec| < {g0['dec_max']:g} deg, l in "
         f"[{g0['lmin']:.0f}, {g0['lmax']:.0f}]: ~1 for isotropic statistics; value +- scatter over "
         f"patches (the error of the mean is scatter / sqrt(patches))."),
        ["component", lm, lr],
        [[c, _pm(ga.get(c)), _pm(gb.get(c))] for c in comps]))
    if moments:
        tables.append((
            "Band moments against a Gaussian baseline",
            ("Skewness, kurtosis and the cross-moments <X^2 kappa>, <X kappa^2> in multipole bands; "
             "distance: rms over bands and moments of (m - m_ref) / sqrt(2 Var_Gauss,ref) (~1 for two skies "
             "of the same near-Gaussian statistics). Baseline: a Gaussian (kappa, X) pair with the "
             "reference's auto and cross spectra. Closer: distance < baseline's - 3 / sqrt(terms)."),
            ["component", "distance (realization)", "distance (Gaussian baseline)", "margin",
             "closer than Gaussian"],
            [[c, f"{v['distance']:.3g}", f"{v['gaussian_distance']:.3g}", f"{v['margin']:.2f}",
              "yes" if v["closer"] else "no"] for c, v in moments.items()]))
    src = [c for c in SOURCES if c in main["pixel_fractions"]]
    if src:
        rows = []
        for c in src:
            for lab, st in ((lm, main), (lr, ref)):
                f = None if st is None else st["pixel_fractions"].get(c)
                if f is not None:
                    rows.append([c, lab, f"{f['negative']:.4f}", f"{f['nonzero']:.4f}", f"{f['min_mjy']:.3g}",
                                 f"{f['max_mjy']:.3g}"])
        tables.append(("Source-map pixels",
                       ("Fractions of the pixels that are negative and not exactly zero; pixel fluxes in mJy "
                        f"at {frequency} GHz. A binned catalogue has no negative pixels and zeros between "
                        "its sources."),
                       ["component", "sky", "negative fraction", "non-zero fraction", "min [mJy]",
                        "max [mJy]"], rows))
    return tables


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def checks_summary(main: dict, ref: dict | None, moments: dict | None) -> dict:
    """The numbers of :func:`check_tables` for summary.json."""
    out = {}
    for key, st in (("realization", main), ("reference", ref)):
        if st is None:
            continue
        out[key] = {"grid_axis": {c: {k: g[k] for k in ("ratio", "scatter", "error", "n_patches", "patch")}
                                  for c, g in st["grid_axis"].items()},
                    "pixel_fractions": st["pixel_fractions"],
                    "band_moments": {c: {k: v for k, v in mo.items() if k != "variance"}
                                     for c, mo in st["moments"].items()}}
    if moments:
        out["moments_vs_gaussian"] = moments
    return _jsonable(out)


def write_html(out: Path, title: str, rows: list[dict], figures: list[str], notes: list[str],
               meta: dict, tables=()) -> Path:
    caption = dict(FIGURES)
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             ("<style>body{font-family:sans-serif;max-width:1400px;margin:auto}table{border-collapse:collapse}"
             "td,th{border:1px solid #bbb;padding:2px 8px;font-size:90%}td.v{text-align:right}"
             "img{max-width:100%}</style></head><body>"), f"<h1>{html.escape(title)}</h1>"]
    parts.append("<p>" + "<br>".join(f"<b>{html.escape(k)}</b>: {html.escape(str(v))}"
                                     for k, v in meta.items()) + "</p>")
    if notes:
        parts.append("<h2>Notes</h2><ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>")
    if rows:
        parts.append("<h2>Summary distances (realization vs reference)</h2><table><tr><th>statistic</th>"
                     "<th>component</th><th>value</th><th>measure</th></tr>")
        for r in rows:
            parts.append(f"<tr><td>{html.escape(r['statistic'])}</td><td>{html.escape(r['component'])}</td>"
                         f"<td class='v'>{r['value']:.4g}</td><td>{html.escape(r['measure'])}</td></tr>")
        parts.append("</table>")
    for name, note, header, body in tables:
        parts.append(f"<h2>{html.escape(name)}</h2><p>{html.escape(note)}</p><table><tr>"
                     + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>")
        for r in body:
            parts.append("<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in r) + "</tr>")
        parts.append("</table>")
    for f in figures:
        parts.append(f"<h2>{html.escape(f.removesuffix('.png'))}</h2><figure><img src='{html.escape(f)}' "
                     f"alt='{html.escape(f)}'><figcaption>{html.escape(caption.get(f, ''))}</figcaption>"
                     "</figure>")
    parts.append("</body></html>")
    path = out / "index.html"
    path.write_text("\n".join(parts))
    return path


def build_report(seed: int, reference=None, root=None, release: str | None = None, out="report",
                 seeds=None, options: Options | None = None, log=print) -> Path:
    """Compute and draw the report; returns the path of ``index.html`` in ``out``.

    ``reference``: 'RELEASE:SEED', (release, seed) or None (then the figures show the realization
    alone). ``seeds``: realizations of ``release`` for the scatter figure.
    """
    plt = _plt()
    opts = options or Options()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    main_ds = load_dataset(seed, release, root, opts.frequency)
    ref_spec = (parse_reference(reference) if isinstance(reference, str) or reference is None
                else tuple(reference))
    ref_ds = load_dataset(ref_spec[1], ref_spec[0], root, opts.frequency) if ref_spec else None
    labels = {"main": main_ds.label}
    notes = [f"{main_ds.label}: no {c} ({why})" for c, why in main_ds.missing.items()]
    if ref_ds is not None:
        labels["ref"] = ref_ds.label + " (reference)"
        for c, why in ref_ds.missing.items():
            notes.append(f"reference {ref_ds.label} has no {c}: its curves and distances are skipped ({why})")
    lmax = _lmax(main_ds, opts)
    if ref_ds is not None:
        lmax = min(lmax, _lmax(ref_ds, opts))
    timings: dict = {}
    log(f"statistics of {main_ds.label} (lmax {lmax}) ...")
    main = compute_statistics(main_ds, opts, lmax=lmax, timings=timings)
    ref = None
    if ref_ds is not None:
        log(f"statistics of {ref_ds.label} ...")
        ref = compute_statistics(ref_ds, opts, pdf_ranges=main["pdf_ranges"], lmax=lmax)
    if "lensing" in main:
        lens = main["lensing"]
        notes.append(f"lensing: {lens['patch_deg']:.0f}x{lens['patch_deg']:.0f} degree equatorial patch, CMB "
                     f"multipoles [{lens['lmin_cmb']}, {lens['lmax_cmb']}]" +
                     (" (the paper's 3000 is above this resolution's Nyquist limit)"
                      if lens["lmax_cmb"] < 3000 else "")
                     + ", white noise 10 uK-arcmin, 1.3' beam; flat-sky Hu-Okamoto TT estimator."
                     + (" At this resolution the reconstruction is noise-dominated: read its curves and"
                        " distances as a smoke test." if lens["lmax_cmb"] < 1500 else ""))
    datasets = {"main": main_ds} | ({"ref": ref_ds} if ref_ds is not None else {})
    figures = []

    def save(name, fig):
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        figures.append(name)

    save("maps.png", plot_maps(datasets, labels))
    stats = {"main": main} | ({"ref": ref} if ref is not None else {})
    save("cutouts.png", plot_cutouts(datasets, labels, stats, opts))
    gauss = moments = None
    if ref is not None:
        log("Gaussian baseline of the band moments ...")
        gauss = gaussian_moments(ref, opts, timings)
        moments = moment_comparison(main, ref, gauss)
    save("moments.png", plot_moments(main, ref, gauss, labels))
    save("power_spectra.png", plot_power_spectra(main, ref, labels))
    if "kappa" in main["components"] and len(main["components"]) > 1:
        save("cross_correlation.png", plot_cross_correlation(main, ref, labels))
    save("pdf.png", plot_pdfs(main, ref, labels))
    save("minkowski.png", plot_minkowski(main, ref, labels))
    if main["counts"]:
        save("source_counts.png", plot_counts(main, ref, labels, opts.frequency))
    save("bispectrum.png", plot_bispectra(main, ref, labels))
    save("bispectrum_squeezed.png", plot_bispectra(main, ref, labels, squeezed=True))
    if "lensing" in main:
        save("lensing.png", plot_lensing(main, ref, labels))
    else:
        notes.append("lensing: skipped (no kappa map)")
    if seeds:
        log(f"scatter over {len(seeds)} seeds ...")
        ref_cl = None
        if ref is not None:
            ref_cl = {c: ref["cl"][f"{c}x{c}"] for c in ref["components"]}
        sc = scatter_statistics(seeds, release or main_ds.release, root, frequency=opts.frequency,
                                reference_cl=ref_cl, lmax=lmax)
        if sc:
            save("scatter.png", plot_scatter(sc))
            if ref_cl is not None:
                notes.append("scatter: Knox variance from the reference's power spectrum (f_sky = 1)")
        else:
            notes.append("scatter: skipped (fewer than two seeds hold kappa, ksz or cib)")
    rows = distances(main, ref) if ref is not None else []
    (out / "summary.json").write_text(json.dumps({"rows": rows, "notes": notes, "timings_s": timings,
                                                  "checks": checks_summary(main, ref, moments)}, indent=1))
    meta = {"realization": main_ds.label, "reference": labels.get("ref", "none"),
            "frequency": f"{opts.frequency} GHz", "lmax": lmax,
            "generated": time.strftime("%Y-%m-%d %H:%M:%S"),
            "compute time": f"{time.perf_counter() - t_start:.0f} s"}
    path = write_html(out, f"mmdl validation report: {main_ds.label}", rows, figures, notes, meta,
                      tables=check_tables(main, ref, moments, labels, opts.frequency))
    log(f"wrote {path} ({len(figures)} figures)")
    return path
