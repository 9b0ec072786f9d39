"""The catalogue: an append-only manifest of committed product sets, the intake 2 catalogue
generated from it, and the lookup of product rows (``open_catalog``). Opening products is
:mod:`mmdl.readers`.

``catalog/manifest/`` holds one JSON record per committed (release, seed, pixelization) group,
written atomically under its own name, so concurrent committers of different seeds never touch the
same file and re-committing the same group is idempotent. ``catalog/mmdl.yaml`` is regenerated from
the manifest; it holds no pickles or imports and loads with plain ``intake.from_yaml_file``::

    cat = intake.from_yaml_file("catalog/mmdl.yaml")
    ds = cat(seed=42)["tsz_090_car"].read()      # lazy xarray.Dataset; select freq=90 from tsz

Facets: release, seed, component, frequency (GHz, or "none"), stokes (or "none"), pixelization.
"""

from __future__ import annotations

import fcntl
import json
import os
import time
from contextlib import contextmanager
from pathlib import Path

import pandas as pd
from intake.readers.datatypes import Zarr
from intake.readers.entry import Catalog
from intake.readers.readers import XArrayDatasetReader
from intake.readers.user_parameters import SimpleUserParameter

from mmdl import __version__, products
from mmdl.store import DEFAULT_RELEASE, component_axis, group_path, root_dir

NONE = "none"
FACETS = ("release", "seed", "component", "frequency", "stokes", "pixelization")


def catalog_dir(root=None) -> Path:
    return root_dir(root) / "catalog"


def record_path(root, release: str, seed: int, pixelization: str) -> Path:
    """The manifest record of one committed (release, seed, pixelization) group."""
    return catalog_dir(root) / "manifest" / f"{release}__{int(seed):05d}__{pixelization}.json"


@contextmanager
def _lock(root):
    path = catalog_dir(root) / ".lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def product_rows(release: str, seed: int, pixelization: str, components) -> list[dict]:
    """Catalogue rows of a group: one per product map, with its array name and index."""
    rows = []
    for comp in components:
        axis, labels = component_axis(comp)
        for i, label in enumerate(labels or [None]):
            rows.append({
                "release": release, "seed": int(seed), "component": comp,
                "frequency": label if axis == "freq" else NONE,
                "stokes": label if axis == "stokes" else NONE,
                "pixelization": pixelization,
                "array": comp, "index": i if axis else None,
                "units": products.component(comp).units,
            })
    return rows


