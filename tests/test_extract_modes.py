"""The two tile-extraction modes: 'reference' equals the reference code's algorithm, written here from
its description (cosmikyu.md section 3; sehgal.py ``_generate_xgrid_info``, ``_get_sampled``,
``_get_reprojected``); 'exact' passes RA power through an identity round trip at every declination;
a calibration records its mode and a run in another is refused."""

import itertools
import json

import numpy as np
import pytest
from pixell import enmap, utils
from scipy import ndimage
from scipy.interpolate import CubicSpline, interp1d
from skies import tiny_model_and_preset

from mmdl import geometry
from mmdl.geometry.tiles import SMOOTH_METHODS, Tiling, reference_positions
from mmdl.pipeline.calibration import Calibration
from mmdl.pipeline.model import load_model
from mmdl.pipeline.presets import load_preset
from mmdl.pipeline.run import Realization

RES = 4.0  # arcmin: a (2700, 5400) full sky, 25 x 50 tiles of 128 px


@pytest.fixture(scope="module")
def sky4():
    shape, wcs = geometry.fullsky_geometry(RES)
    return shape, wcs, geometry.tiling_for(shape, wcs)


def reference_xgrid(shape, wcs, y, tile=128, overlap=20):
    """The reference's x-grid of CAR row y for every tile column: (cols, tile) float32."""
    widths = enmap.pixshapemap(shape, wcs)[1, :, 0] / utils.arcmin  # physical pixel widths [arcmin]
    xscale = RES / widths[y]
    half = xscale * tile / 2
    cols = int(np.ceil((shape[1] - overlap) / (tile - overlap)))
    grid = np.zeros((cols, tile))
    for c in range(cols):
        xmid = c * (tile - overlap) + tile // 2
        grid[c] = np.linspace(int(xmid - half), int(xmid + half), tile)
    return grid.astype(np.float32)


def reference_tiles(m, shape, wcs, band, tile=128, overlap=20):
    """(cols, tile, tile): each row's periodic cubic spline at its x-grid mod nx (float32 arithmetic)."""
    nx = shape[1]
    rows = []
    for j in range(tile):
        y = band * (tile - overlap) + j
        spline = CubicSpline(np.arange(nx + 1), np.append(m[y], m[y, 0]), bc_type="periodic")
        rows.append(spline(reference_xgrid(shape, wcs, y, tile, overlap) % nx))
    return np.stack(rows, axis=1)


def reference_stitch(tiles, shape, wcs, band, taper, kind, tile=128, overlap=20):
    """The band's (numerator, weight) (tile, nx): interp1d of each tapered tile row onto the integer
    pixels from ceil(first x) to floor(last x), wrapped mod nx and summed."""
    nx = shape[1]
    num, den = np.zeros((tile, nx)), np.zeros((tile, nx))
    for j in range(tile):
        xgrid = reference_xgrid(shape, wcs, band * (tile - overlap) + j, tile, overlap)
        for c, xvals in enumerate(xgrid):
            xin = np.arange(int(np.ceil(xvals[0])), int(np.floor(xvals[-1])) + 1)[:nx]
            w = taper[j] * taper
            num[j, xin % nx] += interp1d(xvals, tiles[c, j] * w, kind=kind, assume_sorted=True)(xin)
            den[j, xin % nx] += interp1d(xvals, w, kind=kind, assume_sorted=True)(xin)
    return num, den


def test_quintic_extraction_equals_scipy_map_coordinates(sky4):
    shape, _wcs, tiling = sky4
    m = np.random.default_rng(4).normal(size=shape)
    band = 9
    tiles = geometry.extract_band(m, tiling, band, method="quintic", dtype=np.float64)
    x = geometry.extract.sample_positions(tiling, band)
    for j in (0, 77, 127):
        row = m[tiling.band_rows(band)[j]]
        want = ndimage.map_coordinates(row, [x[j].ravel()], order=5, mode="grid-wrap").reshape(x[j].shape)
        np.testing.assert_allclose(tiles[:, j, :], want, atol=1e-10)


@pytest.mark.parametrize("extraction", ["exact", "reference"])
def test_constant_map_roundtrips_in_both_modes(extraction):
    shape, wcs = geometry.fullsky_geometry(8.0)
    tiling = geometry.tiling_for(shape, wcs, tile=64, overlap=10)  # 21 x 42 tiles, poles included
    extract, stitch = SMOOTH_METHODS[extraction]
    bands = ((b, geometry.extract_band(np.full(shape, 3.25), tiling, b, method=extract, extraction=extraction)
              [:, None].repeat(2, axis=1)) for b in range(tiling.rows))
    out = geometry.stitch_map(bands, tiling, [stitch, "nearest"], extraction=extraction)
    np.testing.assert_allclose(out, 3.25, rtol=2e-6)


