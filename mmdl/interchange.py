"""Interchange with the reference-code release layout: FITS files ``{seed:05d}/<name>.fits``.

``export_seed`` writes a stored realization as FITS in the reference file names (CAR via
``pixell.enmap.write_map``, HEALPix via ``healpy.write_map``, float32, BUNIT set). ``ingest_tree``
registers such a tree (e.g. the public MillimeterDL release): by reference (lazy reads from the
FITS files through :mod:`mmdl.readers.fits`, nothing copied) or by copying into Zarr. The WCS of
every CAR file is taken from its header. Ingest never follows a symlink or a path out of the given
tree, and never replaces a committed product without ``force``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import healpy as hp
import numpy as np
from astropy.io import fits
from pixell import enmap

from mmdl import products
from mmdl.catalog import commit, commit_reference, records
from mmdl.readers.api import open_product
from mmdl.readers.fits import find_map_hdu, geometry_of, read_fits_map
from mmdl.store import GroupWriter, MapGeometry, component_axis, root_dir

SEED_DIR = re.compile(r"^\d{5}$")
FITS_UNITS = {"uK_CMB": "uK_CMB", "1": ""}


def _name_patterns() -> dict[str, tuple[str, int | None, str | None]]:
    """Regex of every reference file name -> (component, frequency, stokes)."""
    out = {}
    for p in products.PRODUCTS:
        name = p.spec.reference_file.format(seed=0, freq=p.frequency or 0, stokes=p.stokes)
        out[re.escape(name).replace("00000", r"(\d{5})")] = (p.component, p.frequency, p.stokes)
    return out


def parse_reference_name(name: str):
    """(component, frequency, stokes, seed) of a reference file name, or None."""
    for pattern, (comp, freq, stokes) in _name_patterns().items():
        m = re.fullmatch(pattern, name)
        if m:
            return comp, freq, stokes, int(m.group(1))
    return None


def export_seed(root, seed: int, out_dir, pixelization: str = "car", release: str | None = None,
                overwrite: bool = False) -> list[Path]:
    """Write the 29 maps of one stored seed as FITS under ``out_dir/{seed:05d}/``."""
    folder = Path(out_dir) / f"{int(seed):05d}"
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for p in products.PRODUCTS:
        da = open_product(seed, p.component, p.frequency, pixelization=pixelization, stokes=p.stokes,
                          root=root, release=release)
        path = folder / p.reference_filename(int(seed))
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True (--force) to replace it")
        data = np.asarray(da.values, dtype=np.float32)
        tmp = path.with_name(f".{path.name}.tmp")
        if pixelization == "car":
            geom = MapGeometry.from_attrs(da.attrs["geometry"])
            enmap.write_map(str(tmp), enmap.ndmap(data, geom.wcs), fmt="fits",
                            extra={"BUNIT": FITS_UNITS[p.units]})
        else:
            hp.write_map(str(tmp), data, nest=False, coord="C", column_units=FITS_UNITS[p.units] or None,
                         dtype=np.float32, overwrite=True, extra_header=[("BUNIT", FITS_UNITS[p.units])])
        os.replace(tmp, path)
        written.append(path)
    return written


def _inside(path: Path, top: Path) -> bool:
    try:
        path.resolve().relative_to(top)
        return True
    except ValueError:
        return False


def scan_tree(directory) -> dict[tuple[int, str], dict]:
    """Reference files under ``directory``: {(seed, pixelization): {product key: (path, header)}}.

    Symlinks and anything resolving outside the tree are refused with ``ValueError``.
    """
    top = Path(directory).resolve()
    if not top.is_dir():
        raise FileNotFoundError(f"not a directory: {directory}")
    found: dict[tuple[int, str], dict] = {}
    for sub in sorted(top.iterdir()):
        if sub.is_symlink():
            raise ValueError(f"refusing to follow symlink {sub} in the ingest tree")
        if not (sub.is_dir() and SEED_DIR.match(sub.name)):
            continue
        for f in sorted(sub.iterdir()):
            if f.is_symlink() or not _inside(f, top):
                raise ValueError(f"refusing to follow symlink or out-of-tree path {f}")
            parsed = parse_reference_name(f.name)
            if parsed is None:
                continue
            comp, freq, stokes, seed = parsed
            if seed != int(sub.name):
                raise ValueError(f"{f}: file seed {seed:05d} is not its folder's {sub.name}")
            with fits.open(f, memmap=True) as hdul:
                hdu, pix = find_map_hdu(hdul, f)
                header = dict(hdu.header)
            units = header.get("BUNIT", header.get("TUNIT1"))
            spec_units = products.component(comp).units
            if units not in (None, "") and units != FITS_UNITS[spec_units] and units != spec_units:
                raise ValueError(f"{f}: units {units!r} disagree with the product spec ({spec_units})")
            key = products.product(comp, freq, stokes).key
            found.setdefault((seed, pix), {})[key] = (f, header)
    return found


def ingest_tree(directory, root=None, release: str = "ingested", copy: bool = False,
                force: bool = False) -> list[dict]:
    """Register a reference-layout tree; returns one small record per (seed, pixelization).

    By reference (default), the catalogue records each product's FITS path; ``copy=True`` writes a
    Zarr group instead. Every file is checked (names, units, WCS) before anything is written.
    """
    root = root_dir(root)
    found = scan_tree(directory)
    if not found:
        raise ValueError(f"no reference-layout FITS files (e.g. 00000/kappa_00000.fits) under {directory}")
    committed = {(r["release"], r["seed"], r["pixelization"]) for r in records(root)}
    plans = []
    for (seed, pix), files in sorted(found.items()):
        if (release, seed, pix) in committed and not force:
            raise FileExistsError(f"seed {seed} ({pix}) of release {release!r} is already committed; "
                                  "use --force")
        geoms = {key: geometry_of(h, pix, path) for key, (path, h) in files.items()}
        first = next(iter(geoms.values()))
        for key, g in geoms.items():
            if g != first:
                raise ValueError(f"seed {seed}: {files[key][0]} has geometry {g.shape}, others {first.shape}")
        plans.append((seed, pix, files, first))
    out = []
    for seed, pix, files, geom in plans:
        comps = sorted({products.by_key(k).component for k in files}, key=list(products.COMPONENTS).index)
        complete = set(files)
        for comp in comps:
            axis, labels = component_axis(comp)
            need = {products.product(comp, lab if axis == "freq" else None,
                                     lab if axis == "stokes" else None).key for lab in (labels or [None])}
            if not need <= complete:
                raise ValueError(f"seed {seed}: {comp} lacks {sorted(need - complete)}")
        if copy:
            provenance = {"ingested_from": str(Path(directory).resolve())}
            writer = GroupWriter(root, release, seed, geom, attrs=provenance, components=comps,
                                 overwrite=force)
            try:
                for key, (path, _) in files.items():
                    p = products.by_key(key)
                    comp, freq, stokes = p.component, p.frequency, p.stokes
                    axis, labels = component_axis(comp)
                    index = labels.index(freq if axis == "freq" else stokes) if axis else None
                    data = read_fits_map(path, pix)
                    for sl in geom.shard_slices():
                        writer.write(comp, data[sl[0]], index=index, rows=sl[0])
                writer.commit()
            except BaseException:
                writer.abort()
                raise
            commit(root, release, seed, pix, components=comps, provenance=provenance)
        else:
            commit_reference(root, release, seed, pix, geom, {k: str(p) for k, (p, _) in files.items()})
        out.append({"release": release, "seed": seed, "pixelization": pix, "products": len(files),
                    "copied": copy})
    return out
