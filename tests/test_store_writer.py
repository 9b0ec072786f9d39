"""The store's own shard writer (issue 18 item 3): byte-identical to zarr's sharding codec for every
codec and layout, codecs chosen by kind of map and read by plain zarr-python, the commit checking
each shard file against the CRC-32C of the bytes encoded for it."""

import json
import subprocess
import sys

import numpy as np
import pytest
import zarr
from skies import smooth_map, source_map

from mmdl import geometry, products
from mmdl.store import (
    CODECS,
    GroupWriter,
    MapGeometry,
    component_axis,
    default_codec,
    group_path,
    verify_group,
)

ZARR_CRC32C = {"codecs.crc32c": "zarr.codecs.crc32c_.Crc32cCodec"}  # zarr's own implementation


def _maps(geom, seed):
    shape = geom.shape
    if geom.pixelization == "car":
        smooth = smooth_map(shape, geom.wcs, seed, lmax=100).astype(np.float32)
    else:
        smooth = np.random.default_rng(seed).standard_normal(shape).astype(np.float32)
    return smooth, source_map(shape, seed).astype(np.float32)


def _zarr_twin(array_dir, twin_dir, values):
    """``values`` written by zarr itself into an array with the metadata of ``array_dir``."""
    twin_dir.mkdir(parents=True)
    meta = json.loads((array_dir / "zarr.json").read_text())
    meta["attributes"] = {}
    (twin_dir / "zarr.json").write_text(json.dumps(meta))
    with zarr.config.set(ZARR_CRC32C):
        zarr.open_array(str(twin_dir), mode="r+")[...] = values


def _files(array_dir):
    return {p.relative_to(array_dir).as_posix(): p.read_bytes()
            for p in (array_dir / "c").rglob("*") if p.is_file()}


# 9' CAR: 1200 x 2400, so the second shard row and the third chunk of every row are partial
GEOMETRIES = {"car-9": lambda: MapGeometry.car(*geometry.fullsky_geometry(9.0)),
              "healpix-512": lambda: MapGeometry.healpix(512), "healpix-32": lambda: MapGeometry.healpix(32)}


@pytest.mark.parametrize("layout", list(GEOMETRIES))
@pytest.mark.parametrize("codec", list(CODECS))
def test_shards_are_byte_identical_to_zarrs(tmp_path, layout, codec):
    geom = GEOMETRIES[layout]()
    smooth, sparse = _maps(geom, 5)
    w = GroupWriter(tmp_path / "root", "mmdl", 1, geom, components=["kappa", "tsz"],
                    codecs={"kappa": codec, "tsz": codec})
    w.write("kappa", smooth)
    for i in range(len(products.FREQUENCIES_GHZ)):
        for sl in geom.shard_slices():  # shard by shard, as the pipeline writes
            w.write("tsz", (sparse * (i + 1))[sl[0]], index=i, rows=sl[0])
    path = w.commit()
    tsz = np.stack([sparse * (i + 1) for i in range(len(products.FREQUENCIES_GHZ))])
    for name, values in (("kappa", smooth), ("tsz", tsz)):
        _zarr_twin(path / name, tmp_path / f"twin-{name}", values)
        ours, theirs = _files(path / name), _files(tmp_path / f"twin-{name}")
        assert ours and sorted(ours) == sorted(theirs) and all(ours[k] == theirs[k] for k in ours)
        np.testing.assert_array_equal(zarr.open_group(str(path), mode="r")[name][...], values)


def test_codecs_follow_the_kind_of_map_and_plain_zarr_reads_them(tmp_path):
    assert {default_codec(c) for c in (*products.SOURCE_MAPS, "cib_148", "radio_148")} == {"lz4"}
    assert {default_codec(c) for c in (*products.SMOOTH_FIELDS, "tsz_148", "cmb", "total")} == {"none"}
    geom = MapGeometry.car(*geometry.fullsky_geometry(16.0))
    smooth, sparse = _maps(geom, 7)
    w = GroupWriter(tmp_path, "mmdl", 2, geom, components=["kappa", "radio"])
    w.write("kappa", smooth)
    for i in range(len(products.FREQUENCIES_GHZ)):
        w.write("radio", sparse, index=i)
    path = w.commit()
    names = {}
    for comp in ("kappa", "radio"):
        shard = json.loads((path / comp / "zarr.json").read_text())["codecs"][0]["configuration"]
        names[comp] = [(c["name"], c.get("configuration", {}).get("shuffle")) for c in shard["codecs"]]
    assert names["kappa"] == [("bytes", None), ("crc32c", None)]
    assert names["radio"] == [("bytes", None), ("blosc", "noshuffle"), ("crc32c", None)]
    raw = sum(p.stat().st_size for p in (path / "radio" / "c").rglob("*") if p.is_file())
    assert raw < 0.2 * sparse.nbytes * len(products.FREQUENCIES_GHZ)  # a sparse map shrinks
    # a zarr-python process that has never imported mmdl (zarr's own crc32c) reads both
    code = ("import sys, numpy as np, zarr; g = zarr.open_group(sys.argv[1], mode='r'); "
            "np.save(sys.argv[2], g['kappa'][...]); np.save(sys.argv[3], g['radio'][3])")
    subprocess.run([sys.executable, "-c", code, str(path), str(tmp_path / "k.npy"), str(tmp_path / "r.npy")],
                   check=True)
    np.testing.assert_array_equal(np.load(tmp_path / "k.npy"), smooth)
    np.testing.assert_array_equal(np.load(tmp_path / "r.npy"), sparse)


