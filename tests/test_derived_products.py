"""Maps computed on read (issue 18 item 4): a realization stores its 8 base fields; the other 21 of
the 29 maps are computed on read, bit-identical to the materialised ones, index block by index
block."""

import json
import shutil

import numpy as np
import pytest
import scipy.constants as const
import zarr
from astropy.io import fits
from pixell import enmap
from skies import realization_maps, tiny_calibration, tiny_model_and_preset

import mmdl
from mmdl import cutouts, products
from mmdl.catalog import commit, open_catalog, open_intake_catalog, records
from mmdl.cli import main
from mmdl.geometry import fullsky_geometry
from mmdl.interchange import export_seed
from mmdl.pipeline.lease import SeedHeld, held
from mmdl.pipeline.products import materialize
from mmdl.pipeline.run import generate
from mmdl.readers.derived import DERIVATION_ATTR, derivation_record, index_block
from mmdl.readers.on_read import bounding_region
from mmdl.sky.spectral_index import (
    block_index_at,
    block_indices,
    scale_source_temperature,
    spectral_index_table,
)
from mmdl.sky.tsz import tsz_ratio
from mmdl.sky.units import T_CMB_K
from mmdl.store import STAGING, GroupWriter, MapGeometry, group_path

SEED = 3
BASE_ARRAYS = {"kappa", "ksz", "cmb", "tsz_148", "cib_148", "radio_148"}
FULL_ARRAYS = {"tsz", "cib", "radio", "total"}


def arrays_of(root, seed=SEED):
    names = set(zarr.open_group(str(group_path(root, "mmdl", seed, "car")), mode="r").array_keys())
    return names - {"dec", "ra", "freq"}


def every_map(root, seed=SEED) -> dict:
    return {p.key: mmdl.open_product(seed, p.component, p.frequency, stokes=p.stokes, root=root).values
            for p in products.PRODUCTS}


@pytest.fixture(scope="module")
def runs(module_tmp):
    """Seed 3 of the tiny calibrated model: base-only (``generate``'s default), and a copy materialised."""
    base = module_tmp("derived")
    model, preset = tiny_model_and_preset(base, tiny_calibration())
    generate(SEED, preset=preset, root=base / "base", model=model, progress=False)
    shutil.copytree(base / "base", base / "mat")
    materialize(base / "mat", "mmdl", SEED)
    return {"base": base / "base", "mat": base / "mat", "tmp": base}


def test_generate_stores_the_eight_base_fields_and_the_catalogue_lists_the_29(runs):
    assert arrays_of(runs["base"]) == BASE_ARRAYS  # kappa, ksz, cmb T/Q/U, tsz/cib/radio at 148: 8 maps
    assert arrays_of(runs["mat"]) == BASE_ARRAYS | FULL_ARRAYS
    for root in (runs["base"], runs["mat"]):
        df = open_catalog(root).df
        maps = df[df.derived_from.isna()]
        assert len(maps) == 29 and len(df) == 30  # and y
        assert ({(r.component, r.frequency, r.stokes) for r in maps.itertuples()}
                == {(p.component, p.frequency or "none", p.stokes or "none") for p in products.PRODUCTS})
    df = open_catalog(runs["base"]).df
    assert int(df[df.derived_from.isna()].on_read.sum()) == 21
    assert not open_catalog(runs["mat"]).df[lambda d: d.derived_from.isna()].on_read.any()


def test_maps_computed_on_read_equal_the_materialised_ones_bit_for_bit(runs):
    lazy, stored = every_map(runs["base"]), every_map(runs["mat"])
    for key in ("cib_090", "total_350", "tsz_148"):  # one content digest (the key of conversion caches)
        p = products.by_key(key)
        digests = {mmdl.open_product(SEED, p.component, p.frequency, root=root).attrs["content_digest"]
                   for root in (runs["base"], runs["mat"])}
        assert len(digests) == 1, key
    group = zarr.open_group(str(group_path(runs["mat"], "mmdl", SEED, "car")), mode="r")
    for p in products.PRODUCTS:
        assert lazy[p.key].dtype == np.float32
        assert np.array_equal(lazy[p.key], stored[p.key]), p.key
        if p.frequency is not None:  # what a plain zarr client reads
            raw = group[p.component][products.FREQUENCIES_GHZ.index(p.frequency)]
            assert np.array_equal(raw, lazy[p.key]), p.key
    assert np.array_equal(mmdl.open_product(SEED, "y", root=runs["base"]).values,
                          mmdl.open_product(SEED, "y", root=runs["mat"]).values)


