import numpy as np
import pytest
from pixell import curvedsky, enmap

from mmdl.geometry import fullsky_geometry
from mmdl.pipeline.calibration import Calibration
from mmdl.pipeline.corrections import apply_transfer_1d, apply_transfer_2d, correct_sources
from mmdl.sky import mjy_to_uk, uk_to_mjy


def _band_limited(shape, wcs, lmax=200, seed=0):
    cl = np.zeros(lmax + 1)
    cl[2:] = np.arange(2, lmax + 1.0) ** -2
    return np.asarray(curvedsky.alm2map(curvedsky.rand_alm(cl, lmax=lmax, seed=seed),
                                        enmap.zeros(shape, wcs)))


def test_harmonic_transfer_function_scales_each_multipole():
    shape, wcs = fullsky_geometry(16.0)
    m = _band_limited(shape, wcs).astype(np.float32)
    fl = np.where(np.arange(301) < 100, 1.0, 0.5)
    out = apply_transfer_1d(m, shape, wcs, fl, 300)
    a_in = curvedsky.map2alm(enmap.ndmap(m.astype(float), wcs), lmax=200)
    a_out = curvedsky.map2alm(enmap.ndmap(out.astype(float), wcs), lmax=200)
    ratio = curvedsky.alm2cl(a_out) / curvedsky.alm2cl(a_in)
    np.testing.assert_allclose(ratio[10:100], 1.0, rtol=1e-4)
    np.testing.assert_allclose(ratio[100:200], 0.25, rtol=1e-4)


def test_fourier_transfer_function_is_a_separable_filter():
    m = np.random.default_rng(0).standard_normal((60, 80)).astype(np.float32)
    np.testing.assert_allclose(apply_transfer_2d(m, np.full(60, 2.0), np.full(80, 1.5)), 3.0 * m,
                               rtol=1e-5, atol=1e-5)
    py = np.zeros(60)
    py[0] = 1.0
    px = np.zeros(80)
    px[0] = 1.0  # keep only the mean
    np.testing.assert_allclose(apply_transfer_2d(m, py, px), np.full_like(m, m.mean()), atol=1e-5)
    with pytest.raises(ValueError, match="does not fit"):
        apply_transfer_2d(m, np.ones(61), np.ones(80))


def test_source_corrections_in_mjy():
    area = np.full((1, 1), 2e-8)
    flux = np.array([[0.5, 5.0, 30.0]])
    cib, radio = correct_sources(mjy_to_uk(flux, 148, area), mjy_to_uk(flux, 148, area), area, 7.0)
    expected_cib = np.array([[0.55, 5.5**0.63, 0.0]])  # 30 mJy -> 33^0.63 = 9.1 > 7: cut
    expected_radio = np.array([[(1.5**1.25 - 1) / 1.25, (6**1.25 - 1) / 1.25, 0.0]])
    np.testing.assert_allclose(cib, mjy_to_uk(expected_cib, 148, area), rtol=1e-5)
    np.testing.assert_allclose(radio, mjy_to_uk(expected_radio, 148, area), rtol=1e-5)


def test_collapse_peaks_leaves_one_pixel_per_blob_with_its_flux():
    from mmdl.sky.sources import collapse_peaks

    m = np.zeros((40, 60))
    blob = np.array([[0.1, 0.3, 0.1], [0.3, 1.0, 0.3], [0.1, 0.3, 0.1]])  # 2.6 in total
    m[9:12, 19:22] = blob
    m[29:32, 4:7] = 2 * blob
    m[19:22, [59, 0, 1]] = 3 * blob  # straddles the column wrap of a full-sky map
    out = collapse_peaks(m)
    assert np.count_nonzero(out) == 3
    assert (out[10, 20] == pytest.approx(2.6) and out[30, 5] == pytest.approx(5.2)
            and out[20, 0] == pytest.approx(7.8))
    assert out.sum() == pytest.approx(m.sum())
    # without the wrap, the straddling blob's halves each peak at the edges
    assert np.count_nonzero(collapse_peaks(m, wrap_x=False)) == 4


