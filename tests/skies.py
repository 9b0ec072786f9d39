"""Small realizations written through the real store, for the store/catalogue/conversion tests."""

import numpy as np
from pixell import curvedsky, enmap

from mmdl import geometry, products
from mmdl.catalog import commit
from mmdl.store import GroupWriter, MapGeometry, component_axis

RES = 16.0  # arcmin: (675, 1350) full sky
LMAX = 300  # band limit of the smooth test maps (below the 16' CAR and nside-256 limits)


def smooth_map(shape, wcs, seed, lmax=LMAX):
    ell = np.arange(lmax + 1.0)
    cl = np.zeros(lmax + 1)
    cl[2:] = ell[2:] ** -2.0
    return np.asarray(curvedsky.alm2map(curvedsky.rand_alm(cl, lmax=lmax, seed=seed),
                                        enmap.zeros(shape, wcs)))


def source_map(shape, seed, density=1e-3):
    rng = np.random.default_rng(seed)
    return (rng.random(shape) < density) * rng.uniform(1, 50, shape)


def realization_maps(seed, res=RES):
    """{product key: (ny, nx) float32} for all 29 products; total = sum of its parts."""
    shape, wcs = geometry.fullsky_geometry(res)
    maps = {}
    for i, p in enumerate(products.PRODUCTS):
        if p.component in ("cib", "radio"):
            maps[p.key] = source_map(shape, 1000 * seed + i).astype(np.float32)
        elif p.component != "total":
            maps[p.key] = smooth_map(shape, wcs, 1000 * seed + i).astype(np.float32)
    for nu in products.FREQUENCIES_GHZ:
        maps[f"total_{nu:03d}"] = (maps["cmb_T"] + maps["ksz"] + maps[f"tsz_{nu:03d}"]
                                   + maps[f"cib_{nu:03d}"] + maps[f"radio_{nu:03d}"])
    return maps, shape, wcs


def write_maps(root, seed, maps, geom, release="mmdl", pixelization="car", overwrite=False):
    writer = GroupWriter(root, release, seed, geom, attrs={"model": "test sky"}, overwrite=overwrite)
    for comp in products.COMPONENTS:
        axis, labels = component_axis(comp)
        for i, label in enumerate(labels or [None]):
            key = products.product(comp, label if axis == "freq" else None,
                                   label if axis == "stokes" else None).key
            writer.write(comp, maps[key], index=i if axis else None)
    writer.commit()
    commit(root, release, seed, pixelization)


def write_realization(root, seed, release="mmdl", res=RES):
    maps, shape, wcs = realization_maps(seed, res)
    write_maps(root, seed, maps, MapGeometry.car(shape, wcs), release)
    return maps, shape, wcs


TINY_PRESET = """name = "tiny"
description = "16 arcmin, 32-pixel tiles, a random-weight model: for tests only"
res_arcmin = 16.0
tile = 32
overlap = 5
lmax = 312
lmax_cmb = 312
batch_size = 512
flux_cut_mjy = 7.0
flux_cut_all_frequencies = false
model = "none"
kappa_spectrum = "mmdl"
cmb_spectra = "mmdl"
spectral_index_tables = "mmdl"
spectral_index_mode = "full"
tile_extraction = "exact"
optional_products = []
"""


def modulation_arrays(lmax=312, passes=2, components=("cib",)) -> dict:
    """Calibration arrays of source modulations for the tiny preset: a gentle suppression of the
    contrast at low ell and a kappa term, then in each pass a table that scales fluxes by 0.9.
    A tsz modulation comes with the pixel table it follows, which makes the tSZ a decrement."""
    ell = np.arange(lmax + 1.0)
    beta = np.tile(1.0 - 0.5 * np.exp(-ell / 60.0), (passes, 1))
    alpha = np.tile(3.0 * np.exp(-ell / 80.0), (passes, 1))
    fluxes = np.tile(np.linspace(0.05, 30.0, 31), (passes, 1))
    out = {}
    for c in components:
        out |= {f"mod_{c}_alpha": alpha, f"mod_{c}_beta": beta, f"mod_{c}_in": fluxes,
                f"mod_{c}_out": 0.9 * fluxes}
    if "tsz" in components:
        values = np.linspace(-200.0, 200.0, 41)
        out |= {"pix_tsz_in": values, "pix_tsz_out": np.minimum(values, 0.0)}
    return out


def tiny_model_and_preset(base, calibration=None):
    """A random-weight 32-px model directory and the 16' preset that runs it: (model, preset) paths.
    With ``calibration`` (arrays, e.g. :func:`tiny_calibration`) the model carries it."""
    import torch

    from mmdl import nets
    from mmdl.pipeline.model import save_model_dir

    torch.manual_seed(0)
    pix = nets.UNetGenerator(base=8, depth=5, max_width=32, tile=32).eval()
    vae = nets.VAEGANGenerator(base=8, depth=4, tile=32).eval()
    if calibration is None:
        model = save_model_dir(base / "model", pix, vae, name="tiny-random",
                               trained_on="nothing: random weights")
    else:
        model = save_model_dir(base / "model", pix, vae, name="tiny-calibrated", trained_on="nothing",
                               calibration=calibration)
    preset = base / "tiny.toml"
    preset.write_text(TINY_PRESET)
    return model, preset


def tiny_calibration(shape=(675, 1350), lmax=312) -> dict:
    """Calibration arrays for the tiny preset that exercise every correction the pipeline applies:
    2-D and 1-D transfer functions, a pixel table, the kappa mixing, source tables with and without
    the peak collapse (smooth, gentle gains drawn from a fixed generator)."""
    rng = np.random.default_rng(7)
    ny, nx = shape
    ell = np.arange(lmax + 1.0)

    def fourier(n):
        k = np.abs(np.fft.fftfreq(n))
        return 1.0 + 0.2 * np.sin(12 * k) * rng.uniform(0.5, 1.0)

    smooth_gain = 1.0 + 0.1 * np.cos(ell / 40.0)
    fluxes = np.linspace(0.1, 20.0, 41)
    return {
        "tf2d_kappa_py": fourier(ny), "tf2d_kappa_px": fourier(nx), "tf1d_kappa": smooth_gain,
        "tf1d_tsz": smooth_gain[::-1].copy(),
        "pix_ksz_in": np.linspace(-5.0, 5.0, 21), "pix_ksz_out": 1.2 * np.linspace(-5.0, 5.0, 21) ** 3 / 25.0,
        "mix_ksz_alpha": 0.5 * np.exp(-ell / 100.0), "mix_ksz_beta": 1.0 + 0.05 * np.sin(ell / 30.0),
        "src_cib_in": fluxes, "src_cib_out": 0.8 * fluxes, "src_cib_peaks": np.int64(0),
        "src_radio_in": fluxes, "src_radio_out": 1.5 * fluxes, "src_radio_peaks": np.int64(1),
        "mix_tsz_alpha": 1e-3 * np.exp(-ell / 50.0), "mix_tsz_beta": np.ones(lmax + 1),
        "version": np.int64(2),
    }
