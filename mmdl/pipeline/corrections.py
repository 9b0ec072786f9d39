"""The corrections stage: which of a model's calibrated corrections apply, and how.

Everything comes from the model's :class:`~mmdl.pipeline.calibration.Calibration`; each
correction is the identity when absent. In order, streaming through the work arrays:

1. smooth fields (kappa, ksz, tsz): a separable 2-D Fourier filter outer(py, px), then a 1-D
   harmonic filter on C_ell (almxfl) unless a kappa mixing replaces it;
2. point sources (cib, radio) at 148 GHz in mJy per pixel, negative network fluxes set to zero:
   the model's quantile tables (after collapsing the network's blobs to single pixels where the
   table says so) or the paper's fixed corrections (``mmdl.sky.sources``), then the preset's flux
   cut (after step 4 for a modulated map); no additive correction, so the maps stay non-negative
   and as sparse as the network made;
3. the kappa mixing X' = X + synth((beta_l - 1) X_lm + alpha_l kappa_lm) of ksz and tsz where the
   model has one, with the corrected kappa (``mmdl.train.calibrate.kappa_mixing`` fits it);
4. the source modulation of cib and radio where the model has one (before their flux cut): in
   a few passes, the map times exp(h), h = synth((beta_l - 1) delta_lm + alpha_l kappa_lm), delta
   the cut map's contrast S / mean(S) - 1; the mixing applied to the sources' density contrast,
   as a positive factor, so a pixel keeps its sign and a zero stays zero; each pass ends with a
   quantile table and the cut;
5. the pixel tables of ksz and tsz: a monotone map of the values onto the reference's
   quantiles (a reference tSZ <= 0 gives a tSZ decrement everywhere);
6. the modulation of tsz where the model has one, last: the source modulation of the positive
   field -tSZ (its tables in mJy per pixel of the decrement at 148 GHz, no cut), so the decrement
   stays a decrement and a zero stays zero;
7. the cell splits of cib and radio where the model has them: each gathered cell's flux (one
   pixel per tile pixel) shared among the cell's CAR pixels as the reference sky's pixels hold it
   (``mmdl.sky.sources.split_cells``), drawn per row from the seed, then the flux cut per pixel
   (the reference's cut; steps 2 and 4 leave such a map uncut).

The 2-D Fourier filter holds one half-spectrum of a map (3.7 GB at 0.5'); the rest streams.
"""

from __future__ import annotations

import os

import ducc0
import numpy as np
from pixell import curvedsky

from mmdl.geometry import row_pixel_area
from mmdl.geometry.harmonics import (
    BAND_ROWS,
    car_alm,
    car_map2alm_bands,
    car_row_synthesis,
    row_bands,
    synthesize_into,
)
from mmdl.pipeline.calibration import Calibration, SourceModulation
from mmdl.pipeline.seeds import row_rngs
from mmdl.products import NETWORK_CHANNELS, REFERENCE_FREQUENCY_GHZ, SMOOTH_FIELDS, SOURCE_MAPS
from mmdl.sky import apply_flux_cut, cib_flux_correction, mjy_to_uk, radio_flux_correction, uk_to_mjy
from mmdl.sky.sources import cell_half_widths, collapse_peaks, gather_cells, map_fluxes, split_cells

BLOCK_ROWS = 1080  # rows per streamed block
PAPER_SOURCE_CORRECTIONS = {"cib": cib_flux_correction, "radio": radio_flux_correction}
MODULATION_BOUND = 4.0  # a source modulation's factor exp(h) within [1 / bound, bound]


def product_rows(real) -> tuple[int, int]:
    """The rows (y0, y1) of the full-sky maps that ``real``'s products hold: the patch's, or all."""
    return (real.cut[0], real.cut[1]) if real.patch else (0, real.shape[0])


