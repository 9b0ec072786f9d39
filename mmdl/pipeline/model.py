"""Model directories: the network weights and calibration files a preset runs with.

A model directory holds ``model.json``::

    {"name": "...", "description": "...", "trained_on": "...",
     "pixgan": "pixgan.pt", "vaegan": "vaegan.pt",          # ours, or reference files + "format": "cosmikyu"
     "calibration": "calibration.npz",                        # optional: transfer functions
     "normalization": "normalization.json"}                   # optional: the network units

``calibration.npz`` (optional) holds ``tf1d_<comp>`` (C_ell-domain filter, ell = 0..lmax) and
``tf2d_<comp>_py`` / ``tf2d_<comp>_px`` (separable Fourier filters in numpy FFT order) for comp in
kappa, ksz, tsz, ``src_<comp>_in`` / ``src_<comp>_out`` (quantile tables of 148 GHz pixel fluxes
[mJy]) and ``src_<comp>_peaks`` (0/1: the table applies to collapsed peaks) for cib and radio, and
``mix_<comp>_alpha`` / ``mix_<comp>_beta`` (kappa mixing, ell = 0..lmax; replaces ``tf1d_<comp>``)
for ksz, tsz, cib, radio, and ``pix_<comp>_in`` / ``pix_<comp>_out`` (a monotone map of the raw
pixel values, applied first) for ksz or tsz. Missing filters are the identity. ``normalization.json`` (the form of ``mmdl/data/normalization.json``)
gives the normalisation the networks were trained with; without it the paper's table is used.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

SMOOTH = ("kappa", "ksz", "tsz")


@dataclass(frozen=True)
class Model:
    path: Path
    name: str
    description: str
    trained_on: str
    pixgan: Path
    vaegan: Path | None
    format: str = "mmdl"
    calibration: dict = field(default_factory=dict)
    normalization: dict | None = None  # component -> NormParams; None: the paper's table

    def record(self) -> dict:
        return {"name": self.name, "description": self.description, "trained_on": self.trained_on,
                "path": str(self.path), "format": self.format,
                "calibrated": sorted(self.calibration), "own_normalization": self.normalization is not None}

    def runner(self, **kw):
        from mmdl.nets.checkpoint import load
        from mmdl.nets.inference import TileInference

        pix = load(self.pixgan, kind="pixgan")
        vae = load(self.vaegan, kind="vaegan") if self.vaegan else None
        return TileInference(pix, vae, normalization=self.normalization, **kw)


def _search_paths(name: str) -> list[Path]:
    paths = [Path(str(resources.files("mmdl.data"))) / "models" / name]
    if os.environ.get("MMDL_MODELS"):
        paths.insert(0, Path(os.environ["MMDL_MODELS"]) / name)
    return paths


HOW_TO_GET = {
    "demo": "the demo model ships in mmdl/data/models/demo (rebuild it with scripts/train_demo.py); "
            "or pass --model DIR with a model directory of your own",
    "paper": "put the reference checkpoints (cosmikyu resources/pixgan/generator_6.pt and "
             "resources/vaegan/generator_13.pt, via git lfs pull) in $MMDL_MODELS/paper with a model.json "
             "saying \"format\": \"cosmikyu\" (see docs/pipeline.md), or pass --model DIR",
}


def load_model(name_or_path) -> Model:
    """Resolve a model by directory path or by name (``$MMDL_MODELS/<name>``, then the package)."""
    candidates = [Path(name_or_path)] if os.sep in str(name_or_path) or Path(name_or_path).is_dir() else []
    candidates += _search_paths(str(name_or_path))
    for path in candidates:
        if (path / "model.json").is_file():
            return _read(path)
    hint = HOW_TO_GET.get(str(name_or_path), "pass --model DIR pointing at a directory with model.json")
    raise FileNotFoundError(f"model {name_or_path!r} not found (looked in {', '.join(map(str, candidates))}): {hint}")


def _read(path: Path) -> Model:
    meta = json.loads((path / "model.json").read_text())
    for key in ("name", "pixgan"):
        if key not in meta:
            raise ValueError(f"{path / 'model.json'} lacks {key!r}")
    files = {k: path / meta[k] for k in ("pixgan", "vaegan", "calibration", "normalization") if meta.get(k)}
    for k, f in files.items():
        if not f.is_file():
            raise FileNotFoundError(f"model {meta['name']!r}: {k} file {f} is missing")
    calibration = {}
    if "calibration" in files:
        with np.load(files["calibration"], allow_pickle=False) as f:
            calibration = {k: np.asarray(f[k]) for k in f.files}
    normalization = None
    if "normalization" in files:
        from mmdl.sky.normalization import NormParams

        raw = json.loads(files["normalization"].read_text())
        normalization = {k: NormParams(**v) for k, v in raw.items() if k != "description"}
    return Model(path=path, name=meta["name"], description=meta.get("description", ""),
                 trained_on=meta.get("trained_on", "unknown"), pixgan=files["pixgan"],
                 vaegan=files.get("vaegan"), format=meta.get("format", "mmdl"), calibration=calibration,
                 normalization=normalization)


def save_model_dir(path, pixgan, vaegan=None, name="model", description="", trained_on="", calibration=None) -> Path:
    """Write a model directory from our modules (and optional calibration arrays)."""
    from mmdl.nets.checkpoint import save

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    meta = {"name": name, "description": description, "trained_on": trained_on, "pixgan": "pixgan.pt"}
    save(path / "pixgan.pt", pixgan)
    if vaegan is not None:
        save(path / "vaegan.pt", vaegan)
        meta["vaegan"] = "vaegan.pt"
    if calibration:
        np.savez(path / "calibration.npz", **calibration)
        meta["calibration"] = "calibration.npz"
    (path / "model.json").write_text(json.dumps(meta, indent=1))
    return path


def read_cosmikyu_transfer(path_1d=None, path_2d=None) -> dict:
    """Calibration arrays from the reference files ``033021_mlsims_transf_1dspec_final.npz`` and
    ``..._2dspec_final.npz`` (the latter stores pickled dicts: read only a copy you trust)."""
    out = {}
    if path_1d:
        with np.load(path_1d, allow_pickle=False) as f:
            for comp in SMOOTH:
                out[f"tf1d_{comp}"] = np.asarray(f[comp], dtype=np.float64)
    if path_2d:
        with np.load(path_2d, allow_pickle=True) as f:
            for comp in SMOOTH:
                d = f[comp].item()
                out[f"tf2d_{comp}_py"] = np.asarray(d["py"], np.float64)
                out[f"tf2d_{comp}_px"] = np.asarray(d["px"], np.float64)
    return out
