"""The report renders from a real store: files exist, the page references every figure, a reference
lacking a component is skipped with a note, and a figure of a known input draws the expected curve."""

import re

import numpy as np
import pytest
from pixell import curvedsky, enmap

from mmdl import geometry, products
from mmdl.catalog import commit
from mmdl.cli import main
from mmdl.sky import theory_spectra
from mmdl.store import GroupWriter, MapGeometry, component_axis

RES = 30.0
LMAX = 167  # the report's default band limit at 30' (10000 x 0.5 / 30, rounded)
COMPS = ("kappa", "ksz", "tsz", "cib", "radio")


def _sky(shape, wcs, seed):
    """kappa: a Gaussian draw of the theory C_L^kk; the rest: simple correlated fields and sources."""
    rng = np.random.default_rng(seed)
    cl = theory_spectra(3 * LMAX)["kk"]
    kappa = curvedsky.alm2map(curvedsky.rand_alm(cl, lmax=LMAX, seed=seed), enmap.zeros(shape, wcs))
    ksz = 2.0 * rng.standard_normal(shape) + 50 * kappa
    tsz = -np.abs(3.0 * rng.standard_normal(shape)) * (1 + 20 * np.abs(kappa))
    cib = (rng.random(shape) < 5e-3) * rng.pareto(1.5, shape) * 30.0
    radio = (rng.random(shape) < 1e-3) * rng.pareto(1.2, shape) * 60.0
    return {"kappa": np.asarray(kappa), "ksz": ksz, "tsz": tsz, "cib": cib, "radio": radio}, cl


def _write(root, release, seed, comps=COMPS):
    shape, wcs = geometry.fullsky_geometry(RES)
    maps, cl = _sky(shape, wcs, seed)
    writer = GroupWriter(root, release, seed, MapGeometry.car(shape, wcs), components=list(comps))
    for comp in comps:
        axis, labels = component_axis(comp)
        for i, nu in enumerate(labels or [None]):
            scale = 1.0 if nu is None else products.FREQUENCIES_GHZ.index(nu) * 0.1 + 0.5
            writer.write(comp, (maps[comp] * scale).astype(np.float32), index=i if axis else None)
    writer.commit()
    commit(root, release, seed, "car", components=list(comps))
    return maps, cl


@pytest.fixture(scope="module")
def store(module_tmp):
    root = module_tmp("reportroot")
    truth = {s: _write(root, "mmdl", s) for s in (0, 1, 2)}
    _write(root, "mock", 0, comps=("kappa", "ksz", "tsz", "cib"))  # no radio
    return root, truth


def test_report_renders_every_figure_and_notes_missing_components(store, tmp_path):
    root, _ = store
    out = tmp_path / "rep"
    assert main(["report", "--root", str(root), "--seed", "1", "--reference", "mock:0", "--seeds", "0-1",
                 "--out", str(out), "--bispectrum-lmax", "150"]) == 0
    pngs = sorted(p.name for p in out.glob("*.png"))
    expected = {"maps.png", "power_spectra.png", "cross_correlation.png", "pdf.png", "minkowski.png",
                "source_counts.png", "bispectrum.png", "bispectrum_squeezed.png", "lensing.png",
                "scatter.png"}
    assert expected <= set(pngs)
    page = (out / "index.html").read_text()
    assert set(re.findall(r"<img src='([^']+)'", page)) == set(pngs)
    assert "reference mock:0 has no radio" in page
    # the table of distances: spectra, PDFs, Minkowski, counts, bispectra, r_l, lensing for the shared
    # components
    for stat in ("power spectrum", "one-point PDF", "Minkowski chi", "source counts", "bispectrum",
                 "cross-correlation r_l", "lensing reconstruction", "lensing foreground bias"):
        assert f"<td>{stat}</td>" in page, stat
    summary = page[page.index("Summary distances"):]
    summary = summary[:summary.index("</table>")]
    assert "<td>radio</td>" not in summary  # no distance without a reference radio map


def test_power_spectrum_figure_of_a_known_input_draws_its_cl(store):
    from mmdl.report import compute_statistics, load_dataset, plot_power_spectra

    root, truth = store
    ds = load_dataset(0, "mmdl", root, components=("kappa",))
    st = compute_statistics(ds)
    fig = plot_power_spectra(st, None, {"main": "mmdl:0"})
    ax = fig.axes[0]
    assert ax.get_xlabel() == r"$\ell$" and "C_" in ax.get_ylabel() and ax.get_legend() is not None
    line = ax.get_lines()[0]
    lc, dl = np.asarray(line.get_xdata()), np.asarray(line.get_ydata())
    cl = truth[0][1]
    ell = np.arange(len(cl))
    want = np.interp(lc, ell, ell * (ell + 1) * cl / (2 * np.pi))
    sel = lc > 30
    # log bins of relative width ~ 0.15: Knox error per bin <~ 25% at l = 30, falling with l
    assert np.all(np.abs(dl[sel] / want[sel] - 1)
                  < 4 * np.sqrt(2 / ((2 * lc[sel] + 1) * 0.15 * lc[sel])) + 0.02)