def test_tsz_scales_by_the_analytic_f_x_ratio_and_totals_are_the_sums_of_their_parts(runs):
    maps = every_map(runs["base"])

    def f(nu_ghz):  # non-relativistic tSZ spectral function, from CODATA constants
        x = const.h * nu_ghz * 1e9 / (const.k * T_CMB_K)
        return x / np.tanh(x / 2) - 4

    t148 = maps["tsz_148"]
    assert np.count_nonzero(t148) > 1000
    for nu in products.FREQUENCIES_GHZ:
        assert tsz_ratio(nu) == pytest.approx(f(nu) / f(148), rel=1e-12)
        np.testing.assert_array_equal(maps[f"tsz_{nu:03d}"], t148 * np.float32(f(nu) / f(148)))
        parts = [maps["cmb_T"], maps["ksz"], maps[f"tsz_{nu:03d}"], maps[f"cib_{nu:03d}"],
                 maps[f"radio_{nu:03d}"]]
        total = parts[0] + parts[1] + parts[2] + parts[3] + parts[4]
        np.testing.assert_array_equal(maps[f"total_{nu:03d}"], total)
        for comp in products.SOURCE_MAPS:
            assert maps[f"{comp}_{nu:03d}"].min() >= 0, (comp, nu)
            # a source is where it is at 148 GHz, at every frequency but where the flux cut drops it
            assert not np.any(maps[f"{comp}_{nu:03d}"][maps[f"{comp}_148"] == 0])
    assert f(217) == pytest.approx(0, abs=0.02)  # the null near 217 GHz (a sanity check of f itself)


