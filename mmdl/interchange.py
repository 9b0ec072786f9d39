"""Interchange with the reference-code release layout: FITS files ``{seed:05d}/<name>.fits``.

``export_seed`` writes a stored realization as FITS in the reference file names (CAR via
``pixell.enmap.write_map``, HEALPix via ``healpy.write_map``, float32), each header saying what the
map is (``product_cards``: seed, product, frequency, units, frame, polarization convention, model
and input checksums, mmdl version). ``ingest_tree`` registers such a tree (e.g. the public
MillimeterDL release; derived products such as ``y_{seed:05d}.fits`` are skipped, being
computed on read): by reference (lazy reads from the FITS files through
:mod:`mmdl.readers.fits`, nothing copied) or by copying into Zarr. The WCS of every CAR file is
taken from its header. Ingest never follows a symlink or a path out of the given tree, never
replaces a committed product without ``force``, refuses a file whose SEED or PRODUCT card disagrees
with its name, and warns, naming them, about components a seed's folder lacks.
"""

from __future__ import annotations

import json
import os
import re
import warnings
from pathlib import Path

import healpy as hp
import numpy as np
from astropy.io import fits
from pixell import enmap

from mmdl import __version__, products
from mmdl.catalog import commit, commit_reference, open_catalog, records
from mmdl.readers.api import open_product
from mmdl.readers.fits import find_map_hdu, geometry_of, read_fits_map
from mmdl.store import DEFAULT_RELEASE, GroupWriter, MapGeometry, component_axis, root_dir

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


def _model_name(model) -> str | None:
    if isinstance(model, str):
        model = json.loads(model) if model.startswith("{") else {"name": model}
    return (model or {}).get("name")


def _inputs(attrs) -> dict:
    inputs = attrs.get("inputs") or {}
    return json.loads(inputs) if isinstance(inputs, str) else inputs


def product_cards(attrs: dict, product, seed: int, release: str) -> list[tuple[str, object, str]]:
    """The FITS cards that say what an exported map is: (keyword, value, comment).

    SEED, RELEASE, PRODUCT (the product key), COMPNT, FREQ [GHz] or STOKES, BUNIT, COORDSYS ``C``
    and RADESYS ``ICRS``, POLCCONV ``COSMO`` (CMB), MODEL (its name), MODELSHA (sha256 of its
    model.json) and INPUTn / INSHAn (every input file of the ``inputs`` attribute and its sha256,
    where the product records them), MMDLVERS (the mmdl that wrote the product) and MMDLEXP (the one
    that exported it)."""
    cards = [("SEED", int(seed), "realization seed"), ("RELEASE", release, "mmdl release"),
             ("PRODUCT", product.key, "mmdl product key"), ("COMPNT", product.component, "sky component")]
    if product.frequency is not None:
        cards.append(("FREQ", int(product.frequency), "[GHz] observing frequency"))
    if product.stokes is not None:
        cards.append(("STOKES", product.stokes, "Stokes parameter of this map"))
    cards += [("BUNIT", FITS_UNITS[product.units], f"map units ({product.units})"),
              ("COORDSYS", "C", "celestial (equatorial) coordinates"),
              ("RADESYS", "ICRS", "reference frame of RA, Dec")]
    if product.spec.polarized:
        cards.append(("POLCCONV", "COSMO", "polarization convention (HEALPix / pixell)"))
    if product.spec.derived_from:
        cards.append(("DERIVED", product.spec.derived_from, "computed on read from this product"))
    name = _model_name(attrs.get("model"))
    if name:
        cards.append(("MODEL", name, "network model"))
    inputs = _inputs(attrs)
    if "model.json" in inputs:
        cards.append(("MODELSHA", inputs["model.json"]["sha256"], "sha256 of the model's model.json"))
    for i, (role, rec) in enumerate(sorted(inputs.items()), 1):
        cards.append((f"INPUT{i}", f"{role}: {rec['file']}", "input file"))
        cards.append((f"INSHA{i}", rec["sha256"], f"sha256 of INPUT{i}"))
    cards += [("MMDLVERS", str(attrs.get("mmdl_version", "unknown")), "mmdl version that made the product"),
              ("MMDLEXP", __version__, "mmdl version that exported this file")]
    return cards


def healpix_column(product) -> str:
    """The binary-table column name of a HEALPix export: the Stokes parameter for the CMB (T, Q, U),
    else the component in capitals."""
    return product.stokes if product.stokes is not None else product.component.upper()


def optional_products_of(root, seed: int, release: str | None = None) -> tuple:
    """The optional products (``products.OPTIONAL_PRODUCTS``) the catalogue holds for a seed."""
    df = open_catalog(root).df
    mine = df[(df.release == (release or DEFAULT_RELEASE)) & (df.seed == int(seed))] if len(df) else df
    held = set(mine.component) if len(mine) else set()
    return tuple(p for p in products.OPTIONAL_PRODUCTS if p.component in held)


def export_seed(root, seed: int, out_dir, pixelization: str = "car", release: str | None = None,
                overwrite: bool = False, progress=None) -> list[Path]:
    """Write the 29 maps of one stored seed, the optional products it holds (``phi_{seed:05d}.fits``
    ...) and its derived products (``y_{seed:05d}.fits``) as FITS under ``out_dir/{seed:05d}/``,
    each header saying what it is (``product_cards``); ``progress(path, total)`` is called after
    each file (its path, the number of files)."""
    folder = Path(out_dir) / f"{int(seed):05d}"
    written = []
    todo = products.PRODUCTS + optional_products_of(root, seed, release) + products.DERIVED_PRODUCTS
    for p in todo:
        da = open_product(seed, p.component, p.frequency, pixelization=pixelization, stokes=p.stokes,
                          root=root, release=release)
        path = folder / p.reference_filename(int(seed))
        folder.mkdir(parents=True, exist_ok=True)  # once the seed's first product opened
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True (--force) to replace it")
        data = np.asarray(da.values, dtype=np.float32)
        cards = product_cards(da.attrs, p, seed, da.attrs.get("release", release or DEFAULT_RELEASE))
        tmp = path.with_name(f".{path.name}.tmp")
        if pixelization == "car":
            geom = MapGeometry.from_attrs(da.attrs["geometry"])
            enmap.write_map(str(tmp), enmap.ndmap(data, geom.wcs), fmt="fits",
                            extra={key: (value, comment) for key, value, comment in cards})
        else:
            hp.write_map(str(tmp), data, nest=False, coord="C", column_names=[healpix_column(p)],
                         column_units=FITS_UNITS[p.units] or None, dtype=np.float32, overwrite=True,
                         extra_header=cards)
        os.replace(tmp, path)
        written.append(path)
        if progress is not None:
            progress(path, len(todo))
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
            for card, want in (("PRODUCT", key), ("SEED", seed)):
                if card in header and header[card] != want:
                    raise ValueError(f"{f}: header {card} = {header[card]!r} disagrees with the file name "
                                     f"({want!r})")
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
        missing = [c for c in products.COMPONENTS if c not in comps]
        if missing:
            names = [p.reference_filename(seed) for p in products.PRODUCTS if p.component in missing]
            warnings.warn(f"seed {seed} ({pix}) under {directory} lacks {', '.join(missing)} "
                          f"({len(names)} file(s): {', '.join(names)}); registering the other "
                          f"{len(files)} products", stacklevel=2)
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
                    "copied": copy, "missing": missing})
    return out