def test_report_without_reference_and_bad_reference(store, tmp_path):
    root, _ = store
    assert main(["report", "--root", str(root), "--seed", "0", "--reference", "mock",
                 "--out", str(tmp_path / "x")]) == 2
    assert main(["report", "--root", str(root), "--seed", "7", "--out", str(tmp_path / "y")]) == 2


def test_products_and_cutouts_carry_their_geometry_into_the_statistics(store):
    import mmdl
    from mmdl import stats as S

    root, truth = store
    da = mmdl.open_product(0, "kappa", root=root)
    sm = S.as_map(da)
    assert sm.kind == "car" and S.default_lmax(sm) == LMAX
    stored = S.power_spectrum(da, lmax=LMAX)
    direct = S.power_spectrum(enmap.ndmap(truth[0][0]["kappa"], sm.wcs), lmax=LMAX)
    np.testing.assert_allclose(stored[2:], direct[2:], rtol=1e-4)  # float32 storage
    cut = mmdl.cutout(da, box=(30, 70, -20, 20))
    patch = S.as_map(cut)
    assert patch.kind == "patch" and patch.shape == cut.shape
    # the rebuilt WCS puts every pixel where the cutout's coordinates say
    pos = np.degrees(enmap.pix2sky(patch.shape, patch.wcs,
                                   [[0, patch.shape[0] - 1], [0, patch.shape[1] - 1]]))
    np.testing.assert_allclose(pos[0], cut["dec"].values[[0, -1]], atol=1e-6)
    np.testing.assert_allclose(np.mod(pos[1], 360), np.mod(cut["ra"].values[[0, -1]], 360), atol=1e-6)
    assert abs(patch.pixel_size[0] - RES) < 1e-9 and patch.pixel_size[1] < RES


def test_report_checks_see_stripes_and_negative_source_pixels(store):
    """A realization whose kSZ carries stripes (a random function of the column) and whose radio map
    carries a diffuse zero-mean field: its grid-axis ratio and pixel fractions say so, the reference's
    do not, and the cutouts figure prints the ratio in every panel title."""
    from pixell import enmap

    from mmdl.report import (
        Dataset,
        Options,
        check_tables,
        compute_statistics,
        gaussian_moments,
        moment_comparison,
        plot_cutouts,
    )

    _root, truth = store
    shape, wcs = geometry.fullsky_geometry(RES)
    maps = truth[0][0]
    rng = np.random.default_rng(3)
    bad = dict(maps)
    bad["ksz"] = maps["ksz"] + 0.5 * maps["ksz"].std() * rng.standard_normal(shape[1])[None, :]
    bad["radio"] = maps["radio"] + 0.01 * rng.standard_normal(shape)
    ref_ds = Dataset("ref", 0, "ref:0", {c: enmap.ndmap(maps[c], wcs) for c in ("kappa", "ksz", "radio")})
    bad_ds = Dataset("bad", 0, "bad:0", {c: enmap.ndmap(bad[c], wcs) for c in ("kappa", "ksz", "radio")})
    opts = Options(grid_patch=100, bispectrum_lmax=60)
    ref, main = compute_statistics(ref_ds, opts), compute_statistics(bad_ds, opts)
    g_ref, g_bad = ref["grid_axis"]["ksz"], main["grid_axis"]["ksz"]
    assert abs(g_ref["ratio"] - 1) < 4 * g_ref["error"] + 0.05
    assert g_bad["ratio"] - 1 > 4 * g_bad["error"] and g_bad["ratio"] > 1.5
    assert ref["pixel_fractions"]["radio"]["negative"] == 0
    frac = main["pixel_fractions"]["radio"]
    assert 0.4 < frac["negative"] < 0.6 < frac["nonzero"] and frac["min_mjy"] < 0
    cmp = moment_comparison(main, ref, gaussian_moments(ref, opts))
    assert set(cmp) == {"kappa", "ksz", "radio"} and all(isinstance(v["closer"], bool) for v in cmp.values())
    # the same radio sources plus a small diffuse field keep their non-Gaussian moments
    assert cmp["radio"]["closer"]
    labels = {"main": "bad:0", "ref": "ref:0 (reference)"}
    tables = {t[0]: t for t in check_tables(main, ref, cmp, labels)}
    assert {"Grid-axis power (stripes, tile seams)", "Band moments against a Gaussian baseline",
            "Source-map pixels"} == set(tables)
    ksz_row = next(r for r in tables["Grid-axis power (stripes, tile seams)"][3] if r[0] == "ksz")
    assert ksz_row[1].startswith(f"{g_bad['ratio']:.3f}")
    fig = plot_cutouts({"main": bad_ds, "ref": ref_ds}, labels, {"main": main, "ref": ref}, opts)
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert len(titles) == 3 * 2 * 3 and all("grid-axis" in t for t in titles)
    # rows: kappa, ksz, radio; the striped kSZ cutouts (40 x 40 px at 30') stand out
    ksz = [re.fullmatch(r"(.*)\ndec ([-+]\d+): grid-axis (\S+)", t).groups() for t in titles[6:12]]
    r_bad = [float(r) for who, _, r in ksz if who == "bad:0"]
    r_ref = [float(r) for who, _, r in ksz if who != "bad:0"]
    assert len(r_bad) == len(r_ref) == 3, ksz
    assert np.mean(r_bad) > 1.5 and np.mean(r_bad) > np.mean(r_ref) + 0.3, ksz