def _scaled_by_hand(src, nu, seed, comp, block, tables="mmdl", mode="full"):
    """``src`` (148 GHz, uK_CMB) at ``nu`` with the draws keyed by ``block`` of shape (by, bx), no
    flux cut: block (i, j)'s sources, in C order inside it, take SeedSequence([seed, code, i, j])."""
    out = np.zeros_like(src)
    by, bx = block
    for i in range(-(-src.shape[0] // by)):
        for j in range(-(-src.shape[1] // bx)):
            sub = src[i * by:(i + 1) * by, j * bx:(j + 1) * bx]
            mask = sub != 0
            alpha = block_index_at(seed, comp, (i, j), int(mask.sum()), nu, tables, mode)
            view = out[i * by:(i + 1) * by, j * bx:(j + 1) * bx]
            view[mask] = scale_source_temperature(sub[mask], nu, alpha)
    return out


def test_source_maps_take_the_draws_of_their_index_blocks_and_any_region_equals_the_whole_map(runs):
    root = runs["base"]
    rec = json.loads(json.dumps(dict(zarr.open_group(str(group_path(root, "mmdl", SEED, "car"))).attrs)))
    geom = MapGeometry.from_attrs(rec["geometry"])
    ny, nx = geom.chunks()
    assert geom.shape[1] // nx == 2  # two chunks per row at 16'
    block = tuple(rec[DERIVATION_ATTR]["index_block"])
    assert block == index_block(geom) == (135, 135) and ny % 135 == 0  # 25 blocks per 675 x 675 chunk
    for comp in ("cib", "radio"):
        base = mmdl.open_product(SEED, comp, 148, root=root).values
        whole = mmdl.open_product(SEED, comp, 90, root=root).values
        np.testing.assert_array_equal(whole, _scaled_by_hand(base, 90, SEED, comp, block))
    rng = np.random.default_rng(0)
    for comp in ("cib", "radio", "tsz", "total"):
        da = mmdl.open_product(SEED, comp, 90, root=root)
        assert da.data.chunks == ((ny,), (nx, nx))  # one dask task per store chunk
        whole = da.values
        np.testing.assert_array_equal(da.data.blocks[0, 1].compute(), whole[:, nx:])
        for _ in range(5):  # boxes across block and chunk edges
            r0, c0 = rng.integers(0, ny - 40), rng.integers(0, 2 * nx - 200)
            box = (slice(r0, r0 + rng.integers(1, 40)), slice(c0, c0 + rng.integers(1, 200)))
            np.testing.assert_array_equal(da.data[box].compute(), whole[box])
        np.testing.assert_array_equal(da.isel(dec=7, ra=[3, 700, 5]).values, whole[7, [3, 700, 5]])
    # a cutout reads equal to the materialised map's
    cut = cutouts.cutout(mmdl.open_product(SEED, "cib", 90, root=root), box=(100, 120, -10, 10))
    np.testing.assert_array_equal(cut.values, cutouts.cutout(
        mmdl.open_product(SEED, "cib", 90, root=runs["mat"]), box=(100, 120, -10, 10)).values)


def test_a_group_written_before_index_blocks_keeps_its_draws_keyed_by_store_chunk(tmp_path):
    record = derivation_record(5, "mmdl", "full", None, (135, 135))
    del record["index_block"]  # as groups of the first derived-products release recorded it
    _base_group(tmp_path, 5, "full", "mmdl", None, record=record)
    base = mmdl.open_product(5, "radio", 148, root=tmp_path).values
    got = mmdl.open_product(5, "radio", 277, root=tmp_path).values
    attrs = dict(zarr.open_group(str(group_path(tmp_path, "mmdl", 5, "car"))).attrs)
    geom = MapGeometry.from_attrs(attrs["geometry"])
    np.testing.assert_array_equal(got, _scaled_by_hand(base, 277, 5, "radio", geom.chunks()))
    assert not np.array_equal(got, _scaled_by_hand(base, 277, 5, "radio", (135, 135)))


def test_bounding_region_selects_what_numpy_indexing_selects():
    arr = np.arange(7 * 9).reshape(7, 9)
    for key in [(slice(2, 5), slice(None)), (3, slice(1, 8, 3)), (slice(None), [8, 0, 4]),
                (np.array([True, False] * 3 + [True]), -1), (Ellipsis, 2), (slice(5, 2),),
                (slice(None, None, 2), slice(None, None, 2)), (slice(None, None, -1), slice(None, None, -1)),
                (slice(None, None, 2), [1, 2, 3]), (slice(1, 6, 2), slice(0, 9, 3)), (slice(5, 0, -2), 0),
                ([], slice(None)), (slice(6, None, -3), [-1, 0])]:
        where, rest = bounding_region(key, arr.shape)
        assert all(isinstance(w, slice) and w.step is None for w in where)
        np.testing.assert_array_equal(arr[where][rest], arr[key])
    for bad in [(7, 0), (slice(None), [9]), (slice(None), [-10]), (0, 0, 0), (np.ones((7, 9), bool),)]:
        with pytest.raises(IndexError):
            bounding_region(bad, arr.shape)


def test_strided_and_fancy_reads_of_a_map_on_read_equal_the_whole_map(runs):
    da = mmdl.open_product(SEED, "cib", 277, root=runs["base"])
    whole = da.values
    np.testing.assert_array_equal(da.data[::2, ::3].compute(), whole[::2, ::3])
    np.testing.assert_array_equal(da.data[::-4, ::-5].compute(), whole[::-4, ::-5])
    np.testing.assert_array_equal(da.isel(dec=slice(None, None, 4), ra=[5, 900, 1300]).values,
                                  whole[::4][:, [5, 900, 1300]])


def test_partial_index_blocks_at_a_patch_edge_read_equal_to_materialised(tmp_path):
    # 301 x 650 pixels of the 16' sky: 301-pixel chunks (two and a 48-column one), 43-pixel blocks,
    # the last block column 5 pixels wide
    crop = (slice(200, 501), slice(100, 750))
    _base_group(tmp_path / "a", 5, "full", "mmdl", None, crop=crop)
    geom = MapGeometry.from_attrs(dict(zarr.open_group(str(group_path(tmp_path / "a", "mmdl", 5, "car"))
                                                       ).attrs)["geometry"])
    assert geom.shape == (301, 650) and index_block(geom) == (43, 43)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    materialize(tmp_path / "b", "mmdl", 5)
    for comp, nu in (("cib", 90), ("radio", 350), ("total", 30)):
        lazy = mmdl.open_product(5, comp, nu, root=tmp_path / "a")
        whole = lazy.values
        np.testing.assert_array_equal(whole, mmdl.open_product(5, comp, nu, root=tmp_path / "b").values)
        np.testing.assert_array_equal(lazy.data[250:301, 600:650].compute(), whole[250:301, 600:650])
    base = mmdl.open_product(5, "radio", 148, root=tmp_path / "a").values
    np.testing.assert_array_equal(mmdl.open_product(5, "radio", 350, root=tmp_path / "a").values,
                                  _scaled_by_hand(base, 350, 5, "radio", (43, 43)))


def test_index_blocks_of_a_chunk_side_without_a_usable_divisor_are_the_chunk():
    _, wcs = fullsky_geometry(0.5)
    assert index_block(MapGeometry.car((1031, 2000), wcs)) == (1031, 1031)  # a prime: whole chunks
    assert index_block(MapGeometry.car((634, 2000), wcs)) == (634, 634)  # 2 x 317: no side in [32, 150]
    assert index_block(MapGeometry.car((21600, 43200), wcs)) == (135, 135)


def test_materialize_is_idempotent_and_leaves_nothing_on_failure(runs):
    root = runs["tmp"] / "again"
    shutil.copytree(runs["base"], root)
    path = group_path(root, "mmdl", SEED, "car")
    before = records(root)

    def fail(_):
        raise RuntimeError("killed mid-way")

    with pytest.raises(RuntimeError, match="killed"):
        materialize(root, "mmdl", SEED, progress=fail)
    assert arrays_of(root) == BASE_ARRAYS and records(root) == before  # the old group, whole
    assert not [p for p in (root / "store" / STAGING).iterdir() if p.suffix == ".zarr"]
    assert main(["materialize", "--root", str(root), "--seed", str(SEED), "--no-progress"]) == 0
    assert arrays_of(root) == BASE_ARRAYS | FULL_ARRAYS
    stamp = (path / "zarr.json").stat().st_mtime_ns
    assert materialize(root, "mmdl", SEED) == path  # already materialised: untouched
    assert (path / "zarr.json").stat().st_mtime_ns == stamp
    assert main(["verify", "--root", str(root)]) == 0
    assert main(["verify", "--root", str(runs["base"])]) == 0


def test_export_writes_the_29_maps_and_y_as_fits(runs, tmp_path):
    files = export_seed(runs["base"], SEED, tmp_path)
    names = {p.reference_filename(SEED) for p in products.PRODUCTS}
    assert len(files) == 30 and {f.name for f in files} >= names
    for key in ("cib_090", "total_030", "tsz_350"):
        p = products.by_key(key)
        want = mmdl.open_product(SEED, p.component, p.frequency, root=runs["base"]).values
        with fits.open(tmp_path / f"{SEED:05d}" / p.reference_filename(SEED)) as hdul:  # astropy
            assert hdul[0].header["PRODUCT"] == key
            np.testing.assert_array_equal(hdul[0].data, want)
        path = tmp_path / f"{SEED:05d}" / p.reference_filename(SEED)
        np.testing.assert_array_equal(enmap.read_map(str(path)), want)


def _base_group(root, seed, mode, tables, cut, record=None, crop=None):
    """A base-only group of the 16' test sky with the ``derivation`` of ``mode``/``tables``/``cut``
    (or ``record``); ``crop``: (rows, cols) slices of the sky it holds (a patch)."""
    maps, shape, wcs = realization_maps(seed)
    if crop is not None:
        wcs = enmap.ndmap(np.zeros(shape, np.float32), wcs)[crop].wcs
        maps = {k: np.ascontiguousarray(m[crop]) for k, m in maps.items()}
        shape = maps["kappa"].shape
    geom = MapGeometry.car(shape, wcs)
    names = ["kappa", "ksz", "cmb", "tsz_148", "cib_148", "radio_148"]
    record = record or derivation_record(seed, tables, mode, cut, index_block(geom))
    writer = GroupWriter(root, "mmdl", seed, geom, components=names, attrs={DERIVATION_ATTR: record})
    writer.write("kappa", maps["kappa"])
    writer.write("ksz", maps["ksz"])
    for i, s in enumerate("TQU"):
        writer.write("cmb", maps[f"cmb_{s}"], index=i)
    for comp in ("tsz", "cib", "radio"):
        writer.write(f"{comp}_148", maps[f"{comp}_148"])
    writer.commit()
    commit(root, "mmdl", seed, "car", components=list(products.COMPONENTS))


@pytest.mark.parametrize(("mode", "tables", "cut"), [("reference", "reference", 7.0), ("full", "mmdl", None)])
def test_both_index_modes_read_equal_to_materialised(tmp_path, mode, tables, cut):
    _base_group(tmp_path / "a", 5, mode, tables, cut)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    materialize(tmp_path / "b", "mmdl", 5)
    lazy, stored = every_map(tmp_path / "a", 5), every_map(tmp_path / "b", 5)
    for key in lazy:
        assert np.array_equal(lazy[key], stored[key]), key
    # the draws of one block: reference mode reuses one normal per source (alpha = mean + sigma z)
    alphas = block_indices(5, "radio", (0, 1), 1000, tables, mode)
    mean, cov = spectral_index_table("radio", tables)
    z = (alphas - mean) / np.sqrt(np.diag(cov))
    if mode == "reference":
        np.testing.assert_allclose(z, np.repeat(z[:, :1], 5, axis=1), atol=1e-4)
    else:
        assert np.corrcoef(z.T)[0, 4] < 0.99
    assert not np.array_equal(alphas, block_indices(5, "radio", (0, 0), 1000, tables, mode))
    assert np.array_equal(alphas, block_indices(5, "radio", (0, 1), 1000, tables, mode))


def test_plain_clients_see_the_stored_maps_and_conversions_serve_the_others(runs):
    for root, n in ((runs["base"], 8), (runs["mat"], 29)):
        cat = open_intake_catalog(root / "catalog" / "mmdl.yaml")
        assert len([e for e in cat.entries if e.endswith("_car")]) == n  # intake: the stored maps
        np.testing.assert_array_equal(cat(seed=SEED)["cib_148_car"].read().values,
                                      mmdl.open_product(SEED, "cib", 148, root=root).values)
    for comp in ("cib", "tsz"):  # the pixel and the harmonic route, lazily to HEALPix
        lazy = mmdl.open_product(SEED, comp, 90, pixelization="healpix", root=runs["base"])
        stored = mmdl.open_product(SEED, comp, 90, pixelization="healpix", root=runs["mat"])
        np.testing.assert_array_equal(lazy.values, stored.values)


def test_generate_materialize_stores_all_maps_in_one_commit_and_materialize_takes_the_lease(runs):
    """``generate(materialize=True)`` writes the maps computed on read in its own commit, equal to
    ``materialize``'s; ``materialize`` refuses a seed whose lease another live run holds."""
    tmp = runs["tmp"] / "one-commit"
    model, preset = tiny_model_and_preset(tmp, tiny_calibration())
    generate(SEED, preset=preset, root=tmp / "r", model=model, progress=False, materialize=True)
    assert arrays_of(tmp / "r") == BASE_ARRAYS | FULL_ARRAYS
    ours, theirs = every_map(tmp / "r"), every_map(runs["mat"])
    for key in ours:
        np.testing.assert_array_equal(ours[key], theirs[key], err_msg=key)
    with held(runs["base"], "mmdl", SEED, "generate --seed 3"), pytest.raises(SeedHeld, match="generate"):
        materialize(runs["base"], "mmdl", SEED)
    assert arrays_of(runs["base"]) == BASE_ARRAYS


def test_a_release_mixing_materialised_and_base_only_seeds_reads_every_intake_entry(runs, tmp_path):
    """One release, seed 3 base-only and seed 4 materialised: the 148 GHz entries read the base
    array for both, and an entry of a map computed on read lists only the seeds that store it."""
    root = tmp_path / "mixed"
    shutil.copytree(runs["base"], root)
    src, dst = group_path(runs["mat"], "mmdl", SEED, "car"), group_path(root, "mmdl", 4, "car")
    shutil.copytree(src, dst)
    rec = next(r for r in records(runs["mat"]) if int(r["seed"]) == SEED)
    attrs = zarr.open_group(str(dst), mode="r+").attrs
    attrs["seed"] = 4
    commit(root, "mmdl", 4, "car", components=rec["components"], provenance=rec.get("provenance"))
    cat = open_intake_catalog(root / "catalog" / "mmdl.yaml")
    for seed in (SEED, 4):
        np.testing.assert_array_equal(cat["tsz_148_car"](seed=seed).read().values,
                                      every_map(runs["base"])["tsz_148"])
    assert json.dumps(cat["tsz_090_car"].metadata["seeds"]) == json.dumps("4")
