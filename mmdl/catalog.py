"""The catalogue: an append-only manifest of committed product sets, the intake 2 catalogue
generated from it, and the lookup of product rows (``open_catalog``). Opening products is
:mod:`mmdl.readers`.

``catalog/manifest/`` holds one JSON record per committed (release, seed, pixelization) group,
written atomically under its own name, so concurrent committers of different seeds never touch the
same file and re-committing the same group is idempotent. ``catalog/mmdl.yaml`` is regenerated from
the manifest for plain intake 2::

    cat = intake.from_yaml_file("catalog/mmdl.yaml")
    tsz90 = cat(seed=42)["tsz_090_car"].read()   # lazy xarray.DataArray: tsz at 90 GHz, seed 42

mmdl itself reads only the JSON manifest. intake imports and calls what a YAML names, so a YAML
you did not write is opened with ``open_intake_catalog`` (``check_intake_yaml`` first).

Facets: release, seed, component, frequency (GHz, or "none"), stokes (or "none"), pixelization,
model. ``model`` is the model variant that made a realization: the model's name as
``generate`` records it in the manifest (``provenance.model``); a record without one (a persisted
conversion) takes the model of its seed's other records, else ``"unknown"`` (ingested or test
skies, stores written before the facet). Realizations of several models live side by side as
releases of one store (``store/<release>/<seed>``), and a lookup picks one by ``model``.
Derived products (``y``) are listed wherever their source is, with ``derived_from`` set; they are
computed on read (``mmdl.open_product``) and are not in the intake YAML. A group that stores only
the base fields (``mmdl generate`` without ``--materialize``) still lists all 29 maps; the record's
``arrays`` (read from the group at commit) say which are stored, and the rows of the others have no
``array`` and ``on_read`` True: ``open_product`` computes them, the intake YAML (plain zarr) has
only the stored ones (``mmdl materialize`` writes the rest).
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import time
from contextlib import contextmanager
from pathlib import Path

import intake
import pandas as pd
import yaml
from intake.readers.datatypes import Zarr
from intake.readers.entry import Catalog
from intake.readers.readers import XArrayDatasetReader
from intake.readers.user_parameters import SimpleUserParameter

from mmdl import __version__, products
from mmdl.store import DEFAULT_RELEASE, component_axis, group_path, root_dir

NONE = "none"
UNKNOWN_MODEL = "unknown"
FACETS = ("release", "seed", "component", "frequency", "stokes", "pixelization", "model")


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


def map_array(comp: str, frequency, arrays) -> str | None:
    """The array of a group holding ``arrays`` that stores map ``comp`` at ``frequency`` (None:
    computed on read): at 148 GHz its base array where the group has one (materialised or not, so
    one release's groups agree), else the component's own array. ``arrays`` None: a record from
    before base-only groups, every map stored."""
    if arrays is None:
        return comp
    if frequency == products.REFERENCE_FREQUENCY_GHZ and products.BASE_OF.get(comp) in arrays:
        return products.BASE_OF[comp]
    return comp if comp in arrays else None


def product_rows(release: str, seed: int, pixelization: str, components, arrays=None) -> list[dict]:
    """Catalogue rows of a group: one per product map of ``components``, with the array holding it
    (None and ``on_read`` True where it is computed on read from a base-only group's ``arrays``) and
    its index along the component's axis."""
    rows = []
    for comp in components:
        axis, labels = component_axis(comp)
        for i, label in enumerate(labels or [None]):
            array = map_array(comp, label if axis == "freq" else None, arrays)
            rows.append({
                "release": release, "seed": int(seed), "component": comp,
                "frequency": label if axis == "freq" else NONE,
                "stokes": label if axis == "stokes" else NONE,
                "pixelization": pixelization,
                "array": array, "index": i if axis else None,
                "units": products.component(comp).units, "on_read": array is None,
            })
    return rows


def arrays_in_group(path) -> list[str]:
    """The product and base arrays a committed group at ``path`` holds (read from the group)."""
    names = (*products.COMPONENTS, *products.OPTIONAL, *products.BASE)
    return [name for name in names if (Path(path) / name / "zarr.json").is_file()]


def stored_arrays(rec: dict) -> list[str]:
    """The arrays a manifest record's group holds (``verify`` checks these): its ``arrays``, or, for
    a record from before base-only groups, its components."""
    return list(rec.get("arrays") or rec["components"])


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
        "components": components, "arrays": arrays_in_group(path),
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


def derived_rows(rec: dict) -> list[dict]:
    """Rows of the derived products (computed on read, no array) whose source a record holds; their
    ``derived_from`` is the source's product key."""
    rows = []
    for p in products.DERIVED_PRODUCTS:
        if products.by_key(p.spec.derived_from).component in rec["components"]:
            rows.append({"release": rec["release"], "seed": int(rec["seed"]), "component": p.component,
                         "frequency": NONE, "stokes": NONE, "pixelization": rec["pixelization"],
                         "array": None, "index": None, "units": p.units, "store": rec["store"],
                         "derived_from": p.spec.derived_from, "on_read": True})
    return rows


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


def record_models(recs: list[dict]) -> list[str]:
    """The model (variant) of each record: its ``provenance.model``, else that of another record of
    the same (release, seed), else ``UNKNOWN_MODEL``."""
    own = [(rec.get("provenance") or {}).get("model") for rec in recs]
    of_seed = {}
    for rec, model in zip(recs, own):
        if model:
            of_seed.setdefault((rec["release"], int(rec["seed"])), str(model))
    return [str(m) if m else of_seed.get((rec["release"], int(rec["seed"])), UNKNOWN_MODEL)
            for rec, m in zip(recs, own)]


def table(root=None) -> pd.DataFrame:
    """The catalogue as a table: one row per product map (see ``FACETS``), plus store path, array, index."""
    rows = []
    recs = records(root)
    for rec, model in zip(recs, record_models(recs)):
        files = rec.get("files")
        for row in product_rows(rec["release"], rec["seed"], rec["pixelization"], rec["components"],
                                rec.get("arrays")):
            row["model"] = model
            row["store"] = rec["store"]
            if files:
                key = products.product(row["component"],
                                       None if row["frequency"] == NONE else row["frequency"],
                                       None if row["stokes"] == NONE else row["stokes"]).key
                row["file"] = files[key]
                row["geometry"] = json.dumps(rec["geometry"])
            rows.append(row)
        rows += [dict(row, model=model) for row in derived_rows(rec)]
    cols = list(FACETS) + ["units", "store", "array", "index", "file", "geometry", "derived_from", "on_read"]
    df = pd.DataFrame(rows, columns=cols)
    return df.astype({"seed": "int64"}) if len(df) else df


# ----------------------------------------------------------------------------- intake 2 YAML

# What mmdl.yaml names, all intake's own: the classes intake imports and calls, and the methods its
# pipeline steps call on the opened xarray objects (``check_intake_yaml`` refuses anything else).
INTAKE_READERS = ("intake.readers.readers:XArrayDatasetReader", "intake.readers.convert:Pipeline")
INTAKE_DATATYPES = ("intake.readers.datatypes:Zarr",)
INTAKE_STEP = "{func(intake.readers.transform:Method)}"
INTAKE_METHODS = ("isel", "assign_coords", "to_dataarray", "squeeze", "assign_attrs")
STORE_URL = re.compile(r"\{CATALOG_DIR\}/\.\./store/[A-Za-z0-9_.-]+/\{seed:05d\}/(car|healpix)\.zarr")
TEMPLATE_CALL = re.compile(r"\{\s*(func|import|pickle64|env|data)\s*\(")


def _product_reader(url: str, comp: str, freq, stokes, arrays, metadata: dict, array: str | None = None):
    """An intake pipeline reading one product map as a lazy ``xarray.DataArray``: open the group with
    only the map's ``array`` (default ``comp``'s own; a base array holds one map) (and ``freq`` only
    where it has that axis), select the frequency or Stokes index, the array with the group's
    attributes plus units, long name and component."""
    spec = products.component(comp)
    array = array or comp
    axis, labels = component_axis(array)
    drop = [a for a in arrays if a != array] + ([] if axis == "freq" else ["freq"])
    reader = XArrayDatasetReader(Zarr(url=url), chunks={}, drop_variables=drop, metadata=metadata)
    if axis == "freq":
        reader = reader.isel(freq=labels.index(int(freq)))
    elif axis == "stokes":
        reader = reader.isel(stokes=labels.index(stokes)).assign_coords(stokes=stokes)
    reader = reader.to_dataarray(dim="variable", name=comp).squeeze(dim="variable", drop=True)
    reader = reader.assign_attrs(units=spec.units, long_name=spec.description, component=comp)
    kinds = reader.output_instances  # the last three steps make and keep a DataArray
    kinds[-3:] = ["xarray:DataArray"] * 3
    reader.output_instance = kinds[-1]
    return reader


def write_intake_catalog(root=None) -> Path:
    """Regenerate ``catalog/mmdl.yaml``: one entry ``<product key>_<pixelization>`` per product and
    release (other releases prefixed ``<release>_``) whose ``read()`` is that product map of the
    catalogue's ``seed`` parameter, a lazy ``xarray.DataArray`` (intake's xarray reader, then
    intake ``Method`` steps). The ``seed`` default is the smallest seed stored in every group."""
    df = table(root)
    # FITS-by-reference products and maps computed on read (no stored array) are not in the YAML
    df = df[df["store"].notna() & df["array"].notna()] if len(df) else df
    cat = Catalog(metadata={"description": "mmdl realizations", "mmdl_version": __version__})
    groups = {key: sorted(sub["seed"].unique().tolist())
              for key, sub in (df.groupby(["release", "pixelization"]) if len(df) else [])}
    for release, pix in groups:
        sub = df[(df.release == release) & (df.pixelization == pix)]
        arrays = [*products.COMPONENTS, *products.OPTIONAL, *products.BASE]  # all but one dropped
        url = "{CATALOG_DIR}/../store/" + release + "/{seed:05d}/" + f"{pix}.zarr"
        for (comp, freq, stokes, array), rows in sub.groupby(["component", "frequency", "stokes", "array"],
                                                             sort=False):
            key = products.product(comp, None if freq == NONE else int(freq),
                                   None if stokes == NONE else stokes).key
            name = f"{key}_{pix}" if release == DEFAULT_RELEASE else f"{release}_{key}_{pix}"
            meta = {"component": comp, "frequency": freq, "stokes": stokes, "pixelization": pix,
                    "release": release, "models": sorted(set(sub["model"])),
                    "units": products.component(comp).units,
                    "seeds": seed_ranges(sorted(rows["seed"].unique().tolist()))}  # the seeds storing it
            cat.add_entry(_product_reader(url, comp, freq, stokes, arrays, meta, array), name=name)
    if groups:
        common = set.intersection(*(set(s) for s in groups.values()))
        default = min(common) if common else min(min(s) for s in groups.values())
        committed = "; ".join(f"{r} {p} {seed_ranges(s)}" for (r, p), s in groups.items())
        cat.user_parameters["seed"] = SimpleUserParameter(
            dtype=int, default=int(default), description=f"realization seed; committed: {committed}")
    path = catalog_dir(root) / "mmdl.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".mmdl.yaml.{os.getpid()}.tmp")
    cat.to_yaml_file(str(tmp))
    os.replace(tmp, path)
    return path


def check_intake_yaml(path) -> dict:
    """Check that an intake YAML names only what ``write_intake_catalog`` writes, before intake runs
    it: the two readers, the Zarr datatype with a store URL, ``Method`` steps calling
    ``INTAKE_METHODS``, no other template call (``func``, ``import``, ``pickle64``, ``env``).
    Parses with ``yaml.safe_load`` (nothing imported); returns the parsed dict; ``ValueError``
    naming the first thing refused."""
    doc = yaml.safe_load(Path(path).read_text())
    if not isinstance(doc, dict) or doc.get("version") != 2:
        raise ValueError(f"{path}: not an intake 2 catalogue")
    data, entries = doc.get("data") or {}, doc.get("entries") or {}

    def refuse(where, what):
        raise ValueError(f"{path}: {where}: {what} is not what mmdl writes; refusing to open it")

    def plain(where, value):  # no template call anywhere below here
        if isinstance(value, dict):
            if "cls" in value:
                refuse(where, f"class {value['cls']!r}")
            for k, v in value.items():
                plain(f"{where}.{k}", v)
        elif isinstance(value, list):
            for i, v in enumerate(value):
                plain(f"{where}[{i}]", v)
        elif isinstance(value, str) and TEMPLATE_CALL.search(value):
            refuse(where, f"template {value!r}")

    def ref(where, value, table):
        m = re.fullmatch(r"\{data\(([0-9a-f]+)\)\}", value) if isinstance(value, str) else None
        if m is None or m.group(1) not in table:
            refuse(where, f"reference {value!r}")
        return table[m.group(1)]

    for key in ("metadata", "user_parameters", "aliases"):
        plain(key, doc.get(key))
    for tok, d in data.items():
        if d.get("datatype") not in INTAKE_DATATYPES:
            refuse(f"data {tok}", f"datatype {d.get('datatype')!r}")
        url = (d.get("kwargs") or {}).get("url")
        if not isinstance(url, str) or not STORE_URL.fullmatch(url):
            refuse(f"data {tok}", f"url {url!r}")
        plain(f"data {tok}", {k: v for k, v in d.items() if k != "kwargs"})
        plain(f"data {tok}", {k: v for k, v in d["kwargs"].items() if k != "url"})
    for name, e in entries.items():
        kwargs = dict(e.get("kwargs") or {})
        if e.get("reader") == INTAKE_READERS[0]:
            args = kwargs.pop("args", None)
            if not isinstance(args, list) or len(args) != 1:
                refuse(f"entry {name}", f"args {args!r}")
            ref(f"entry {name}", args[0], data)
        elif e.get("reader") == INTAKE_READERS[1]:
            steps = kwargs.pop("steps", None) or [[None]]
            first = ref(f"entry {name} step 0", steps[0][0], entries)
            if first.get("reader") != INTAKE_READERS[0]:
                refuse(f"entry {name} step 0", f"reader {first.get('reader')!r}")
            for i, step in enumerate(steps[1:], 1):
                ok = (isinstance(step, list) and len(step) == 3 and step[0] == INTAKE_STEP
                      and isinstance(step[2], dict) and step[2].get("method_name") in INTAKE_METHODS)
                if not ok:
                    refuse(f"entry {name} step {i}", f"step {step!r}")
                plain(f"entry {name} step {i}", step[1:])
        else:
            refuse(f"entry {name}", f"reader {e.get('reader')!r}")
        plain(f"entry {name}", kwargs)
        plain(f"entry {name}", {k: v for k, v in e.items() if k != "kwargs"})
    return doc


def open_intake_catalog(path):
    """``intake.from_yaml_file(path)`` after :func:`check_intake_yaml` passed: the safe way to open
    an mmdl.yaml you did not write."""
    check_intake_yaml(path)
    return intake.from_yaml_file(str(path))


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
            if bad and not valid:
                raise ValueError(f"no {name} {bad[0]!r}: the catalogue at {self.root} is empty (no "
                                 "catalog/manifest/*.json there): is the root (root=, --root, "
                                 "$MMDL_ROOT) right?")
            if bad:
                raise ValueError(f"no {name} {bad[0]!r} in the catalogue; valid values: {valid}")
            df = df[df[name].isin(wanted)]
        return df.reset_index(drop=True)

    def __len__(self) -> int:
        return len(self.df)

    def holdings(self, df: pd.DataFrame | None = None) -> str:
        """What the catalogue (or ``df``, a part of it) holds, in words: model, release, seeds."""
        df = self.df if df is None else df
        by = df.groupby(["model", "release"])["seed"].unique().items()
        return "; ".join(f"model {m!r} in release {r!r} (seeds {seed_ranges(s)})" for (m, r), s in by)

    def release_of(self, seed: int, model: str | None = None, release: str | None = None) -> str:
        """The release to read ``seed`` from: ``release`` (default ``DEFAULT_RELEASE``) when no
        ``model`` is asked for; else the one release holding that model's realization of the seed
        (checked to be ``release`` when given). ``ValueError`` naming what the catalogue holds when
        none, or several, fit."""
        if model is None:
            return release or DEFAULT_RELEASE
        df = self.df
        if not len(df):
            raise ValueError(f"the catalogue at {self.root} is empty (no catalog/manifest/*.json there): "
                             "is the root (root=, --root, $MMDL_ROOT) right?")
        if model not in set(df.model):
            raise ValueError(f"no model {model!r} in the catalogue at {self.root}; "
                             f"it holds {self.holdings()}")
        sel = df[(df.model == model) & (df.seed == int(seed))]
        if release is not None:
            sel = sel[sel.release == release]
        releases = sorted(set(sel.release))
        if len(releases) == 1:
            return releases[0]
        if releases:
            raise ValueError(f"seed {seed} of model {model!r} is in releases {releases}: pass release= "
                             "to pick one")
        where = f" in release {release!r}" if release is not None else ""
        raise ValueError(f"seed {seed} of model {model!r}{where} is not in the catalogue; it holds "
                         f"{self.holdings(df[df.model == model])}")

    def why_missing(self, release: str, seed: int, component: str) -> str:
        """Why (release, seed, component) has no rows, naming what the catalogue holds instead."""
        df = self.df
        if not len(df):
            return (f"the catalogue at {self.root} is empty (no catalog/manifest/*.json there): "
                    "is the root (root=, --root, $MMDL_ROOT) right?")
        if release not in set(df.release):
            by_release = df.groupby("release")["seed"].unique().items()
            holds = "; ".join(f"{r} (seeds {seed_ranges(s)})" for r, s in by_release)
            return f"no release {release!r} in the catalogue at {self.root}; it holds {holds}"
        mine = df[df.release == release]
        if int(seed) not in set(mine.seed):
            return (f"seed {seed} of release {release!r} is not in the catalogue; "
                    f"committed seeds: {seed_ranges(mine.seed.unique())}")
        have = ", ".join(dict.fromkeys(mine[mine.seed == int(seed)].component))
        why = (f" ({component} is an optional product: stored only for a preset whose optional_products "
               "names it)") if component in products.OPTIONAL else ""
        return f"seed {seed} of release {release!r} has no {component!r}{why}; it holds {have}"


def as_integer(name: str, value) -> int:
    """``value`` as an int; ``ValueError`` unless it is a whole number (90.0 is 90; 90.4 is refused)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an integer; got {value!r}") from None
    if isinstance(value, bool) or not number.is_integer():
        raise ValueError(f"{name} must be an integer; got {value!r}")
    return int(number)


def _normalise_facet(name: str, value):
    if value is None and name in ("frequency", "stokes"):
        return NONE
    if name in ("seed",) or (name == "frequency" and value != NONE):
        return as_integer(f"facet {name}", value)
    return value


def open_catalog(root=None) -> CatalogView:
    """The catalogue under ``root`` (default: current directory, or $MMDL_ROOT)."""
    return CatalogView(root)