def _spread_cells(cell_flux, n_cells, nx):
    """A row whose cells (n equal cells of nx / n pixels) hold ``cell_flux``, each spread evenly
    over the pixels whose centres it holds: what nearest stitching does with one tile pixel per
    cell."""
    cell = np.minimum(((np.arange(nx) + 0.5) * n_cells / nx).astype(int), n_cells - 1)
    return np.asarray(cell_flux)[cell] / np.bincount(cell, minlength=n_cells)[cell]


def test_gather_cells_recovers_spread_cells_and_conserves_flux():
    from mmdl.sky.sources import gather_cells

    rng = np.random.default_rng(3)
    nx = 120
    stretch = np.array([1.0, 1.37, 2.0, 3.3, 11.0])
    rows, cells = [], []
    for s in stretch:
        n = round(nx / s)
        f = np.where(rng.uniform(size=n) < 0.4, rng.pareto(1.5, n), 0.0)
        cells.append(f)
        rows.append(_spread_cells(f, n, nx))
    m = np.array(rows)
    out = gather_cells(m, stretch)
    np.testing.assert_allclose(out.sum(axis=1), m.sum(axis=1), rtol=1e-12)
    np.testing.assert_array_equal(out[0], m[0])  # cells are pixels at stretch 1
    for y, f in enumerate(cells):
        # one pixel per occupied cell, holding exactly that cell's flux, inside its footprint
        np.testing.assert_allclose(np.sort(out[y][out[y] > 0]), np.sort(f[f > 0]), rtol=1e-12)
        owner = np.minimum(((np.arange(nx) + 0.5) * len(f) / nx).astype(int), len(f) - 1)
        np.testing.assert_allclose(np.bincount(owner, out[y], len(f)), f, rtol=1e-12)


def test_collapse_peaks_window_follows_the_half_widths():
    from mmdl.sky.sources import collapse_peaks

    m = np.zeros((12, 80))
    m[2, 10:15] = [0.2, 0.5, 1.0, 0.5, 0.2]  # a blob 5 pixels wide on a row of half-width 2
    m[8, 40:43] = [0.3, 1.0, 0.3]
    h = np.r_[np.full(6, 2), np.full(6, 1)]
    out = collapse_peaks(m, half_widths=h)
    assert np.count_nonzero(out) == 2
    assert out[2, 12] == pytest.approx(2.4) and out[8, 41] == pytest.approx(1.6)
    assert np.count_nonzero(collapse_peaks(m)) == 2 and collapse_peaks(m)[2, 12] == pytest.approx(2.0)
    np.testing.assert_array_equal(collapse_peaks(m, half_widths=np.ones(12)), collapse_peaks(m))


def test_gathered_source_tables_give_the_same_mean_at_every_declination():
    """The same tile-pixel sky near 0 and 70 deg (spread over 1 and 2.4-3.9 CAR pixels per tile pixel,
    as nearest stitching makes it): with the fluxes gathered per tile pixel a nonlinear table gives
    both the same flux per solid angle; per CAR pixel the high rows come out too faint (the polar
    deficit of session 8)."""
    from mmdl.geometry import row_pixel_area, row_stretch

    shape, wcs = fullsky_geometry(15.0)  # 720 x 1440
    nx = shape[1]
    stretch = row_stretch(shape, wcs)
    area = np.broadcast_to(row_pixel_area(shape, wcs)[:, None], shape)
    bands = {"equator": np.arange(340, 381), "dec 65-75": np.arange(620, 661)}
    rng = np.random.default_rng(5)
    tile_area = area[360, 0] * stretch[360]  # a tile pixel's solid angle
    flux = np.zeros(shape)
    for y in np.concatenate(list(bands.values())):
        n = round(nx / stretch[y])
        tile_mjy = np.where(rng.uniform(size=n) < 0.3, 0.2 * (1 + rng.pareto(6.0, n)), 0.0)
        flux[y] = _spread_cells(tile_mjy * (area[y, 0] * stretch[y] / tile_area), n, nx)
    uk = mjy_to_uk(flux, 148, area).astype(np.float32)
    table = {"src_cib_in": np.array([0.0, 0.1, 0.5, 50.0]),
             "src_cib_out": np.array([0.0, 0.0, 0.5, 50.0]),  # fluxes under 0.1 mJy dropped
             "src_radio_in": np.array([0.0, 50.0]), "src_radio_out": np.array([0.0, 50.0])}
    mean = {}
    for cells in (True, False):
        cal = Calibration.from_arrays(table | ({"source_cells": np.array(1)} if cells else {}))
        cib, _ = correct_sources(uk, uk, area, 1e9, cal, stretch=stretch)
        mean[cells] = {k: float(np.sum(cib[r] * area[r]) / np.sum(area[r])) for k, r in bands.items()}
    assert mean[True]["dec 65-75"] == pytest.approx(mean[True]["equator"], rel=0.05)
    assert mean[False]["dec 65-75"] < 0.5 * mean[False]["equator"]
    with pytest.raises(ValueError, match="pass the rows' stretch"):
        correct_sources(uk, uk, area, 7.0, Calibration.from_arrays(table | {"source_cells": np.array(1)}))


