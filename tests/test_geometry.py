import numpy as np
import pytest
from pixell import curvedsky, enmap, utils
from scipy.interpolate import CubicSpline

from mmdl import geometry
from mmdl.geometry import extract as extract_mod

RES = 4.0  # arcmin: a (2700, 5400) full sky, 25 x 50 tiles of 128 px


@pytest.fixture(scope="module")
def sky4():
    shape, wcs = geometry.fullsky_geometry(RES)
    return shape, wcs, geometry.tiling_for(shape, wcs)


def _gaussian_map(shape, wcs, cl, seed):
    lmax = len(cl) - 1
    return np.asarray(curvedsky.alm2map(curvedsky.rand_alm(cl, lmax=lmax, seed=seed),
                                        enmap.zeros(shape, wcs)))


def _roundtrip(m, tiling, extract, stitch):
    bands = ((b, geometry.extract_band(m, tiling, b, method=extract)[:, None]) for b in range(tiling.rows))
    return geometry.stitch_map(bands, tiling, stitch)[0]


def _dec_deg(shape, wcs):
    return enmap.pix2sky(shape, wcs, [np.arange(shape[0]), np.zeros(shape[0])])[0] / utils.degree


def test_fullsky_geometry_and_paper_tile_grid():
    shape, wcs = geometry.fullsky_geometry(0.5)
    assert shape == (21600, 43200)
    dec = _dec_deg(shape, wcs)
    assert dec[0] == pytest.approx(-90 + 0.25 / 60) and dec[-1] == pytest.approx(90 - 0.25 / 60)
    assert geometry.tile_grid(shape) == (200, 400)
    assert geometry.tile_grid(shape)[0] * geometry.tile_grid(shape)[1] == 80_000
    assert geometry.tile_grid((2700, 5400), tile=64, overlap=10) == (50, 100)


def test_stretch_is_inverse_cosine_of_declination():
    shape, wcs = geometry.fullsky_geometry(0.5)
    s = geometry.row_stretch(shape, wcs)
    dec = _dec_deg(shape, wcs)
    np.testing.assert_allclose(s[5000:16000], 1 / np.cos(np.radians(dec[5000:16000])), rtol=1e-10)


def test_patch_geometry_pixels_coincide_with_fullsky():
    shape, wcs = geometry.fullsky_geometry(RES)
    pshape, pwcs = geometry.patch_geometry([[-10, 20], [10, 40]], RES)
    assert pshape == (300, 300)
    pos = enmap.posmap(pshape, pwcs)
    pix = enmap.sky2pix(shape, wcs, pos[:, 0, 0])
    np.testing.assert_allclose(pix, np.round(pix), atol=1e-6)
    assert not geometry.is_fullsky(pshape, pwcs) and geometry.is_fullsky(shape, wcs)


def test_bad_input_errors(sky4):
    shape, _wcs, tiling = sky4
    with pytest.raises(ValueError, match=r"shape \(10, 10\), but its geometry needs \(\.\.\., 2700, 5400\)"):
        geometry.extract_band(np.zeros((10, 10)), tiling, 0)
    bad = np.zeros(shape)
    bad[400, 5] = np.nan  # a row of band 3
    with pytest.raises(ValueError, match="band 3 holds 1 NaN or infinite"):
        geometry.extract_band(bad, tiling, 3)
    with pytest.raises(ValueError, match="overlap < tile / 2"):
        geometry.tile_grid(shape, tile=32, overlap=20)
    with pytest.raises(ValueError, match="does not fit a map"):
        geometry.tile_grid((100, 400), tile=128)
    with pytest.raises(ValueError, match="band 25 outside the tile grid"):
        geometry.extract_band(np.zeros(shape), tiling, 25)
    with pytest.raises(ValueError, match="unknown extraction method 'spline'"):
        geometry.extract_band(np.zeros(shape), tiling, 1, method="spline")
    tiles = np.zeros((tiling.cols, 1, 128, 128))
    with pytest.raises(ValueError, match="need one method per channel"):
        geometry.stitch_band(tiles, tiling, 1, "bilinear")
    with pytest.raises(ValueError, match=r"band tiles must have shape \(50, C, 128, 128\)"):
        geometry.stitch_band(tiles[:3], tiling, 1, "linear")
    with pytest.raises(ValueError, match="resolution must be positive"):
        geometry.fullsky_geometry(0)


def test_taper_is_a_partition_of_unity():
    w = geometry.taper_profile(128, 20)
    assert w.min() > 0 and w.max() == 1
    np.testing.assert_allclose(w[108:] + w[:20], 1.0, rtol=1e-14)