def row_blocks(ny: int, rows: tuple[int, int]) -> list[tuple[int, int, int]]:
    """(block start, y0, y1) of the streamed blocks (``BLOCK_ROWS`` from row 0) that meet
    ``rows``, [y0, y1) their rows inside ``rows``: each is corrected as a part of its block, so
    it has the values the whole block would give it."""
    out = []
    for a in range(0, ny, BLOCK_ROWS):
        y0, y1 = max(a, rows[0]), min(a + BLOCK_ROWS, ny, rows[1])
        if y0 < y1:
            out.append((a, y0, y1))
    return out


def patch_coverage(real):
    """None for a full-sky run; for a patch run, covered(a, b) -> bool (b - a, nx): the pixels of
    rows a:b inside its box (rows y0:y1, columns xs)."""
    if not real.patch:
        return None
    y0, y1, xs, _ = real.cut
    columns = np.zeros(real.shape[1], bool)
    columns[xs] = True

    def covered(a, b):
        rows = np.arange(a, b)
        return ((rows >= y0) & (rows < y1))[:, None] & columns[None, :]

    return covered


def corrected_kappa_alm(real, lmax: int) -> np.ndarray:
    """alm (nalm,) of ``real``'s corrected kappa up to ``lmax`` (kept by an in-memory work for
    the stages after it: the mixing and the lensing use the same)."""
    return real.workdir.cached(("corrected_kappa_alm", lmax), lambda: car_alm(
        real.workdir.channel("corrected", "kappa"), real.shape, real.stored_wcs, lmax))


def table_area(comp: str, shape, wcs, tsz_table_area: str = "pixel"):
    """``area_of_rows(a, b)`` -> (b - a, 1) [sr]: the unit area of ``comp``'s flux tables. A source
    map's are fluxes per CAR pixel (its solid angle); the tSZ modulation's per CAR pixel or, with
    ``tsz_table_area = 'steradian'`` (a calibration's), per steradian (a surface brightness: the
    same at every row). The calibration fits with the same areas."""
    if comp == "tsz" and tsz_table_area == "steradian":
        return lambda a, b: np.ones((b - a, 1))
    return lambda a, b: row_pixel_area(shape, wcs, np.arange(a, b))[:, None]


def correct_maps(real, opts=None) -> None:
    """The stage: work arrays ``raw_<channel>`` -> ``corrected_<channel>`` of realization ``real``.
    The corrected kappa is the full sky's (the lensing and the mixing analyse it); the other
    channels are corrected on the row blocks (and synthesis bands) of the products' rows only."""
    shape, wcs, lmax = real.shape, real.stored_wcs, real.preset.lmax
    cal = real.model.calibration
    rows = product_rows(real)
    raw = real.workdir.channels("raw")
    out = real.workdir.channels("corrected", shape)
    for name in SMOOTH_FIELDS:
        c = NETWORK_CHANNELS.index(name)
        correct_smooth_field(raw[c], out[c], shape, wcs, lmax, cal, name,
                             rows=None if name == "kappa" else rows)
    ic, ir = NETWORK_CHANNELS.index("cib"), NETWORK_CHANNELS.index("radio")

    area = table_area("cib", shape, real.wcs)

    cut = real.preset.flux_cut_mjy
    for start, y0, y1 in row_blocks(shape[0], rows):
        out[ic][y0:y1], out[ir][y0:y1] = correct_source_rows(raw[ic], raw[ir], y0, y1, area, cut, cal,
                                                             start=start, stretch=real.tiling.stretch)
    mixed = [name for name in NETWORK_CHANNELS if name in cal.mixing]
    kalm = corrected_kappa_alm(real, lmax) if mixed or cal.modulation else None
    for name in mixed:
        c = NETWORK_CHANNELS.index(name)
        alpha, beta = cal.mixing[name]
        apply_kappa_mixing(out[c], kalm, shape, wcs, alpha, beta, lmax, out=out[c], rows=rows)
    covered = patch_coverage(real)
    for name in SOURCE_MAPS:
        if name in cal.modulation:  # a map split into pixels later is cut there, per pixel
            c = NETWORK_CHANNELS.index(name)
            apply_source_modulation(out[c], kalm, shape, wcs, cal.modulation[name], lmax, area,
                                    np.inf if name in cal.cell_splits else cut, out=out[c], rows=rows,
                                    covered=covered)
    for name, (table_in, table_out) in cal.pixel_tables.items():
        c = NETWORK_CHANNELS.index(name)
        for _, y0, y1 in row_blocks(shape[0], rows):
            out[c][y0:y1] = apply_pixel_table(out[c][y0:y1], table_in, table_out)
    if "tsz" in cal.modulation:  # the decrement -tSZ, a positive field, modulated like the sources
        c = NETWORK_CHANNELS.index("tsz")
        apply_source_modulation(out[c], kalm, shape, wcs, cal.modulation["tsz"], lmax,
                                table_area("tsz", shape, real.wcs, cal.tsz_table_area), np.inf,
                                out=out[c], rows=rows, covered=covered, sign=-1)
    for name, split in cal.cell_splits.items():
        c = NETWORK_CHANNELS.index(name)
        for _, y0, y1 in row_blocks(shape[0], rows):
            out[c][y0:y1] = split_source_rows(out[c][y0:y1], y0, area, split, real.tiling.stretch,
                                              row_rngs(real.seed, "cell_split", c), cut)


