"""Store integrity (issue 17 item 1): CRC-32C on every chunk and shard index that any zarr v3 client
checks, missing chunks and shards raising, ``mmdl verify`` and ``mmdl clean``, old unchecked stores."""

import json
import os
import shutil
import socket
import subprocess
import sys
import warnings

import numpy as np
import pytest
import zarr
from skies import write_realization
from zarr.codecs import BloscCodec, Crc32cCodec, ShardingCodec

import mmdl
from mmdl import products
from mmdl.cli import main
from mmdl.readers.zarr_group import UncheckedStoreWarning
from mmdl.store import (
    STAGING,
    WRITER_SUFFIX,
    MapGeometry,
    MissingChunkError,
    clean,
    group_path,
    has_checksums,
    shard_checksum,
)


@pytest.fixture
def stored(tmp_path):
    maps, _shape, _wcs = write_realization(tmp_path, 3)
    return tmp_path, maps, group_path(tmp_path, "mmdl", 3, "car")


def _shard(path, component, *index):
    return path / component / "c" / "/".join(map(str, index))


def test_every_chunk_and_shard_index_carries_crc32c(stored):
    _root, _maps, path = stored
    arr = zarr.open_group(str(path), mode="r")["tsz"]
    shard = arr.metadata.codecs[0]
    assert isinstance(shard, ShardingCodec) and has_checksums(arr)
    assert isinstance(shard.codecs[-1], Crc32cCodec)  # last: it covers the compressed bytes
    assert any(isinstance(c, Crc32cCodec) for c in shard.index_codecs)
    meta = json.loads((path / "tsz" / "zarr.json").read_text())["codecs"][0]["configuration"]
    assert [c["name"] for c in meta["codecs"]][-1] == "crc32c"  # what any zarr v3 client sees
    assert [c["name"] for c in meta["index_codecs"]] == ["bytes", "crc32c"]
    # every inner chunk is in the shard: no index entry is the empty marker (2^64 - 1)
    n_inner = int(np.prod([s // c for s, c in zip(arr.shards, arr.chunks)]))
    raw = _shard(path, "tsz", 0, 0, 0).read_bytes()
    index = np.frombuffer(raw[-(16 * n_inner + 4):-4], dtype="<u8")
    assert len(index) == 2 * n_inner and (index != 2**64 - 1).all()


@pytest.mark.parametrize("nbytes", [1, 64])
def test_flipped_bytes_fail_in_plain_zarr_and_in_open_product(stored, nbytes):
    root, maps, path = stored
    shard = _shard(path, "ksz", 0, 0)
    raw = bytearray(shard.read_bytes())
    at = len(raw) // 3
    for i in range(at, at + nbytes):
        raw[i] ^= 0x01 if nbytes == 1 else 0xFF
    shard.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="checksum do not match"):
        zarr.open_group(str(path), mode="r")["ksz"][:]  # a plain zarr v3 client, no mmdl
    with pytest.raises(ValueError, match="checksum"):
        _ = mmdl.open_product(3, "ksz", root=root).values
    np.testing.assert_array_equal(mmdl.open_product(3, "kappa", root=root).values, maps["kappa"])


def test_a_damaged_shard_index_fails(stored):
    root, _maps, path = stored
    shard = _shard(path, "kappa", 0, 0)
    raw = bytearray(shard.read_bytes())
    raw[-10] ^= 0xFF  # inside the index at the end of the shard
    shard.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="checksum"):
        _ = mmdl.open_product(3, "kappa", root=root).values


def test_a_deleted_shard_raises_instead_of_reading_nan(stored):
    root, _maps, path = stored
    _shard(path, "tsz", 2, 0, 0).unlink()  # the 148 GHz map's only shard at 16'
    with pytest.raises(MissingChunkError, match="tsz/c/2/0/0 is missing"):
        _ = mmdl.open_product(3, "tsz", 148, root=root).values
    assert np.isfinite(mmdl.open_product(3, "tsz", 90, root=root).values).all()


def test_verify_lists_the_bad_products_and_exits_one(stored, capsys):
    root, _maps, path = stored
    write_realization(root, 4)
    assert main(["verify", "--root", str(root)]) == 0
    assert "2 groups checked, 0 problems" in capsys.readouterr().out
    _shard(path, "radio", 1, 0, 0).unlink()
    raw = bytearray(_shard(path, "cib", 4, 0, 0).read_bytes())
    raw[100] ^= 0x10
    _shard(path, "cib", 4, 0, 0).write_bytes(bytes(raw))
    assert main(["verify", "--root", str(root)]) == 1
    out = capsys.readouterr().out
    assert "BAD mmdl seed 3 car" in out and "radio shard 1:0 is missing" in out
    assert "cib shard 4:0 does not match its checksum (corrupted: the chunk at byte" in out
    assert "seed 4" not in out.replace("4:0", "")
    assert main(["verify", "--root", str(root), "--seeds", "4"]) == 0


def _staged(root, name, host, pid):
    staging = root / "store" / STAGING
    (staging / name).mkdir(parents=True)
    (staging / f"{name}{WRITER_SUFFIX}").write_text(json.dumps({"host": host, "pid": pid}))
    return staging / name


def test_clean_removes_what_killed_writers_left(tmp_path, capsys):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    gone = _staged(tmp_path, "mmdl-00001-car-aaaa.zarr", socket.gethostname(), dead.pid)
    live = _staged(tmp_path, "mmdl-00002-car-bbbb.zarr", socket.gethostname(), os.getpid())
    remote = _staged(tmp_path, "mmdl-00003-car-cccc.zarr", "another-node", 12345)
    legacy = tmp_path / "store" / STAGING / "mmdl-00004-car-dddd.zarr"  # staged before writer records
    legacy.mkdir()
    trash = tmp_path / "store" / STAGING / "trash-eeee"
    trash.mkdir()
    removed, kept = clean(tmp_path)
    assert not gone.exists() and not legacy.exists() and not trash.exists()
    assert not gone.with_name(gone.name + WRITER_SUFFIX).exists()
    assert live.exists() and remote.exists() and len(kept) == 2
    assert main(["clean", "--root", str(tmp_path), "--all"]) == 0
    assert "4 removed, 0 kept" in capsys.readouterr().out  # two groups and their writer records
    assert not any((tmp_path / "store" / STAGING).iterdir())
    assert removed  # what the first pass removed was reported


def test_a_committed_writer_leaves_no_record(stored):
    root, _maps, _path = stored
    assert not any((root / "store" / STAGING).iterdir())


def _rewrite_as_before(path, compressors):
    """The group as mmdl's writer before ``shard_crc32c`` wrote it: through zarr with
    ``compressors``, and ``shard_crc32``, the CRC-32 of each shard's decoded data; same data."""
    old = path.with_name("old.zarr")
    src = zarr.open_group(str(path), mode="r")
    geom = MapGeometry.from_attrs(src.attrs["geometry"])
    dst = zarr.open_group(str(old), mode="w", zarr_format=3)
    dst.attrs.update(dict(src.attrs))
    for name, arr in src.arrays():
        kw = {}
        if isinstance(arr.metadata.codecs[0], ShardingCodec):
            kw = {"shards": arr.shards, "config": {"write_empty_chunks": True}}
        new = dst.create_array(name, shape=arr.shape, chunks=arr.chunks, dtype=arr.dtype,
                               fill_value=arr.fill_value, dimension_names=arr.metadata.dimension_names,
                               compressors=compressors if kw else None, **kw)
        new[...] = arr[...]
        attrs = {k: v for k, v in arr.attrs.items() if k != "shard_crc32c"}
        if kw:
            lead = [(i,) for i in range(arr.shape[0])] if arr.ndim == 3 else [()]
            attrs["shard_crc32"] = {f"{i[0] if i else '-'}:{sl[0].start}": shard_checksum(arr[i + sl])
                                    for i in lead for sl in geom.shard_slices()}
        new.attrs.update(attrs)
    zarr.consolidate_metadata(str(old))
    shutil.rmtree(path)
    old.rename(path)


def test_stores_written_before_the_checksums_read_with_a_warning(stored):
    root, maps, path = stored
    _rewrite_as_before(path, BloscCodec(cname="lz4", clevel=1, shuffle="shuffle"))
    assert not has_checksums(zarr.open_group(str(path), mode="r")["kappa"])
    with pytest.warns(UncheckedStoreWarning, match="without per-chunk checksums"):
        da = mmdl.open_product(3, "kappa", root=root)
    np.testing.assert_array_equal(da.values, maps["kappa"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UncheckedStoreWarning)
        assert main(["verify", "--root", str(root)]) == 0  # the commit-time CRC-32 still checks them
        _shard(path, "kappa", 0, 0).unlink()
        with pytest.raises(MissingChunkError):
            _ = mmdl.open_product(3, "kappa", root=root).values


def test_stores_of_the_previous_writer_open_and_verify(stored, capsys):
    """blosc-lz4 with shuffle and CRC-32C on every map, CRC-32 of the decoded shards recorded."""
    root, maps, path = stored
    _rewrite_as_before(path, (BloscCodec(cname="lz4", clevel=1, shuffle="shuffle"), Crc32cCodec()))
    assert has_checksums(zarr.open_group(str(path), mode="r")["cib"])
    for p in ("kappa", "cib_090", "cmb_U"):
        prod = products.by_key(p)
        np.testing.assert_array_equal(
            mmdl.open_product(3, prod.component, prod.frequency, stokes=prod.stokes, root=root).values,
            maps[p])
    assert main(["verify", "--root", str(root)]) == 0
    raw = bytearray(_shard(path, "cib", 1, 0, 0).read_bytes())
    raw[100] ^= 0x10
    _shard(path, "cib", 1, 0, 0).write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="checksum"):
        _ = mmdl.open_product(3, "cib", 90, root=root).values
    assert main(["verify", "--root", str(root)]) == 1
    assert "cib shard 1:0 cannot be read (corrupted)" in capsys.readouterr().out