def test_cubic_extraction_equals_periodic_cubic_spline(sky4):
    shape, _wcs, tiling = sky4
    rng = np.random.default_rng(3)
    m = rng.normal(size=shape)
    band = 7
    tiles = geometry.extract_band(m, tiling, band, dtype=np.float64)
    x = extract_mod.sample_positions(tiling, band)
    for j in (0, 60, 127):
        row = m[tiling.band_rows(band)[j]]
        spline = CubicSpline(np.arange(shape[1] + 1), np.append(row, row[0]), bc_type="periodic")
        expected = spline(np.mod(x[j], shape[1]))
        np.testing.assert_allclose(tiles[:, j, :], expected, atol=1e-9)


def test_constant_map_roundtrips_exactly_everywhere(sky4):
    shape, _wcs, tiling = sky4
    m = np.full(shape, 3.25)
    for ext, st in (("cubic", "linear"), ("area", "nearest"), ("cubic", "cubic")):
        out = _roundtrip(m, tiling, ext, st)
        np.testing.assert_allclose(out, 3.25, rtol=2e-6)


def test_gaussian_roundtrip_below_one_percent_away_from_poles(sky4):
    shape, wcs, tiling = sky4
    lmax = int(180 * 60 / RES / 4)  # a quarter of the pixel Nyquist multipole
    ell = np.arange(lmax + 1.0)
    dec = np.abs(_dec_deg(shape, wcs))
    away = dec < 80  # the first and last bands (8.5 deg here, 1.07 deg at 0.5') hold mirrored input
    # a red (CMB/kappa-like) spectrum with the reference's linear stitching
    cl_red = np.zeros(lmax + 1)
    cl_red[2:] = ell[2:] ** -2.0
    m = _gaussian_map(shape, wcs, cl_red, 1)
    out = _roundtrip(m, tiling, "cubic", "linear")
    rel = np.sqrt(np.mean((out[away] - m[away]) ** 2) / np.mean(m[away] ** 2))
    assert rel < 1e-2  # measured 0.64%
    # a white spectrum up to the band limit: linear stitching reaches ~1.9%, cubic stitching 0.19%
    cl_flat = np.where(ell >= 2, 1.0, 0.0)
    m = _gaussian_map(shape, wcs, cl_flat, 2)
    out = _roundtrip(m, tiling, "cubic", "cubic")
    rel = np.sqrt(np.mean((out[away] - m[away]) ** 2) / np.mean(m[away] ** 2))
    assert rel < 3e-3
    out = _roundtrip(m, tiling, "cubic", "linear")
    rel_lin = np.sqrt(np.mean((out[away] - m[away]) ** 2) / np.mean(m[away] ** 2))
    assert 5e-3 < rel_lin < 3e-2


def test_point_sources_keep_flux_and_pixels(sky4):
    shape, wcs, tiling = sky4
    rng = np.random.default_rng(5)
    n = 3000
    m = np.zeros(shape)
    ys, xs = rng.integers(0, shape[0], n), rng.integers(0, shape[1], n)
    m[ys, xs] = rng.uniform(1, 10, n)
    out = _roundtrip(m, tiling, "area", "nearest")
    area = np.asarray(enmap.pixsizemap(shape, wcs))
    dec = np.abs(_dec_deg(shape, wcs))
    # within |dec| < 7 deg a tile drifts by less than half a pixel: exact pixels and flux
    eq = dec < 7
    np.testing.assert_allclose(out[eq], m[eq], rtol=1e-6, atol=1e-6)
    # up to |dec| < 70 deg the flux (uK x sr) is kept to 1e-3
    for lo, hi in ((7, 30), (30, 50), (50, 70)):
        sel = (dec >= lo) & (dec < hi)
        f_in, f_out = (m * area)[sel].sum(), (out * area)[sel].sum()
        assert abs(f_out / f_in - 1) < 1e-3, (lo, hi, f_out / f_in - 1)


def test_streamed_stitching_holds_two_bands(sky4):
    shape, _wcs, tiling = sky4
    m = np.random.default_rng(0).normal(size=shape)
    bands = [(b, geometry.extract_band(m, tiling, b)[:, None]) for b in range(tiling.rows)]
    pieces = list(geometry.stitch_bands(iter(bands), tiling, "linear"))
    assert pieces[0][0] == 0 and sum(p[1].shape[1] for p in pieces) == shape[0]
    assert max(p[1].shape[1] for p in pieces) <= tiling.tile
    full = geometry.stitch_map(iter(bands), tiling, "linear")
    np.testing.assert_array_equal(np.concatenate([p[1] for p in pieces], axis=1), full)
    with pytest.raises(ValueError, match="bands must arrive in order"):
        list(geometry.stitch_bands(iter(bands[1:]), tiling, "linear"))