def correct_smooth_field(raw, out, shape, wcs, lmax: int, cal: Calibration, name: str, rows=None) -> None:
    """2-D and 1-D transfer functions of one smooth field, ``raw`` -> ``out`` (ny, nx); with
    ``rows`` (y0, y1) the 1-D filter's synthesis covers only the bands meeting those rows."""
    has2d, has1d = name in cal.transfer_2d, cal.transfer_1d_applies(name)
    if has2d:
        apply_transfer_2d(raw, *cal.transfer_2d[name], out=out)
    if has1d:  # the analysis completes before the synthesis writes, so in place is safe
        apply_transfer_1d(out if has2d else raw, shape, wcs, cal.transfer_1d[name], lmax, out=out, rows=rows)
    if not (has1d or has2d):
        for y0 in range(0, shape[0], BLOCK_ROWS):
            out[y0:y0 + BLOCK_ROWS] = raw[y0:y0 + BLOCK_ROWS]


def apply_transfer_2d(m, py: np.ndarray, px: np.ndarray, out=None) -> np.ndarray:
    """Filter a CAR map (ny, nx) (array, memmap or zarr array) by outer(py, px) in 2-D Fourier space
    (numpy FFT order, symmetric) -> float32 (ny, nx), into ``out`` when given (any array-like).

    Streamed: the real FFT along RA ``BLOCK_ROWS`` rows at a time into one half-spectrum
    (ny, nx/2 + 1) complex64, the FFT along dec, the filter and its inverse on that in place, then
    the inverse along RA block by block into ``out``: memory holds the half-spectrum and a block
    (3.7 GB at 0.5', against 15.7 GB for the whole-map transform with its outer product)."""
    ny, nx = m.shape
    if py.shape != (ny,) or px.shape != (nx,):
        raise ValueError(f"2-D transfer function of shape ({py.size}, {px.size}) "
                         f"does not fit a ({ny}, {nx}) map")
    threads = max(1, int(os.environ.get("DUCC0_NUM_THREADS", "1") or 1))  # set per worker (set_threads)
    nk = nx // 2 + 1
    f = np.empty((ny, nk), np.complex64)
    for a in range(0, ny, BLOCK_ROWS):
        rows = np.ascontiguousarray(m[a:a + BLOCK_ROWS], np.float32)
        ducc0.fft.r2c(rows, axes=(1,), out=f[a:a + BLOCK_ROWS], nthreads=threads)
    kx = px[None, :nk]
    for c in range(0, nk, BLOCK_ROWS):  # dec transforms on column blocks, filtered, inverted
        cols = np.ascontiguousarray(f[:, c:c + BLOCK_ROWS])
        ducc0.fft.c2c(cols, axes=(0,), out=cols, nthreads=threads)
        cols *= (py[:, None] * kx[:, c:c + BLOCK_ROWS]).astype(np.float32)
        ducc0.fft.c2c(cols, axes=(0,), forward=False, inorm=2, out=cols, nthreads=threads)
        f[:, c:c + BLOCK_ROWS] = cols
    out = np.empty((ny, nx), np.float32) if out is None else out
    for a in range(0, ny, BLOCK_ROWS):
        out[a:a + BLOCK_ROWS] = ducc0.fft.c2r(f[a:a + BLOCK_ROWS], axes=(1,), lastsize=nx, forward=False,
                                              inorm=2, nthreads=threads)
    return out


