"""Model directories: the network weights and calibration files a preset runs with.

A model directory holds ``model.json``::

    {"name": "...", "description": "...", "trained_on": "...",
     "pixgan": "pixgan.pt", "vaegan": "vaegan.pt",          # ours, or reference files + "format": "cosmikyu"
     "calibration": "calibration.npz",                        # optional: transfer functions
     "normalization": "normalization.json",                   # optional: the network units
     "imported": {...}}                                       # import-cosmikyu: the files' sha256

``calibration.npz`` (optional) holds the corrections fitted for the model, in the grammar of
``mmdl.pipeline.calibration`` (read and validated there). Missing corrections are the identity.
``normalization.json`` (the form of ``mmdl/data/normalization.json``)
gives the normalisation the networks were trained with; without it the paper's table is used.

:func:`load_model` reads ``model.json``, the calibration and the normalisation, refusing files that
do not parse; :func:`check_model` loads the networks too and checks that they fit a preset (tile
size, map shape of the transfer functions): runs call it before any stage, a bulk job once in its
client before it submits a task.
"""

from __future__ import annotations

import functools
import json
import os
import zipfile
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from mmdl.pipeline.calibration import Calibration
from mmdl.sky.normalization import NormParams


@dataclass(frozen=True)
class Model:
    path: Path
    name: str
    description: str
    trained_on: str
    pixgan: Path
    vaegan: Path | None
    format: str = "mmdl"
    calibration: Calibration = field(default_factory=Calibration)
    normalization: dict | None = None  # component -> NormParams; None: the paper's table

    def record(self) -> dict:
        return {"name": self.name, "description": self.description, "trained_on": self.trained_on,
                "path": str(self.path), "format": self.format,
                "calibrated": self.calibration.keys(), "own_normalization": self.normalization is not None}

    def runner(self, **kw):
        """The tile-inference runner (``mmdl.nets.TileInference``) of these weights."""
        # lazy: torch loads only where a network runs (not in the corrections or products tasks)
        from mmdl.nets.checkpoint import load  # noqa: PLC0415
        from mmdl.nets.inference import TileInference  # noqa: PLC0415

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
    "paper": "get the reference checkpoints (cosmikyu resources/pixgan/generator_6.pt and "
             "resources/vaegan/generator_13.pt, via git lfs pull) and run `mmdl model import-cosmikyu "
             "--from cosmikyu/resources --out $MMDL_MODELS/paper` (docs/networks.md), or pass --model DIR",
}


def load_model(name_or_path, calibration: bool = True) -> Model:
    """Resolve a model by directory path or by name (``$MMDL_MODELS/<name>``, then the package).
    ``calibration=False`` leaves its calibration out (unread: ``mmdl calibrate`` replaces it)."""
    candidates = [Path(name_or_path)] if os.sep in str(name_or_path) or Path(name_or_path).is_dir() else []
    candidates += _search_paths(str(name_or_path))
    for path in candidates:
        if (path / "model.json").is_file():
            return _read(path, calibration)
    hint = HOW_TO_GET.get(str(name_or_path), "pass --model DIR pointing at a directory with model.json")
    looked = ", ".join(map(str, candidates))
    raise FileNotFoundError(f"model {name_or_path!r} not found (looked in {looked}): {hint}")