def commit(root, release: str, seed: int, pixelization: str, components=None, provenance=None) -> Path:
    """Record a committed group in the manifest (after the store rename) and regenerate mmdl.yaml.

    Re-committing an identical group rewrites the same record (idempotent).
    """
    path = group_path(root, release, seed, pixelization)
    if not (path / "zarr.json").is_file():
        raise FileNotFoundError(f"no committed group at {path}; commit the store first")
    components = list(components or products.COMPONENTS)
    record = {
        "release": release, "seed": int(seed), "pixelization": pixelization,
        "store": str(path.relative_to(root_dir(root))),
        "components": components,
        "provenance": dict(provenance or {}),
        "mmdl_version": __version__,
    }
    rec_path = record_path(root, release, seed, pixelization)
    previous = json.loads(rec_path.read_text()) if rec_path.is_file() else None
    if previous is None or {k: v for k, v in previous.items() if k != "committed_at"} != record:
        record["committed_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        _atomic_write(rec_path, json.dumps(record, indent=1, sort_keys=True))
    with _lock(root):
        write_intake_catalog(root)
    return rec_path


def commit_reference(root, release: str, seed: int, pixelization: str, geometry, files: dict) -> Path:
    """Record products read in place from FITS files ({product key: path}); nothing is copied."""
    comps = []
    for p in products.PRODUCTS:
        if p.key in files and p.component not in comps:
            comps.append(p.component)
    record = {"release": release, "seed": int(seed), "pixelization": pixelization, "store": None,
              "files": dict(sorted(files.items())), "geometry": geometry.attrs(), "components": comps,
              "provenance": {"ingested_by_reference": True}, "mmdl_version": __version__,
              "committed_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    rec_path = record_path(root, release, seed, pixelization)
    _atomic_write(rec_path, json.dumps(record, indent=1, sort_keys=True))
    with _lock(root):
        write_intake_catalog(root)
    return rec_path


def records(root=None) -> list[dict]:
    """All manifest records (YAML-safe JSON; unreadable files are reported, not skipped)."""
    mdir = catalog_dir(root) / "manifest"
    out = []
    for p in sorted(mdir.glob("*.json")) if mdir.is_dir() else []:
        try:
            out.append(json.loads(p.read_text()))
        except json.JSONDecodeError as err:
            raise ValueError(f"manifest record {p} is not valid JSON: {err}") from None
    return out


def table(root=None) -> pd.DataFrame:
    """The catalogue as a table: one row per product map (see ``FACETS``), plus store path, array, index."""
    rows = []
    for rec in records(root):
        files = rec.get("files")
        for row in product_rows(rec["release"], rec["seed"], rec["pixelization"], rec["components"]):
            row["store"] = rec["store"]
            if files:
                key = products.product(row["component"],
                                       None if row["frequency"] == NONE else row["frequency"],
                                       None if row["stokes"] == NONE else row["stokes"]).key
                row["file"] = files[key]
                row["geometry"] = json.dumps(rec["geometry"])
            rows.append(row)
    cols = list(FACETS) + ["units", "store", "array", "index", "file", "geometry"]
    df = pd.DataFrame(rows, columns=cols)
    return df.astype({"seed": "int64"}) if len(df) else df


# ----------------------------------------------------------------------------- intake 2 YAML

def write_intake_catalog(root=None) -> Path:
    """Regenerate ``catalog/mmdl.yaml``: one entry ``<product key>_<pixelization>`` per product and
    release, reading the group of a ``seed`` parameter through intake's xarray reader (only that
    component's array; the entry metadata says which frequency/stokes to select)."""
    df = table(root)
    df = df[df["store"].notna()] if len(df) else df  # FITS-by-reference products are not in the YAML
    cat = Catalog(metadata={"description": "mmdl realizations", "mmdl_version": __version__})
    for (release, pix), sub in df.groupby(["release", "pixelization"]) if len(df) else []:
        seeds = sorted(sub["seed"].unique().tolist())
        seed_up = SimpleUserParameter(dtype=int, default=int(seeds[0]),
                                      description=f"realization seed; committed: {seed_ranges(seeds)}")
        arrays = sorted(sub["array"].unique())
        for (comp, freq, stokes), _ in sub.groupby(["component", "frequency", "stokes"], sort=False):
            key = products.product(comp, None if freq == NONE else int(freq),
                                   None if stokes == NONE else stokes).key
            name = f"{key}_{pix}" if release == DEFAULT_RELEASE else f"{release}_{key}_{pix}"
            url = "{CATALOG_DIR}/../store/" + release + "/{seed:05d}/" + f"{pix}.zarr"
            select = {"freq": int(freq)} if freq != NONE else ({"stokes": stokes} if stokes != NONE else {})
            reader = XArrayDatasetReader(
                Zarr(url=url), chunks={}, drop_variables=[a for a in arrays if a != comp],
                metadata={"component": comp, "frequency": freq, "stokes": stokes, "pixelization": pix,
                          "release": release, "variable": comp, "select": select,
                          "units": products.component(comp).units, "seeds": seed_ranges(seeds)},
            )
            cat.add_entry(reader, name=name)
            cat.entries[name].user_parameters["seed"] = seed_up
        for data in cat.data.values():
            data.user_parameters.setdefault("seed", seed_up)
    path = catalog_dir(root) / "mmdl.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".mmdl.yaml.{os.getpid()}.tmp")
    cat.to_yaml_file(str(tmp))
    os.replace(tmp, path)
    return path


def seed_ranges(seeds) -> str:
    """Seeds as ranges: [0, 1, 2, 5] -> '0-2,5'."""
    out, seeds = [], sorted(int(s) for s in seeds)
    start = prev = None
    for s in seeds + [None]:
        if s is not None and prev is not None and s == prev + 1:
            prev = s
            continue
        if start is not None:
            out.append(f"{start}" if start == prev else f"{start}-{prev}")
        start = prev = s
    return ",".join(out)


# ----------------------------------------------------------------------------- lookups

class CatalogView:
    """The catalogue of one root: ``.df`` (pandas) and ``.search(**facets)``."""

    def __init__(self, root=None):
        self.root = root_dir(root)
        self.df = table(self.root)

    def search(self, **facets) -> pd.DataFrame:
        """Rows matching every facet; a value may be a scalar or a list. Unknown facets or values
        raise ``ValueError`` listing the valid ones."""
        df = self.df
        for name, value in facets.items():
            if name not in FACETS:
                raise ValueError(f"unknown facet {name!r}; valid facets: {', '.join(FACETS)}")
            wanted = value if isinstance(value, list | tuple | set) else [value]
            wanted = [_normalise_facet(name, v) for v in wanted]
            valid = sorted(set(self.df[name].tolist()), key=str)
            bad = [v for v in wanted if v not in valid]
            if bad:
                raise ValueError(f"no {name} {bad[0]!r} in the catalogue; valid values: {valid}")
            df = df[df[name].isin(wanted)]
        return df.reset_index(drop=True)

    def __len__(self) -> int:
        return len(self.df)


def _normalise_facet(name: str, value):
    if value is None and name in ("frequency", "stokes"):
        return NONE
    if name in ("seed",) or (name == "frequency" and value != NONE):
        try:
            return int(value)
        except (TypeError, ValueError):
            raise ValueError(f"facet {name} must be an integer; got {value!r}") from None
    return value


def open_catalog(root=None) -> CatalogView:
    """The catalogue under ``root`` (default: current directory, or $MMDL_ROOT)."""
    return CatalogView(root)