def test_source_rows_with_a_halo_equal_the_whole_map():
    from mmdl.pipeline.corrections import correct_source_rows

    rng = np.random.default_rng(1)
    shape = (50, 30)
    area = np.full((shape[0], 1), 3e-7)
    flux = np.where(rng.uniform(size=shape) < 0.3, rng.pareto(2.0, shape) * 0.5, 0.0)
    uk = mjy_to_uk(flux, 148, area)
    cal = Calibration.from_arrays({
        "src_cib_in": np.array([0.01, 1.0, 10.0]), "src_cib_out": np.array([0.02, 1.5, 12.0]),
        "src_radio_in": np.array([0.01, 1.0, 10.0]), "src_radio_out": np.array([0.01, 0.8, 9.0]),
        "src_cib_peaks": np.array(0), "src_radio_peaks": np.array(1)})
    assert cal.source_tables["radio"].peaks and not cal.source_tables["cib"].peaks
    whole = correct_sources(uk, uk, area, 7.0, cal)
    rows = [correct_source_rows(uk, uk, y0, min(y0 + 7, 50), lambda a, b: area[a:b], 7.0, cal)
            for y0 in range(0, 50, 7)]
    for k in range(2):
        np.testing.assert_allclose(np.concatenate([r[k] for r in rows]), whole[k], rtol=1e-6)


def test_kappa_mixing_shorter_than_lmax_is_the_identity_above_it():
    from mmdl.geometry.harmonics import car_alm
    from mmdl.pipeline.corrections import apply_kappa_mixing

    shape, wcs = fullsky_geometry(16.0)
    k = _band_limited(shape, wcs, seed=1).astype(np.float32)
    x = _band_limited(shape, wcs, seed=2).astype(np.float32)
    kalm = car_alm(k, shape, wcs, 200)
    out = apply_kappa_mixing(x, kalm, shape, wcs, np.zeros(101), np.full(101, 2.0), 200)
    ratio = curvedsky.alm2cl(car_alm(out, shape, wcs, 200)) / curvedsky.alm2cl(car_alm(x, shape, wcs, 200))
    np.testing.assert_allclose(ratio[10:101], 4.0, rtol=1e-3)
    np.testing.assert_allclose(ratio[101:200], 1.0, rtol=1e-3)


def _sparse_sources(shape, wcs, seed, occupancy=0.1):
    """A positive, sparse source map [uK_CMB at 148 GHz]: Pareto fluxes (0.1 mJy up) in a fraction
    of the pixels."""
    from mmdl.geometry import row_pixel_area

    rng = np.random.default_rng(seed)
    mjy = np.where(rng.uniform(size=shape) < occupancy, 0.1 * (1 + rng.pareto(1.5, shape)), 0.0)
    return mjy_to_uk(mjy, 148, row_pixel_area(shape, wcs)[:, None]).astype(np.float32)