@pytest.mark.parametrize("band", [3, 12, 21])  # -68, -4, +60 deg; bands 1 and 23 hold capped stretches
def test_reference_mode_equals_the_reference_algorithm(sky4, band):
    shape, wcs, tiling = sky4
    m = np.random.default_rng(band).normal(size=shape)
    ours = geometry.extract_band(m, tiling, band, method="cubic", dtype=np.float64, extraction="reference")
    want = reference_tiles(m, shape, wcs, band)
    np.testing.assert_allclose(ours, want, rtol=0, atol=1e-10)
    # stitching: interp1d 'linear' (smooth fields) and 'nearest' (sources) on the same x-grid; the
    # taper is mmdl's (the reference's orphics window differs by < 4e-5 at the edges, paper-vs-reference 1.8)
    taper = tiling.taper()
    num, den = geometry.stitch_band(want[:, None].repeat(2, axis=1), tiling, band, ["linear", "nearest"],
                                    extraction="reference")
    for c, kind in enumerate(("linear", "nearest")):
        rnum, rden = reference_stitch(want, shape, wcs, band, taper, kind)
        np.testing.assert_allclose(den[c], rden, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(num[c], rnum, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("band", [0, 1, 23, 24])  # the polar bands: rows of stretch 7 to 2900
def test_polar_stitching_equals_interp1d_on_the_sample_positions(sky4, band):
    """Rows of stretch >= 2 are stitched by cumulative sums of pieces (``stitch_row_pieces``): the
    same sums as scipy's interp1d of every tapered tile row on the pixels it spans, wrapped."""
    _shape, _wcs, tiling = sky4
    rng = np.random.default_rng(band)
    cols, nx = tiling.columns(band), tiling.shape[1]
    smooth = np.cumsum(rng.normal(size=(cols, 128, 128)), axis=-1)
    sources = np.where(rng.uniform(size=(cols, 128, 128)) < 0.02, rng.pareto(1.5, (cols, 128, 128)), 0.0)
    num, den = geometry.stitch_band(np.stack([smooth, sources], axis=1), tiling, band, ["linear", "nearest"],
                                    extraction="reference")
    taper = tiling.taper()
    for j in (0, 1, 64, 126, 127):
        x = reference_positions(tiling, band, j)[0]
        for c, (tiles, kind) in enumerate(((smooth, "linear"), (sources, "nearest"))):
            want, weight = np.zeros(nx), np.zeros(nx)
            for col, xs in enumerate(x):
                pix = np.arange(int(np.ceil(xs[0])), int(np.floor(xs[-1])) + 1)
                w = taper[j] * taper
                np.add.at(want, pix % nx, interp1d(xs, tiles[col, j] * w, kind=kind, assume_sorted=True)(pix))
                np.add.at(weight, pix % nx, interp1d(xs, w, kind=kind, assume_sorted=True)(pix))
            np.testing.assert_allclose(den[c, j], weight, rtol=1e-6)
            np.testing.assert_allclose(num[c, j], want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
        np.testing.assert_array_equal(num[1, j] != 0, want != 0)  # the sources' empty pixels stay exactly 0


# The RA power transfer of an identity round trip (extract, stitch, no network) on the paper geometry:
# 0.5' pixels, 128-pixel tiles overlapping by 20, one band of 128 CAR rows centred on each declination
# with its own stretches 1/cos(dec). Extraction and stitching act on each CAR row alone (no
# interpolation across rows; the row taper cancels in numerator / weight), so one band is the whole
# computation for those rows. The ring is shortened to 4320 pixels (40 tile columns, still periodic):
# the sample phases within a tile, which set the transfer, are those of the 43200-pixel ring, and a
# row mode m (cycles per ring) is l = m * 43200 / 4320 / cos(dec) on the sky.
PAPER_RES, NX_STRIP, LMAX_IN = 0.5, 4320, 10000
L_EDGES = np.array([2000, 4000, 6000, 7000, 7500, 8500, 9000])


def strip(dec0: float) -> tuple[Tiling, np.ndarray]:
    dec = np.radians(dec0 + (np.arange(128) - 63.5) * PAPER_RES / 60)
    s = 1 / np.cos(dec)
    return Tiling((128, NX_STRIP), 128, 20, 1, 40, True, s), dec


def ra_transfer(dec0: float, extraction: str, seed: int = 0) -> np.ndarray:
    """Output / input power along RA in the bins ``L_EDGES`` for rows band-limited at LMAX_IN."""
    tiling, dec = strip(dec0)
    rng = np.random.default_rng(seed)
    m = np.arange(NX_STRIP // 2 + 1)
    ell = m[None, :] * (43200 / NX_STRIP) / np.cos(dec)[:, None]
    coef = (rng.normal(size=ell.shape) + 1j * rng.normal(size=ell.shape)) * ((ell <= LMAX_IN) & (m > 0))
    rows = np.fft.irfft(coef, NX_STRIP, axis=1)
    smooth = SMOOTH_METHODS[extraction]  # the smooth fields' (extract, stitch) methods of the mode
    tiles = geometry.extract_band(rows, tiling, 0, smooth[0], dtype=np.float64, extraction=extraction)
    num, den = geometry.stitch_band(tiles[:, None], tiling, 0, smooth[1], extraction=extraction)
    out = np.fft.rfft(num[0] / den[0], axis=1)
    p_in, p_out = np.abs(np.fft.rfft(rows, axis=1)) ** 2, np.abs(out) ** 2
    sel = [(ell >= lo) & (ell < hi) for lo, hi in itertools.pairwise(L_EDGES)]
    return np.array([p_out[s].sum() / p_in[s].sum() for s in sel])


@pytest.mark.parametrize("dec0", [0, 1, 3, 6, 10, 20, 45, 60, 80])
def test_exact_mode_passes_ra_power_to_l9000_at_every_declination(dec0):
    transfer = ra_transfer(dec0, "exact")
    assert np.all(np.abs(transfer - 1) < 0.02), transfer  # measured: >= 0.999 everywhere


def test_reference_mode_loses_a_fifth_at_l8000_at_every_declination():
    at_8000 = [ra_transfer(dec0, "reference")[4] for dec0 in (0, 6, 60)]  # l in [7500, 8500)
    # measured 0.768, 0.770, 0.789 (paper-vs-reference 1.10: 0.78, 0.79 at 0 and 60 deg), the loss
    # its transfer functions undo: about uniform in declination, unlike mmdl's former linear stitching
    np.testing.assert_allclose(at_8000, 0.78, atol=0.03)
    assert np.ptp(at_8000) < 0.03


def test_calibration_records_its_mode_and_a_run_in_another_is_refused(tmp_path):
    tf = {"kappa": np.linspace(1.0, 1.2, 50)}
    path = Calibration(transfer_1d=tf, tile_extraction="reference").write(tmp_path / "cal.npz")
    cal = Calibration.read(path)
    assert cal.tile_extraction == "reference"
    cal.check_tile_extraction("reference")
    with pytest.raises(ValueError, match="fitted with tile_extraction = 'reference', but the preset uses "
                                         "tile_extraction = 'exact'"):
        cal.check_tile_extraction("exact")
    # a version-2 file written before the key existed: fitted by mmdl on its own positions, 'exact'
    with np.load(path) as f:
        old = {k: f[k] for k in f.files if k != "tile_extraction"}
    assert Calibration.from_arrays(old).tile_extraction == "exact"
    assert Calibration().tile_extraction is None  # no corrections: any mode
    Calibration().check_tile_extraction("reference")
    with pytest.raises(ValueError, match="tile_extraction 'nearest'; valid: exact, sky, reference"):
        Calibration.from_arrays({**old, "tile_extraction": np.str_("nearest")})
    # the pipeline refuses at the bands stage, before any tile is cut
    model, preset = tiny_model_and_preset(tmp_path)
    cal.write(model / "calibration.npz")
    meta = json.loads((model / "model.json").read_text())
    (model / "model.json").write_text(json.dumps({**meta, "calibration": "calibration.npz"}))
    real = Realization(0, preset=preset, root=tmp_path, model=model)
    with pytest.raises(ValueError, match="'reference'.*'exact'"):
        real.run_stage("bands")
    assert not real.workdir.path.joinpath("bands").exists()


def test_shipped_calibrations_fit_their_presets():
    demo = load_model("demo").calibration
    assert demo and demo.tile_extraction == "sky" == load_preset("demo").tile_extraction
    with pytest.raises(ValueError, match="preset uses tile_extraction = 'reference'"):
        demo.check_tile_extraction(load_preset("paper").tile_extraction)
