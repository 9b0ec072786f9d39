"""What a realization was made from, recorded in its products' attributes without machine paths.

``inputs_record(real)`` names every file the run read and its sha256:

- the data files its preset chose (``kappa_spectrum``, ``cmb_spectra``, ``spectral_index_cib``,
  ``spectral_index_radio``), by their path in the package (``mmdl/data/...``);
- the network normalisation: the model's ``normalization.json`` or the package's table;
- the model's files (``model.json``, ``pixgan``, ``vaegan``, ``calibration``), as ``model/<file>``,
  relative to the model directory (the model's name is the ``model`` attribute's ``name``);
- a user kappa map given as a file (``kappa_map``), by its file name.

Digests are computed once per process for each file (keyed by path, size and modification time).

``portable_preset_record(real)`` (the products' ``preset`` attribute) carries, under ``lensing``,
how the lensed CMB was made (``lensing_record``): the backend, its accuracy (epsilon) and
precision, lmax, rows per lensing call, and the versions of the libraries that did it.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from pathlib import Path

import ducc0
import pixell

from mmdl.pipeline.cmb import lensing_settings
from mmdl.sky.spectra import CMB_SPECTRA_FILES, KAPPA_SPECTRUM_FILES, data_file
from mmdl.sky.spectral_index import SPECTRAL_INDEX_FILES

MODEL_FILES = ("pixgan", "vaegan", "calibration", "normalization")


def sha256_file(path) -> str:
    """The sha256 hex digest of a file's bytes."""
    st = os.stat(path)
    return _sha256(str(Path(path).resolve()), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=64)
def _sha256(path: str, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _entry(name: str, path) -> dict:
    return {"file": name, "sha256": sha256_file(path)}


def _package(name: str) -> dict:
    return _entry(f"mmdl/data/{name}", data_file(name))


def inputs_record(real) -> dict:
    """{role: {"file": portable name, "sha256": hex}} of every input file of realization ``real``."""
    p = real.preset
    out = {}
    kappa_source = real._kappa_source
    if kappa_source is not None:
        out["kappa_map"] = _entry(Path(kappa_source).name, kappa_source)
    elif real.kappa_input is None:
        out["kappa_spectrum"] = _package(KAPPA_SPECTRUM_FILES[p.kappa_spectrum])
    out["cmb_spectra"] = _package(CMB_SPECTRA_FILES[p.cmb_spectra])
    for comp, name in SPECTRAL_INDEX_FILES[p.spectral_index_tables].items():
        out[f"spectral_index_{comp}"] = _package(name)
    model_dir = Path(real.model.path)
    meta = json.loads((model_dir / "model.json").read_text())
    out["model.json"] = _entry("model/model.json", model_dir / "model.json")
    for role in MODEL_FILES:
        if meta.get(role):
            out[role] = _entry(f"model/{meta[role]}", model_dir / meta[role])
    if "normalization" not in out:
        out["normalization"] = _package("normalization.json")
    return out


def lensing_record(real) -> dict:
    """{"backend", "epsilon", "precision", "lmax", "band_rows", "deflection", "versions"} of the
    lensing of ``real`` (``mmdl.pipeline.cmb.lensing_settings``; versions of ducc0, which both
    backends run on, and pixell)."""
    rows = real.cut[1] - real.cut[0] if real.patch else real.shape[0]
    return lensing_settings(real.preset, real.shape[1], rows) | {
        "versions": {"ducc0": ducc0.__version__, "pixell": pixell.__version__}}


def portable_model_record(real) -> dict:
    """The model's record without its directory (a path of the machine that ran it)."""
    return {k: v for k, v in real.model.record().items() if k != "path"}


def portable_preset_record(real) -> dict:
    """The preset's record, its ``model`` reduced to a name when the preset gave a directory path,
    with the lensing settings it implies (``lensing``: ``lensing_record``)."""
    rec = real.preset.record() | {"lensing": lensing_record(real)}
    if os.sep in rec["model"] or Path(rec["model"]).is_absolute():
        rec["model"] = Path(rec["model"]).name
    return rec


def portable_kappa_input(real) -> str:
    """How the input kappa came ("gaussian", "array (crc32 ...)", "<file name> (crc32 ...)"): the
    run identity's text with a user file's path reduced to its name."""
    ident = real.identity["kappa"]
    source = real._kappa_source
    if source is None:
        return ident
    return Path(source).name + ident[ident.rfind(" (crc32 "):]