def test_source_modulation_is_a_positive_factor_exp_h():
    """With beta = 1 and an identity table the modulation multiplies each pixel by exp(alpha kappa),
    synthesised here by pixell; zeros stay zero and nothing turns negative, whatever alpha is."""
    from mmdl.geometry import row_pixel_area
    from mmdl.geometry.harmonics import car_alm
    from mmdl.pipeline.calibration import SourceModulation
    from mmdl.pipeline.corrections import MODULATION_BOUND, apply_source_modulation

    shape, wcs = fullsky_geometry(30.0)
    lmax = 120
    s = _sparse_sources(shape, wcs, 3)
    k = (0.05 * _band_limited(shape, wcs, lmax, seed=4) / _band_limited(shape, wcs, lmax, seed=4).std())
    kalm = car_alm(k.astype(np.float32), shape, wcs, lmax)
    alpha = 8.0 * np.exp(-np.arange(lmax + 1) / 40.0)
    identity = np.array([[1e-6, 1e6]])
    mod = SourceModulation(alpha[None], np.ones((1, lmax + 1)), identity, identity)

    def area(a, b):
        return row_pixel_area(shape, wcs, np.arange(a, b))[:, None]

    out = apply_source_modulation(s, kalm, shape, wcs, mod, lmax, area, flux_cut_mjy=1e9)
    h = np.asarray(curvedsky.alm2map(curvedsky.almxfl(kalm, alpha * (np.arange(lmax + 1) > 0)),
                                     enmap.zeros(shape, wcs)))
    lit = s > 0
    assert np.all(out[~lit] == 0) and np.all(out[lit] > 0)
    np.testing.assert_allclose(out[lit] / s[lit], np.exp(np.clip(h, -np.log(MODULATION_BOUND),
                                                                  np.log(MODULATION_BOUND)))[lit], rtol=2e-4)
    assert np.ptp(np.log(out[lit] / s[lit])) > 0.3  # a real modulation, not the identity
    two_passes = np.array([-50 * alpha, 9 * alpha])
    strong = SourceModulation(two_passes, np.full((2, lmax + 1), -3.0), identity[[0, 0]], identity[[0, 0]])
    out = apply_source_modulation(s, kalm, shape, wcs, strong, lmax, area, flux_cut_mjy=1e9)
    assert np.all(out >= 0) and np.array_equal(out > 0, lit)
    ratio = out[lit] / s[lit]  # two passes, each factor within its bound
    bound = MODULATION_BOUND ** 2
    assert 1 / bound * (1 - 1e-5) <= ratio.min() and ratio.max() <= bound * (1 + 1e-5)