def test_pole_fix_mirrors_neighbour_band(sky4):
    shape, _wcs, tiling = sky4
    m = np.random.default_rng(1).normal(size=shape)
    t0 = geometry.extract_band(m, tiling, 0)
    t1 = geometry.extract_band(m, tiling, 1)
    np.testing.assert_array_equal(t0, t1[:, ::-1, :])
    last = geometry.extract_band(m, tiling, tiling.rows - 1)
    np.testing.assert_array_equal(last, geometry.extract_band(m, tiling, tiling.rows - 2)[:, ::-1, :])
    raw = geometry.extract_band(m, tiling, 0, polefix=False)
    assert not np.array_equal(raw, t0)


def test_patch_tiling_is_not_periodic():
    pshape, pwcs = geometry.patch_geometry([[-5, 10], [5, 30]], 1.0)
    tiling = geometry.tiling_for(pshape, pwcs)
    m = np.random.default_rng(2).normal(size=pshape)
    tiles = geometry.extract_band(m, tiling, 1)
    assert tiles.shape == (tiling.cols, 128, 128)
    out = _roundtrip(np.full(pshape, 2.0), tiling, "cubic", "linear")
    np.testing.assert_allclose(out, 2.0, rtol=1e-6)


def test_row_pixel_area_sums_to_the_sphere_and_matches_pixell():
    shape, wcs = geometry.fullsky_geometry(RES)
    area = geometry.row_pixel_area(shape, wcs)
    assert area.sum() * shape[1] == pytest.approx(4 * np.pi, rel=1e-12)
    np.testing.assert_allclose(area, np.asarray(enmap.pixsizemap(shape, wcs))[:, 0], rtol=1e-10)


@pytest.mark.parametrize("extraction", ["exact", "reference"])
def test_stitching_only_the_active_tiles_is_exact(sky4, extraction):
    """A patch run stitches only its tiles: skipping zero tiles must give the same bits."""
    _shape, _wcs, tiling = sky4
    rng = np.random.default_rng(7)
    active = np.arange(11, 19)
    tiles = np.zeros((tiling.cols, 3, 128, 128), np.float32)
    tiles[active] = rng.normal(size=(len(active), 3, 128, 128))
    methods = ["linear", "nearest", "quintic"]
    full = geometry.stitch_band(tiles, tiling, 4, methods, extraction=extraction)
    part = geometry.stitch_band(tiles, tiling, 4, methods, extraction=extraction, active=active)
    for a, b in zip(full, part):
        np.testing.assert_array_equal(a, b)
    assert np.count_nonzero(full[0]) > 0


@pytest.fixture(scope="module")
def sky4_layouts():
    shape, wcs = geometry.fullsky_geometry(RES)
    return shape, wcs, {c: geometry.tiling_for(shape, wcs, 64, 10, columns=c) for c in ("pixels", "sky")}


def _coverage(tiling, band, j):
    """How many tile columns of ``band`` span each CAR pixel of its row ``j`` (nx,)."""
    targets, _ = geometry.tiles.row_targets(tiling.band_stretch(band)[j], tiling.tile)
    pix = np.mod(targets[None, :] + tiling.col_offsets(band)[:, None], tiling.shape[1])
    return np.bincount(pix.ravel(), minlength=tiling.shape[1])