def apply_pixel_table(m: np.ndarray, table_in: np.ndarray, table_out: np.ndarray) -> np.ndarray:
    """Monotone map of pixel values (``mmdl.train.calibrate.pixel_table``): interpolated inside the
    table, scaled by the end ratio beyond it when the ends keep their sign (else held at the end)."""
    m = np.asarray(m, np.float64)
    out = np.interp(m, table_in, table_out)
    for beyond, x0, y0 in ((m < table_in[0], table_in[0], table_out[0]),
                           (m > table_in[-1], table_in[-1], table_out[-1])):
        if x0 != 0 and y0 / x0 > 0:
            out[beyond] = m[beyond] * (y0 / x0)
    return out.astype(np.float32)


def apply_transfer_1d(m, shape, wcs, fl: np.ndarray, lmax: int, out=None, rows=None) -> np.ndarray:
    """Filter a full-sky CAR map (ny, nx) (array, memmap or zarr) by the harmonic transfer function
    fl (ell = 0..) up to lmax; analysis and synthesis go band by band, into ``out`` (default new;
    with ``rows`` (y0, y1) only the synthesis bands meeting them)."""
    lmax = min(lmax, len(fl) - 1)
    alm = curvedsky.almxfl(car_alm(m, shape, wcs, lmax), fl[: lmax + 1])
    return synthesize_into(alm, lmax, shape, wcs, out, rows=rows)


def padded_mixing(alpha: np.ndarray, beta: np.ndarray, lmax: int) -> tuple[np.ndarray, np.ndarray]:
    """(alpha, beta) of a mixing at ell = 0..lmax, the identity (0, 1) where they are shorter: a
    mixing calibrated to a lower lmax leaves the multipoles above it alone."""
    n = lmax + 1
    a, b = np.zeros(n), np.ones(n)
    a[: min(n, len(alpha))] = alpha[:n]
    b[: min(n, len(beta))] = beta[:n]
    return a, b


def apply_kappa_mixing(m, kappa_alm: np.ndarray, shape, wcs, alpha: np.ndarray, beta: np.ndarray, lmax: int,
                       out=None, rows=None) -> np.ndarray:
    """m + synth((beta - 1) m_lm + alpha kappa_lm) for a full-sky CAR map ``m`` (ny, nx) and the alm
    of the corrected kappa at ``lmax`` (alpha, beta: ell = 0.., padded with the identity); band by
    band into ``out`` (may be ``m``: the analysis completes before the synthesis writes; with
    ``rows`` (y0, y1) only the bands meeting them)."""
    a, b = padded_mixing(alpha, beta, lmax)
    delta = curvedsky.almxfl(car_alm(m, shape, wcs, lmax), b - 1.0) + curvedsky.almxfl(kappa_alm, a)
    return synthesize_into(delta, lmax, shape, wcs, out, base=m, rows=rows)