def test_commit_and_verify_catch_shard_files_changed_after_writing(tmp_path):
    geom = MapGeometry.car(*geometry.fullsky_geometry(9.0))
    smooth, _ = _maps(geom, 3)
    w = GroupWriter(tmp_path, "mmdl", 3, geom, components=["ksz", "kappa"])
    w.write("ksz", smooth)
    w.write("kappa", smooth)
    w.flush()  # every file written, read back and checked against the bytes encoded
    shard = w.path / "ksz" / "c" / "1" / "0"  # the second (partial) shard row
    shard.write_bytes(shard.read_bytes()[:-1])
    (w.path / "kappa" / "c" / "0" / "0").unlink()
    with pytest.raises(ValueError, match=r"ksz shard -:1080 does not match its checksum \(corrupted") as err:
        w.commit()
    assert "kappa shard -:0 is missing" in str(err.value)
    w.abort()
    assert not group_path(tmp_path, "mmdl", 3, "car").exists()
    w = GroupWriter(tmp_path, "mmdl", 3, geom, components=["ksz"])
    w.write("ksz", smooth)
    path = w.commit()
    verify_group(path)
    raw = bytearray((path / "ksz" / "c" / "1" / "0").read_bytes())
    raw[-100] ^= 0x01  # inside the last chunk's data
    (path / "ksz" / "c" / "1" / "0").write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"ksz shard -:1080 does not match its checksum \(corrupted: the"):
        verify_group(path)


def test_writer_rejects_unknown_codecs_and_components(tmp_path):
    geom = MapGeometry.healpix(32)
    with pytest.raises(ValueError, match="unknown codec 'gzip'; valid: none, lz4"):
        GroupWriter(tmp_path, "mmdl", 4, geom, components=["kappa"], codecs={"kappa": "gzip"})
    with pytest.raises(ValueError, match="codecs given for components not in this group: cib"):
        GroupWriter(tmp_path, "mmdl", 4, geom, components=["kappa"], codecs={"cib": "lz4"})


def test_every_component_axis_is_written_whole(tmp_path):
    geom = MapGeometry.healpix(32)
    w = GroupWriter(tmp_path, "mmdl", 5, geom, components=["cmb"])
    smooth, _ = _maps(geom, 1)
    for i in range(len(component_axis("cmb")[1])):
        w.write("cmb", smooth + i, index=i)
    path = w.commit()
    got = zarr.open_group(str(path), mode="r")["cmb"][...]
    np.testing.assert_array_equal(got, np.stack([smooth + i for i in range(3)]))


def test_replacing_a_group_swaps_it_whole_and_leaves_no_copy(tmp_path):
    """A commit over a committed group swaps the two in one step (renameat2 RENAME_EXCHANGE on
    Linux): the new values are there, the old group is gone, nothing is left in staging."""
    geom = MapGeometry.car(*geometry.fullsky_geometry(16.0))
    smooth, _ = _maps(geom, 3)
    for scale in (1.0, 2.0):
        w = GroupWriter(tmp_path, "mmdl", 4, geom, components=["kappa"], overwrite=scale > 1)
        w.write("kappa", smooth * scale)
        path = w.commit()
    np.testing.assert_array_equal(zarr.open_group(str(path), mode="r")["kappa"][...], smooth * 2)
    verify_group(path)  # raises on any problem; the default lists every stored array
    staging = tmp_path / "store" / "_staging"
    assert not [p for p in staging.iterdir() if p.is_dir()]