def test_source_modulation_cuts_after_each_table():
    from mmdl.geometry import row_pixel_area
    from mmdl.pipeline.calibration import SourceModulation
    from mmdl.pipeline.corrections import apply_source_modulation
    from mmdl.sky import uk_to_mjy

    shape, wcs = fullsky_geometry(30.0)
    lmax = 60
    s = _sparse_sources(shape, wcs, 5)
    area_map = row_pixel_area(shape, wcs)[:, None]
    fluxes = np.tile(np.linspace(0.01, 100.0, 50), (2, 1))
    # h = 0 in both passes, each doubling the fluxes and cutting them
    mod = SourceModulation(np.zeros((2, lmax + 1)), np.ones((2, lmax + 1)), fluxes, 2 * fluxes)
    out = apply_source_modulation(s, np.zeros((lmax + 1) * (lmax + 2) // 2, np.complex128), shape, wcs, mod,
                                  lmax, lambda a, b: area_map[a:b], flux_cut_mjy=1.0)
    doubled = 2 * uk_to_mjy(s, 148, area_map)
    doubled = np.where(doubled > 1.0, 0.0, doubled)
    doubled = np.where(2 * doubled > 1.0, 0.0, 2 * doubled)
    np.testing.assert_allclose(uk_to_mjy(out, 148, area_map), doubled, rtol=1e-5, atol=1e-9)


def test_the_tsz_path_modulates_the_decrement():
    """sign = -1 modulates the positive field -m: the result is minus the modulation of -m, a
    decrement stays a decrement and a zero stays zero."""
    from mmdl.geometry import row_pixel_area
    from mmdl.geometry.harmonics import car_alm
    from mmdl.pipeline.calibration import SourceModulation
    from mmdl.pipeline.corrections import apply_source_modulation

    shape, wcs = fullsky_geometry(30.0)
    lmax = 90
    decrement = -_sparse_sources(shape, wcs, 8, occupancy=0.05)
    kalm = car_alm((0.05 * _band_limited(shape, wcs, lmax, seed=9)).astype(np.float32), shape, wcs, lmax)
    ell = np.arange(lmax + 1.0)
    table = np.tile(np.linspace(0.01, 1e3, 20), (2, 1))
    alpha, beta = np.tile(2 * np.exp(-ell / 30), (2, 1)), np.tile(1 - 0.4 * np.exp(-ell / 20), (2, 1))
    mod = SourceModulation(alpha, beta, table, 0.5 * table)

    def area(a, b):
        return row_pixel_area(shape, wcs, np.arange(a, b))[:, None]

    got = apply_source_modulation(decrement, kalm, shape, wcs, mod, lmax, area, np.inf, sign=-1)
    positive = apply_source_modulation(-decrement, kalm, shape, wcs, mod, lmax, area, np.inf)
    np.testing.assert_array_equal(got, -positive)
    assert got.max() <= 0 and np.array_equal(got < 0, decrement < 0)
    assert not np.allclose(got, 0.5 * decrement)  # the factor is not 1


def test_a_surface_brightness_table_treats_every_declination_alike():
    """The tSZ modulation's tables per steradian (``tsz_table_area``): a decrement with the same
    values at every declination keeps them; the same table on fluxes per CAR pixel (whose solid
    angle falls as cos(dec)) drops more of the high rows (the tSZ's polar deficit of session 8)."""
    from mmdl.geometry import row_dec, row_pixel_area
    from mmdl.pipeline.calibration import SourceModulation
    from mmdl.pipeline.corrections import apply_source_modulation
    from mmdl.sky import uk_to_mjy

    shape, wcs = fullsky_geometry(30.0)
    lmax = 60
    rng = np.random.default_rng(11)
    decrement = -rng.exponential(1.0, shape).astype(np.float32)  # the same values on every row
    dec = np.abs(np.degrees(row_dec(shape, wcs)))
    area_map = row_pixel_area(shape, wcs)[:, None]
    kalm = np.zeros((lmax + 1) * (lmax + 2) // 2, np.complex128)
    identity = (np.zeros((1, lmax + 1)), np.ones((1, lmax + 1)))  # h = 0: only the table acts
    means = {}
    for name, area in (("steradian", lambda a, b: np.ones((b - a, 1))),
                       ("pixel", lambda a, b: area_map[a:b])):
        # fitted at the equator: the table drops values under 0.5 uK and keeps the rest
        x0 = uk_to_mjy(0.5, 148, area(0, shape[0])[shape[0] // 2]).item()
        table = np.array([[0.0, x0, 1.01 * x0, 1e6 * x0]])
        mod = SourceModulation(*identity, table, np.array([[0.0, 0.0, 1.01 * x0, 1e6 * x0]]))
        out = apply_source_modulation(decrement, kalm, shape, wcs, mod, lmax, area, np.inf, sign=-1)
        means[name] = [float(out[(dec >= lo) & (dec < hi)].mean()) for lo, hi in ((0, 20), (60, 75))]
    assert means["steradian"][1] == pytest.approx(means["steradian"][0], rel=0.05)
    assert abs(means["pixel"][1]) < 0.8 * abs(means["pixel"][0])  # a shallower decrement at 60-75 deg


def _poisson_sources(shape, wcs, seed, per_deg2=300.0, s_min=0.05, slope=2.5):
    """A full-sky map of Poisson point sources [mJy per pixel]: dN/dS ~ S^-slope above s_min."""
    rng = np.random.default_rng(seed)
    dec = enmap.posmap(shape, wcs)[0][:, 0]
    area_deg2 = np.abs(enmap.pixsizemap(shape, wcs)[:, :1]) * (180 / np.pi) ** 2
    n = rng.poisson(np.broadcast_to(per_deg2 * area_deg2, shape))
    flux = s_min * (1 - rng.uniform(size=n.sum())) ** (-1 / (slope - 1))
    pix = np.repeat(np.arange(n.size), n.ravel())
    return np.bincount(pix, flux, n.size).reshape(shape), dec


def test_split_cells_gives_an_independent_poisson_sky_its_counts_per_pixel():
    from mmdl.sky.sources import fit_cell_splits, gather_cells, row_cells, split_cells

    shape, wcs = fullsky_geometry(4.0)
    reference, dec = _poisson_sources(shape, wcs, seed=1)
    truth, _ = _poisson_sources(shape, wcs, seed=2)  # another sky of the same population
    stretch = 1 / np.maximum(np.cos(dec), 1e-3)
    levels, quantiles = fit_cell_splits([reference], stretch)
    gathered = gather_cells(truth, stretch)  # what the networks give: one flux per tile pixel

    def split(rows):
        return split_cells(gathered[rows], stretch[rows], levels, quantiles,
                           lambda y: np.random.default_rng([9, y]), rows=range(rows.start, rows.stop))

    out = split(slice(0, shape[0]))
    # any block of rows draws what the whole map does, and a patch (the rest of its rows empty)
    # what the whole sky does in the cells it holds whole (cells are at most 16 pixels wide)
    np.testing.assert_array_equal(split(slice(1800, 1900)), out[1800:1900])
    half = shape[1] // 2
    gathered[:, :half] = 0
    np.testing.assert_array_equal(split(slice(1800, 2700))[:, half + 16:], out[1800:, half + 16:])
    gathered = gather_cells(truth, stretch)
    assert out.min() >= 0
    np.testing.assert_allclose(out.sum(1), truth.sum(1), rtol=1e-10)
    for y in (400, 1200, 2500):  # every cell keeps its total, an empty cell stays empty
        starts = row_cells(shape[1], stretch[y])
        np.testing.assert_allclose(np.add.reduceat(out[y], starts), np.add.reduceat(gathered[y], starts),
                                   rtol=1e-10, atol=1e-12)
    high = np.abs(np.degrees(dec)) > 40
    edges = np.geomspace(0.1, 7.0, 15)

    def counts(m):
        return np.histogram(m[high][m[high] > 0], edges)[0].astype(float)

    ratio_split, ratio_gathered = counts(out) / counts(truth), counts(gathered) / counts(truth)
    assert np.abs(ratio_split - 1).max() < 0.05, ratio_split
    assert np.abs(ratio_gathered - 1).max() > 0.25, ratio_gathered  # one pixel per cell: fewer, brighter
    assert np.mean(out[high] > 0) == pytest.approx(np.mean(truth[high] > 0), rel=0.03)


def test_split_rows_are_cut_per_pixel_after_the_split():
    """A cell of 10 mJy shared 5 + 5 survives the 7 mJy cut (its pixels are under it, as a
    reference sky cut per pixel keeps them); one of 20 mJy, 10 + 10, does not."""
    from mmdl.pipeline.calibration import CellSplit
    from mmdl.pipeline.corrections import split_source_rows

    nx, stretch = 12, np.full(1, 2.0)  # one row of six 2-pixel cells
    split = CellSplit(np.array([0.0, 1.0]), np.full((1, 2), 5.0))  # the reference's pixels: all 5 mJy
    mjy = np.zeros((1, nx))
    mjy[0, [0, 4, 8]] = [10.0, 20.0, 3.0]  # gathered cells: one pixel each
    area = np.full((1, 1), 1e-6)

    def area_of_rows(a, b):
        return area[a:b]

    out = split_source_rows(mjy_to_uk(mjy, 148, area), 0, area_of_rows, split, stretch,
                            lambda y: np.random.default_rng(y), 7.0)
    got = uk_to_mjy(out.astype(np.float64), 148, area)[0]
    np.testing.assert_allclose(got, [5, 5, 0, 0, 0, 0, 0, 0, 1.5, 1.5, 0, 0], rtol=1e-6, atol=1e-9)
