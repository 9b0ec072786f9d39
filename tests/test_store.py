import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import xarray as xr
import zarr
from skies import realization_maps, write_realization

from mmdl import products
from mmdl.catalog import commit, open_catalog, records
from mmdl.readers.api import open_product
from mmdl.store import GroupWriter, MapGeometry, clean_staging, group_path, verify_group

HERE = os.path.dirname(__file__)


@pytest.fixture(scope="module")
def sky(module_tmp):
    root = module_tmp("root")
    maps, shape, wcs = write_realization(root, 7)
    return root, maps, shape, wcs


def test_round_trip_is_exact_and_attributes_are_complete(sky):
    root, maps, shape, _wcs = sky
    for p in products.PRODUCTS:
        da = open_product(7, p.component, p.frequency, stokes=p.stokes, root=root)
        np.testing.assert_array_equal(da.values, maps[p.key])
        assert da.attrs["units"] == p.units
    g = zarr.open_group(str(group_path(root, "mmdl", 7, "car")), mode="r")
    assert g.attrs["geometry"]["wcs"]["CTYPE1"] == "RA---CAR"
    assert g.attrs["geometry"]["resolution_arcmin"] == pytest.approx(16.0)
    assert g.attrs["seed"] == 7 and g.attrs["mmdl_version"] and g.attrs["model"] == "test sky"
    assert "ICRS" in g.attrs["frame"]
    arr = g["tsz"]
    assert arr.shape == (6,) + shape and arr.dtype == np.float32
    assert arr.metadata.dimension_names == ("freq", "dec", "ra")
    assert len(arr.attrs["shard_crc32c"]) == 6 * 1  # one 675-row shard per frequency at 16'


def test_plain_xarray_opens_the_store(sky):
    root, maps, _shape, _wcs = sky
    ds = xr.open_zarr(group_path(root, "mmdl", 7, "car"))
    assert set(ds.data_vars) == set(products.COMPONENTS)
    np.testing.assert_array_equal(ds["tsz"].sel(freq=90).values, maps["tsz_090"])
    assert ds["dec"].attrs["units"] == "deg"


def test_healpix_geometry_records_and_checks():
    g = MapGeometry.healpix(64)
    a = g.attrs()
    assert a["nside"] == 64 and a["ordering"] == "RING" and a["dggs"]["refinement_level"] == 6
    assert a["fits"]["COORDSYS"] == "C" and a["grid_mapping"]["grid_mapping_name"] == "healpix"
    with pytest.raises(ValueError, match="nside must be a power of two; got 100"):
        MapGeometry.healpix(100)
    big = MapGeometry.healpix(8192)
    assert len(big.shard_slices()) == 48  # 48 shards per map at nside 8192


def test_fullsky_reference_layout_is_tens_of_files():
    from mmdl.geometry import fullsky_geometry

    g = MapGeometry.car(*fullsky_geometry(0.5))
    assert g.chunks() == (1080, 1080) and g.shards() == (1080, 43200)
    assert len(g.shard_slices()) == 20


def test_writer_rejects_bad_input(tmp_path):
    maps, shape, wcs = realization_maps(1)
    w = GroupWriter(tmp_path, "mmdl", 1, MapGeometry.car(shape, wcs))
    with pytest.raises(ValueError, match="not aligned"):
        w.write("kappa", maps["kappa"][5:], rows=slice(5, shape[0]))
    bad = maps["kappa"].copy()
    bad[3, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        w.write("kappa", bad)
    with pytest.raises(ValueError, match="index must be 0..5"):
        w.write("tsz", maps["tsz_030"])
    with pytest.raises(ValueError, match="never written"):
        w.commit()
    w.abort()
    assert not group_path(tmp_path, "mmdl", 1, "car").exists()


def test_corrupted_chunk_is_detected(tmp_path):
    _maps, _shape, _wcs = write_realization(tmp_path, 2)
    path = group_path(tmp_path, "mmdl", 2, "car")
    verify_group(path)
    shard = next(p for p in (path / "ksz").rglob("*") if p.is_file() and p.name != "zarr.json")
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 3] ^= 0xFF
    shard.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="ksz shard"):
        verify_group(path)


def test_recommit_is_idempotent_and_overwrite_needs_force(tmp_path):
    _maps, shape, wcs = write_realization(tmp_path, 3)
    before = records(tmp_path)
    commit(tmp_path, "mmdl", 3, "car")
    assert records(tmp_path) == before
    with pytest.raises(FileExistsError, match="already committed"):
        GroupWriter(tmp_path, "mmdl", 3, MapGeometry.car(shape, wcs))


WRITER = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {here!r})
    import numpy as np
    from mmdl import products
    from mmdl.catalog import commit
    from mmdl.store import GroupWriter, MapGeometry, component_axis
    from skies import realization_maps
    root, seed, delay = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    maps, shape, wcs = realization_maps(seed)
    w = GroupWriter(root, "mmdl", seed, MapGeometry.car(shape, wcs))
    for comp in products.COMPONENTS:
        axis, labels = component_axis(comp)
        for i, label in enumerate(labels or [None]):
            key = products.product(comp, label if axis == "freq" else None,
                                   label if axis == "stokes" else None).key
            w.write(comp, maps[key], index=i if axis else None)
            print("shard", flush=True)
            time.sleep(delay)
    w.commit()
    commit(root, "mmdl", seed, "car")
    print("done", flush=True)
""")


def _writer(root, seed, delay):
    script = WRITER.format(here=HERE)
    return subprocess.Popen([sys.executable, "-c", script, str(root), str(seed), str(delay)],
                            stdout=subprocess.PIPE, text=True)


def test_writer_killed_mid_write_leaves_catalogue_unchanged(tmp_path):
    proc = _writer(tmp_path, 5, 0.5)
    for _ in range(3):
        assert proc.stdout.readline().strip() == "shard"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert records(tmp_path) == []
    assert not group_path(tmp_path, "mmdl", 5, "car").exists()
    assert any((tmp_path / "store" / "_staging").iterdir())
    assert clean_staging(tmp_path)
    assert not any((tmp_path / "store" / "_staging").iterdir())
    proc = _writer(tmp_path, 5, 0.0)
    assert proc.wait(timeout=120) == 0
    assert [r["seed"] for r in records(tmp_path)] == [5]
    maps, _, _ = realization_maps(5)
    np.testing.assert_array_equal(open_product(5, "radio", 219, root=tmp_path).values, maps["radio_219"])


def test_concurrent_commits_lose_no_record(tmp_path):
    procs = [_writer(tmp_path, s, 0.0) for s in (11, 12, 13)]
    assert [p.wait(timeout=180) for p in procs] == [0, 0, 0]
    assert sorted(r["seed"] for r in records(tmp_path)) == [11, 12, 13]
    cat = open_catalog(tmp_path)
    assert sorted(cat.df.seed.unique()) == [11, 12, 13] and len(cat.df) == 3 * 30
    import intake

    ycat = intake.from_yaml_file(str(tmp_path / "catalog" / "mmdl.yaml"))
    assert ycat.entries["kappa_car"].metadata.get("seeds") == "11-13"