def test_sky_columns_keep_the_overlap_at_every_declination(sky4_layouts):
    """A tile row spans tile x stretch pixels: with columns every ``stride`` pixels a pixel at 70 deg
    lies in ~tile / stride / cos(70) = 3.5 tiles; with columns every stride x stretch pixels, in
    1-2 at every declination, and the sky needs about 2/pi of the tiles."""
    shape, wcs, tilings = sky4_layouts
    dec = _dec_deg(shape, wcs)
    mean_cover = {}
    for name, tiling in tilings.items():
        for b in range(1, tiling.rows - 1):
            rows = tiling.band_rows(b)
            j = int(np.argmin(np.abs(rows - np.clip(rows, 0, shape[0] - 1))))  # a row inside the map
            for jj in (j, tiling.tile // 2):
                d = abs(dec[min(rows[jj], shape[0] - 1)])
                cover = _coverage(tiling, b, jj)
                assert cover.min() >= 1, (name, b, jj)  # every pixel is covered
                if d < 80:
                    mean_cover.setdefault(name, []).append((d, cover.mean()))
    sky = np.array(mean_cover["sky"])
    assert sky[:, 1].max() < 2.0 and sky[:, 1].min() > 1.0
    # the columns are spread evenly round the ring: no pixel, the RA seam included, lies in more
    # tiles than the spacing allows (a last column crowding the first made a stripe of 3)
    t = tilings["sky"]
    for b in range(1, t.rows - 1):
        gaps = np.diff(np.r_[t.col_offsets(b), shape[1]])
        assert gaps.max() - gaps.min() <= 1, b
        j = int(np.argmin(t.band_stretch(b)))  # the band's least stretched row
        assert _coverage(t, b, j).max() <= 2, b
    pixels = np.array(mean_cover["pixels"])
    at70 = np.abs(pixels[:, 0] - 70) < 3
    assert pixels[at70, 1].min() > 3.0
    ratio = tilings["sky"].n_tiles / tilings["pixels"].n_tiles
    assert 2 / np.pi < ratio < 2 / np.pi + 0.08, ratio
    # the polar bands take their neighbours' columns, which the pole fix mirrors
    t = tilings["sky"]
    assert t.columns(0) == t.columns(1) and t.columns(t.rows - 1) == t.columns(t.rows - 2)


def test_sky_columns_round_trip_an_identity_network(sky4_layouts):
    shape, wcs, tilings = sky4_layouts
    tiling = tilings["sky"]
    lmax = int(180 * 60 / RES / 4)
    ell = np.arange(lmax + 1.0)
    cl = np.where(ell >= 2, 1.0, 0.0)
    m = _gaussian_map(shape, wcs, cl, 3)
    sources = np.zeros(shape)
    rng = np.random.default_rng(6)
    sources[rng.integers(0, shape[0], 4000), rng.integers(0, shape[1], 4000)] = rng.uniform(1, 10, 4000)
    bands = ((b, np.stack([geometry.extract_band(m, tiling, b, method="quintic", extraction="sky"),
                           geometry.extract_band(sources, tiling, b, method="area", extraction="sky")], 1))
             for b in range(tiling.rows))
    out = geometry.stitch_map(bands, tiling, ["quintic", "nearest"], extraction="sky")
    dec = np.abs(_dec_deg(shape, wcs))
    away = dec < 80
    rel = np.sqrt(np.mean((out[0][away] - m[away]) ** 2) / np.mean(m[away] ** 2))
    assert rel < 1e-3
    area = np.asarray(enmap.pixsizemap(shape, wcs))
    for lo, hi in ((0, 30), (30, 60), (60, 80)):
        sel = (dec >= lo) & (dec < hi)
        assert abs((out[1] * area)[sel].sum() / (sources * area)[sel].sum() - 1) < 2e-3, (lo, hi)
    with pytest.raises(ValueError, match="'exact' needs a tiling with columns='pixels'; this one has 'sky'"):
        geometry.extract_band(m, tiling, 5)  # the default 'exact' positions on a 'sky' tiling
    with pytest.raises(ValueError, match="'sky' needs a tiling with columns='sky'"):
        geometry.extract_band(m, tilings["pixels"], 5, extraction="sky")
    with pytest.raises(ValueError, match="unknown tile-column layout 'rings'"):
        geometry.tiling_for(shape, wcs, 64, 10, columns="rings")


def test_sky_columns_cover_a_box_far_from_the_equator():
    """A non-periodic geometry (dec 60-75 deg): the last tile column reaches the last pixel."""
    pshape, pwcs = geometry.patch_geometry([[60, -20], [75, 20]], 2.0)
    tiling = geometry.tiling_for(pshape, pwcs, 64, 10, columns="sky")
    for b in range(tiling.rows):
        for j in range(tiling.tile):
            row = tiling.band_rows(b)[j]
            if row >= pshape[0]:
                continue
            targets, _ = geometry.tiles.row_targets(tiling.band_stretch(b)[j], tiling.tile)
            pix = (targets[None, :] + tiling.col_offsets(b)[:, None]).ravel()
            inside = pix[(pix >= 0) & (pix < pshape[1])]
            assert np.unique(inside).size == pshape[1], (b, j)


def test_sky_columns_average_as_few_network_outputs_at_the_poles(sky4_layouts):
    """Tiles whose outputs are independent (a network's foregrounds, beyond what kappa fixes): the
    stitched map is a taper-weighted mean of the tiles covering each pixel, so its variance falls
    with their number. With columns every ``stride`` pixels it falls toward the poles (the polar
    deficit of session 8); with sky columns it is the same at every declination."""
    shape, wcs, tilings = sky4_layouts
    dec = np.abs(_dec_deg(shape, wcs))
    std = {}
    for name, tiling in tilings.items():
        rng = np.random.default_rng(7)
        extraction = "sky" if name == "sky" else "exact"
        bands = ((b, rng.standard_normal((tiling.columns(b), 1, 64, 64))) for b in range(tiling.rows))
        out = geometry.stitch_map(bands, tiling, "quintic", extraction=extraction)[0]
        std[name] = {k: out[sel].std() for k, sel in
                     (("equator", dec < 20), ("60-75", (dec > 60) & (dec < 75)))}
    assert std["sky"]["60-75"] == pytest.approx(std["sky"]["equator"], rel=0.1)
    assert std["pixels"]["60-75"] < 0.8 * std["pixels"]["equator"]