def source_contrast_alm(m, shape, wcs, lmax: int, area_of_rows, flux_cut_mjy: float,
                        covered=None) -> np.ndarray:
    """alm (nalm,) of the contrast S / mean(S) - 1 of a full-sky 148 GHz source map ``m``
    (ny, nx) [uK_CMB] cut at ``flux_cut_mjy``; mean(S) is the sky average (the monopole), and the
    contrast's monopole is zero. Read in row bands (array, memmap or zarr). ``covered(a, b)`` ->
    bool (b - a, nx): the pixels a patch run made (default: all); then mean(S) is their
    area-weighted mean and the contrast is zero elsewhere. A map with no flux has zero contrast."""
    def cut_rows(a, b):
        area = area_of_rows(a, b)
        mjy = apply_flux_cut(uk_to_mjy(np.asarray(m[a:b], np.float64), REFERENCE_FREQUENCY_GHZ, area),
                             flux_cut_mjy)
        return mjy_to_uk(mjy, REFERENCE_FREQUENCY_GHZ, area)

    if covered is None:
        alm = car_map2alm_bands(lambda a, b: cut_rows(a, b)[None], shape, wcs, lmax)[0]
        mean = alm[0].real / np.sqrt(4 * np.pi)
    else:
        total = weight = 0.0
        for a in range(0, shape[0], BAND_ROWS):
            b = min(a + BAND_ROWS, shape[0])
            inside = covered(a, b) * area_of_rows(a, b)
            total += float(np.sum(np.where(inside > 0, cut_rows(a, b), 0.0) * inside))
            weight += float(np.sum(inside))
        mean = total / weight if weight > 0 else 0.0
        if mean > 0:
            alm = car_map2alm_bands(lambda a, b: np.where(covered(a, b), cut_rows(a, b) - mean, 0.0)[None],
                                    shape, wcs, lmax)[0]
    if not mean > 0:  # no flux: nothing to modulate (a zero contrast, so a factor of exp(alpha kappa))
        return np.zeros((lmax + 1) * (lmax + 2) // 2, np.complex64)
    alm = alm / mean
    alm[0] = 0.0
    return alm


def modulation_alm(delta_alm: np.ndarray, kappa_alm: np.ndarray, alpha: np.ndarray, beta: np.ndarray,
                   lmax: int) -> np.ndarray:
    """alm of the log-modulation h = (beta_l - 1) delta_lm + alpha_l kappa_lm (ell = 0..lmax;
    alpha, beta padded with the identity, the monopole left out)."""
    a, b = padded_mixing(alpha, beta, lmax)
    a[0], b[0] = 0.0, 1.0
    return curvedsky.almxfl(delta_alm, b - 1.0) + curvedsky.almxfl(kappa_alm, a)


def modulate(m, h_alm: np.ndarray, lmax: int, shape, wcs, out=None, rows=None, finish=None) -> np.ndarray:
    """``m`` (ny, nx) times exp(h), h the CAR map of ``h_alm``, the factor held within
    [1 / MODULATION_BOUND, MODULATION_BOUND], in synthesis bands, into ``out`` (default a new zeroed
    float32; may be ``m``: a band reads and writes only its own rows); ``finish(values, y0, y1)``
    maps each band's values (float64) before they are written; with ``rows`` (y0, y1) only the
    bands meeting them."""
    out = np.zeros(shape, np.float32) if out is None else out
    bands = row_bands(shape[0], rows)
    if not bands:
        return out
    h_rows = car_row_synthesis(h_alm[None], lmax, shape, wcs, rows=(bands[0][0], bands[-1][1]))
    bound = np.log(MODULATION_BOUND)
    for y0, y1 in bands:
        values = np.asarray(m[y0:y1], np.float64) * np.exp(np.clip(h_rows(y0, y1)[0], -bound, bound))
        out[y0:y1] = values if finish is None else finish(values, y0, y1)
    return out


class Negated:
    """Rows of an array read with their sign flipped: a tSZ decrement as the positive field -tSZ."""

    def __init__(self, m):
        self.m = m

    def __getitem__(self, key):
        return -np.asarray(self.m[key])


def apply_source_modulation(m, kappa_alm: np.ndarray, shape, wcs, mod: SourceModulation, lmax: int,
                            area_of_rows, flux_cut_mjy: float, out=None, rows=None, covered=None,
                            sign: int = 1) -> np.ndarray:
    """The source modulation of a full-sky 148 GHz map ``m`` (ny, nx) [uK_CMB] of a positive field
    (a source map, quantile-mapped and not yet cut; with ``sign`` = -1 the field is -m, a tSZ
    decrement): for each of ``mod``'s passes, times exp(h), h from the current map's cut
    contrast (:func:`source_contrast_alm`) and the corrected kappa's alm (:func:`modulation_alm`),
    then the pass's quantile table [mJy per pixel at 148 GHz; of -m for sign -1] and the flux cut.
    Into ``out`` (may be ``m``: each pass's analysis completes before it writes; the passes before
    the last write every row); with ``rows`` (y0, y1) the last pass writes only the bands meeting
    them. ``covered``: a patch run's pixels (:func:`source_contrast_alm`): its factor is made of
    the patch's own sources, so it equals the full sky's only approximately, far inside a patch
    larger than the modulation's scales. Zero stays zero and no pixel changes sign."""
    out = np.zeros(shape, np.float32) if out is None else out
    signed = Negated if sign < 0 else (lambda a: a)
    current = signed(m)
    if len(mod.alpha) < 1:
        raise ValueError("a source modulation needs at least one pass")
    for n in range(len(mod.alpha)):
        def finish(values, y0, y1, n=n):
            return sign * table_and_cut(values, mod.flux_in[n], mod.flux_out[n], area_of_rows(y0, y1),
                                        flux_cut_mjy)

        delta = source_contrast_alm(current, shape, wcs, lmax, area_of_rows, flux_cut_mjy, covered)
        h_alm = modulation_alm(delta, kappa_alm, mod.alpha[n], mod.beta[n], lmax)
        # a full-sky pass before the last writes every row (the next analyses them); a patch's,
        # only its own (the coverage masks the rest)
        last = n == len(mod.alpha) - 1
        modulate(current, h_alm, lmax, shape, wcs, out=out, rows=rows if last or covered else None,
                 finish=finish)
        current = signed(out)
    return out


def table_and_cut(values_uk, flux_in: np.ndarray, flux_out: np.ndarray, area_sr, flux_cut_mjy: float
                  ) -> np.ndarray:
    """A positive 148 GHz map's values [uK_CMB] (rows, nx) through a quantile table of fluxes per
    pixel [mJy] and the flux cut -> uK_CMB float64; ``area_sr`` broadcasts (rows, 1)."""
    mjy = map_fluxes(uk_to_mjy(values_uk, REFERENCE_FREQUENCY_GHZ, area_sr), flux_in, flux_out)
    return mjy_to_uk(apply_flux_cut(mjy, flux_cut_mjy), REFERENCE_FREQUENCY_GHZ, area_sr)


def correct_sources(cib_uk: np.ndarray, radio_uk: np.ndarray, pixel_area_sr: np.ndarray, flux_cut_mjy: float,
                    calibration: Calibration | None = None, stretch=None):
    """148 GHz source maps [uK_CMB] -> corrected and cut [uK_CMB], >= 0; ``pixel_area_sr``
    broadcasts (rows, 1). Negative network fluxes count as zero. A map the calibration modulates
    is not cut here: :func:`apply_source_modulation` cuts it after the modulation, or, for a map
    the calibration splits into pixels, :func:`split_source_rows` after the split.

    A model calibrated by ``mmdl.train.calibrate`` carries quantile tables [mJy], used instead of
    the paper's fixed corrections (which were fitted to the paper's networks), and, where the table
    says so, applied to the network's blobs collapsed to single pixels
    (:func:`mmdl.sky.sources.collapse_peaks`; pass whole rows, with one halo row above and below a
    block of the map, as :func:`correct_source_rows` does). A calibration with ``source_cells``
    first gathers each row's fluxes into one pixel per tile pixel
    (:func:`mmdl.sky.sources.gather_cells`; ``stretch`` (rows,): the tiling's CAR pixels per tile
    pixel on each row), and its peak collapse spans round(stretch) pixels on each side."""
    calibration = calibration or Calibration()
    tables = calibration.source_tables
    if calibration.source_cells and stretch is None:
        raise ValueError("this calibration gathers source fluxes per tile pixel: pass the rows' stretch")
    out = []
    for comp, m in zip(SOURCE_MAPS, (cib_uk, radio_uk)):
        mjy = np.maximum(uk_to_mjy(m, REFERENCE_FREQUENCY_GHZ, pixel_area_sr), 0.0)  # fluxes are >= 0
        if comp in tables:
            table = tables[comp]
            if calibration.source_cells:
                mjy = gather_cells(mjy, stretch)
            if table.peaks:
                mjy = collapse_peaks(mjy, half_widths=cell_half_widths(stretch) if calibration.source_cells
                                     else None)
            mjy = map_fluxes(mjy, table.flux_in, table.flux_out)
        else:
            mjy = PAPER_SOURCE_CORRECTIONS[comp](mjy)
        later = comp in calibration.modulation or comp in calibration.cell_splits  # cut there
        out.append(mjy if later else apply_flux_cut(mjy, flux_cut_mjy))
    cib, radio = out
    return (mjy_to_uk(cib, REFERENCE_FREQUENCY_GHZ, pixel_area_sr).astype(np.float32),
            mjy_to_uk(radio, REFERENCE_FREQUENCY_GHZ, pixel_area_sr).astype(np.float32))


def split_source_rows(m, y0: int, area_of_rows, split, stretch, rng_of_row, flux_cut_mjy: float
                      ) -> np.ndarray:
    """Rows y0.. of a gathered, uncut 148 GHz source map ``m`` (rows, nx) [uK_CMB] with each cell's
    flux shared among its pixels (:func:`mmdl.sky.sources.split_cells`, the calibration's
    :class:`~mmdl.pipeline.calibration.CellSplit` in mJy; ``stretch`` (ny,) the tiling's, the
    rows drawn from ``rng_of_row(row)``), then the flux cut per pixel, as the reference sky was
    cut -> uK_CMB float32."""
    y1 = y0 + len(m)
    area = area_of_rows(y0, y1)
    mjy = split_cells(uk_to_mjy(np.asarray(m), REFERENCE_FREQUENCY_GHZ, area), np.asarray(stretch)[y0:y1],
                      split.levels, split.flux, rng_of_row, rows=range(y0, y1))
    return mjy_to_uk(apply_flux_cut(mjy, flux_cut_mjy), REFERENCE_FREQUENCY_GHZ, area).astype(np.float32)


def correct_source_rows(cib, radio, y0: int, y1: int, area_of_rows, flux_cut_mjy: float, calibration=None,
                        start: int | None = None, stretch=None):
    """Rows [y0, y1) of the corrected 148 GHz (cib, radio) maps [uK_CMB] from full-map arrays,
    reading one halo row on each side so that the peak collapse sees every neighbour.
    ``area_of_rows(a, b)`` -> pixel areas [sr] of rows a:b, shape (b - a, 1). ``start`` (default
    y0): the first row of the streamed block the rows belong to; they are read from there, since
    the collapse's 3x3 sums (scipy's running ``uniform_filter``) depend on where a block starts,
    so rows [y0, y1) get the values their whole block would give them. ``stretch`` (ny,): the
    tiling's stretch of every map row (:func:`correct_sources`)."""
    a, b = max(0, (y0 if start is None else start) - 1), min(cib.shape[0], y1 + 1)
    c, r = correct_sources(np.asarray(cib[a:b]), np.asarray(radio[a:b]), area_of_rows(a, b), flux_cut_mjy,
                           calibration, stretch=None if stretch is None else np.asarray(stretch)[a:b])
    return c[y0 - a:y1 - a], r[y0 - a:y1 - a]