def _read(path: Path, with_calibration: bool = True) -> Model:
    meta = json.loads((path / "model.json").read_text())
    for key in ("name", "pixgan"):
        if key not in meta:
            raise ValueError(f"{path / 'model.json'} lacks {key!r}")
    files = {k: path / meta[k] for k in ("pixgan", "vaegan", "calibration", "normalization") if meta.get(k)}
    for k, f in files.items():
        if not f.is_file():
            raise FileNotFoundError(f"model {meta['name']!r}: {k} file {f} is missing")
    calibration = Calibration()
    if with_calibration and "calibration" in files:
        if not zipfile.is_zipfile(files["calibration"]):  # an .npz is a zip archive; truncated, it is not
            raise ValueError(f"model {meta['name']!r}: calibration file {files['calibration']} is not a "
                             "readable .npz (not a whole zip archive)")
        calibration = Calibration.read(files["calibration"])
    normalization = None
    if "normalization" in files:
        try:
            raw = json.loads(files["normalization"].read_text())
            normalization = {k: NormParams(**v) for k, v in raw.items() if k != "description"}
        except (json.JSONDecodeError, TypeError, AttributeError) as err:
            raise ValueError(f"model {meta['name']!r}: normalization file {files['normalization']} is not "
                             f"{{component: {{field: value}}}} JSON ({type(err).__name__}: {err})") from None
    return Model(path=path, name=meta["name"], description=meta.get("description", ""),
                 trained_on=meta.get("trained_on", "unknown"), pixgan=files["pixgan"],
                 vaegan=files.get("vaegan"), format=meta.get("format", "mmdl"), calibration=calibration,
                 normalization=normalization)


def check_model(model: Model, tile: int, shape) -> None:
    """Refuse (``ValueError`` naming the file) a model that cannot run on ``tile``-pixel tiles of a
    full-sky (ny, nx) map: a checkpoint that does not load or holds another kind of network,
    networks for another tile size or that do not pair, 2-D transfer functions of another shape."""
    files = tuple((kind, *_stamp(path)) for kind, path in (("pixgan", model.pixgan), ("vaegan", model.vaegan))
                  if path is not None)
    net_tile = _network_tile(model.name, files)
    if net_tile != int(tile):
        raise ValueError(f"model {model.name!r} ({model.path}) has networks for {net_tile}-pixel tiles; "
                         f"the preset cuts {int(tile)}-pixel tiles (use the model made for this preset)")
    ny, nx = (int(n) for n in shape[-2:])
    for comp, (py, px) in model.calibration.transfer_2d.items():
        if py.shape != (ny,) or px.shape != (nx,):
            raise ValueError(f"model {model.name!r} ({model.path}): the calibration's 2-D transfer "
                             f"function of {comp} is for a ({py.size}, {px.size}) map; the preset's map "
                             f"is ({ny}, {nx})")


def _stamp(path: Path) -> tuple[str, int, int]:
    st = Path(path).stat()
    return str(path), st.st_size, st.st_mtime_ns


@functools.lru_cache(maxsize=4)
def _network_tile(name: str, files: tuple) -> int:
    """The tile size of a model's networks, ``files`` ((kind, path, size, mtime), ...), each loaded
    and the pair checked (``TileInference``): once per version of the files."""
    # lazy: torch loads only where networks are checked or run
    from mmdl.nets.checkpoint import load  # noqa: PLC0415
    from mmdl.nets.inference import TileInference  # noqa: PLC0415

    nets = {}
    for kind, path, _, _ in files:
        try:
            nets[kind] = load(path, kind=kind)
        except Exception as err:  # noqa: BLE001 - whatever torch raises, the file is what is wrong
            raise ValueError(f"model {name!r}: its {kind} checkpoint {path} does not load "
                             f"({type(err).__name__}: {err})") from None
    try:
        return TileInference(nets["pixgan"], nets.get("vaegan"), device="cpu").tile
    except (ValueError, KeyError) as err:
        raise ValueError(f"model {name!r}: its networks do not pair: {err}") from None


def save_model_dir(path, pixgan, vaegan=None, name="model", description="", trained_on="",
                   calibration=None) -> Path:
    """Write a model directory from our modules (and an optional :class:`Calibration` or its arrays)."""
    from mmdl.nets.checkpoint import save  # noqa: PLC0415 - lazy: torch only where networks are saved

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    meta = {"name": name, "description": description, "trained_on": trained_on, "pixgan": "pixgan.pt"}
    save(path / "pixgan.pt", pixgan)
    if vaegan is not None:
        save(path / "vaegan.pt", vaegan)
        meta["vaegan"] = "vaegan.pt"
    calibration = Calibration.coerce(calibration)
    if calibration:
        calibration.write(path / "calibration.npz")
        meta["calibration"] = "calibration.npz"
    (path / "model.json").write_text(json.dumps(meta, indent=1))
    return path

