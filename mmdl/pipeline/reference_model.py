"""A model directory built from the reference code's released files (``mmdl model import-cosmikyu``).

The reference (``dwhan89/cosmikyu``, folder ``resources/``) publishes the paper's networks and the
numbers they run with; ``REFERENCE_FILES`` names each file by its role. Every file is checked
strictly before anything is written: the state dicts key by key and shape by shape against the
paper networks (``mmdl.nets.cosmikyu``), the transfer functions against the paper grid and band
limit, the normalisation's components and fields. The directory gets the two checkpoints
(copied unchanged, under the reference's names), ``calibration.npz`` (the transfer functions),
``normalization.json`` and a ``model.json`` with ``"format": "cosmikyu"`` and the sha256 of every
reference file it came from.

The 2-D transfer function is a filter on the paper's 0.5' full-sky grid (21600, 43200), which runs
at any other resolution refuse (``mmdl.pipeline.model.check_model``). ``keep_transfer_2d=False``
leaves it out, so that the paper networks run at another ``res_arcmin`` with the 1-D transfer
functions alone (in ell, cut at the preset's lmax); ``model.json`` says so (``imported.left_out``).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mmdl import __version__
from mmdl.geometry import fullsky_geometry
from mmdl.nets.checkpoint import FORMAT, read_checkpoint_file
from mmdl.nets.cosmikyu import from_cosmikyu_state_dict
from mmdl.pipeline.calibration import Calibration, read_cosmikyu_transfer
from mmdl.pipeline.model import Model, load_model
from mmdl.pipeline.presets import load_preset
from mmdl.pipeline.provenance import sha256_file
from mmdl.products import SMOOTH_FIELDS
from mmdl.sky.normalization import read_cosmikyu_normalization

# role -> (the reference's file name, its folder under the reference's resources/)
REFERENCE_FILES = {
    "pixgan": ("generator_6.pt", "pixgan"),
    "vaegan": ("generator_13.pt", "vaegan"),
    "transfer_1d": ("033021_mlsims_transf_1dspec_final.npz", ""),
    "transfer_2d": ("033021_mlsims_transf_2dspec_final.npz", ""),
    "normalization": ("281220_logz_normalization_info_validation.npz", ""),
}
WHERE = ("the reference publishes them in https://github.com/dwhan89/cosmikyu, folder resources/ "
         "(the .pt files are Git LFS objects: `git lfs pull` in a clone; docs/networks.md)")
# the 2-D file also holds filters for the source maps, which the reference never applies
TRANSFER_2D_UNUSED = ("ir", "rad")
# the normalisation file's components -> whether they carry a log scale (``lognorm_std``)
NORMALIZATION_KEYS = {"kappa": False, "ksz": False, "tsz": True, "ir_pts": True, "rad_pts": True}
LFS_POINTER = b"version https://git-lfs"
TRANSFER_2D_LEFT_OUT = ("left out at import (keep_transfer_2d=False): the reference's 2-D transfer "
                        "function is on the 0.5' grid (21600, 43200) only; the 1-D transfer functions apply")
BUFFERS = ("running_mean", "running_var", "num_batches_tracked")  # BatchNorm state, not parameters


@dataclass(frozen=True)
class ImportedNetwork:
    """One checked checkpoint: its role, file in the model directory (the reference's name for that
    role), parameters in the file (the reference's unused modules included) and in the active path."""

    role: str
    file: str
    parameters_in_file: int
    parameters_used: int


def find_reference_files(directory, roles=tuple(REFERENCE_FILES)) -> dict[str, Path]:
    """The ``REFERENCE_FILES`` of ``roles`` in ``directory`` itself or in its ``pixgan/`` and
    ``vaegan/`` folders (the reference's ``resources/`` layout); any missing raises
    ``FileNotFoundError`` naming them all."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"--from {directory}: not a directory")
    found, missing = {}, []
    for role in roles:
        name, folder = REFERENCE_FILES[role]
        places = [directory / name] + ([directory / folder / name] if folder else [])
        hit = next((p for p in places if p.is_file()), None)
        if hit is None:
            missing.append(" or ".join(map(str, places)))
        else:
            found[role] = hit
    if missing:
        raise FileNotFoundError(f"reference file(s) missing: {'; '.join(missing)}. {WHERE}")
    return found


def _check_exists(files: dict[str, Path]) -> None:
    for role, path in files.items():
        if not path.is_file():
            raise FileNotFoundError(f"{role} file {path} not found (the reference's "
                                    f"{REFERENCE_FILES[role][0]}); {WHERE}")
        with open(path, "rb") as f:
            if f.read(len(LFS_POINTER)) == LFS_POINTER:
                raise ValueError(f"{role} file {path} is a Git LFS pointer, not the file itself: "
                                 f"run `git lfs pull` in the cosmikyu clone")


def _check_transfer_1d(path: Path, lmax: int) -> None:
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise _foreign("transfer_1d", path, err) from None
    _check_keys(path, "transfer_1d", set(arrays), set(SMOOTH_FIELDS))
    for comp, fl in arrays.items():
        if fl.shape != (lmax + 1,) or not np.issubdtype(fl.dtype, np.floating) or not np.isfinite(fl).all():
            raise ValueError(f"transfer_1d file {path}: key {comp!r} holds {fl.dtype} of shape {fl.shape}; "
                             f"the paper's 1-D transfer function is finite floats of shape ({lmax + 1},) "
                             f"(ell = 0..{lmax})")


def _check_transfer_2d(path: Path, shape: tuple[int, int]) -> None:
    ny, nx = shape
    try:
        # the reference stores each filter as a pickled dict {"py", "px"}: unpickled on purpose,
        # from the file the user names as the reference's
        with np.load(path, allow_pickle=True) as f:
            entries = {k: f[k] for k in f.files}
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise _foreign("transfer_2d", path, err) from None
    _check_keys(path, "transfer_2d", set(entries), set(SMOOTH_FIELDS), optional=set(TRANSFER_2D_UNUSED))
    for comp, entry in entries.items():
        d = entry.item() if entry.dtype == object and entry.shape == () else None
        if not isinstance(d, dict) or set(d) != {"py", "px"}:
            raise ValueError(f"transfer_2d file {path}: key {comp!r} is not a dict of 'py' and 'px'")
        for part, n in (("py", ny), ("px", nx)):
            a = np.asarray(d[part])
            if a.shape != (n,) or not np.issubdtype(a.dtype, np.floating) or not np.isfinite(a).all():
                raise ValueError(f"transfer_2d file {path}: {comp}[{part!r}] has shape {a.shape}; the paper "
                                 f"grid ({ny}, {nx}) needs finite floats of shape ({n},)")


def _check_normalization(path: Path) -> None:
    try:
        with np.load(path, allow_pickle=True) as f:  # pickled dicts, as the reference wrote them
            entries = {k: f[k] for k in f.files}
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise _foreign("normalization", path, err) from None
    _check_keys(path, "normalization", set(entries), set(NORMALIZATION_KEYS))
    for comp, logged in NORMALIZATION_KEYS.items():
        entry = entries[comp]
        d = entry.item() if entry.dtype == object and entry.shape == () else None
        need = {"znorm_mean", "znorm_std"} | ({"lognorm_std"} if logged else set())
        if not isinstance(d, dict) or not need <= set(d):
            raise ValueError(f"normalization file {path}: key {comp!r} lacks "
                             f"{', '.join(sorted(need - set(d or {})))}")


def _foreign(role: str, path: Path, why) -> ValueError:
    return ValueError(f"{role} file {path} is not the reference's {REFERENCE_FILES[role][0]}: {why}")


def _check_keys(path: Path, role: str, keys: set, required: set, optional: set = frozenset()) -> None:
    missing, unexpected = sorted(required - keys), sorted(keys - required - optional)
    if missing or unexpected:
        detail = [f"missing key {k!r}" for k in missing] + [f"unexpected key {k!r}" for k in unexpected]
        raise _foreign(role, path, ", ".join(detail))


def _check_network(path: Path, role: str) -> ImportedNetwork:
    """Read a reference state dict safely and load it strictly into the paper network ``role``."""
    try:
        obj = read_checkpoint_file(path)
    except (RuntimeError, EOFError, OSError, ValueError) as err:  # UnsafeCheckpointError included
        raise ValueError(f"{role} file {path} cannot be read as a torch file (truncated or not a "
                         f"checkpoint): {err}") from None
    if not isinstance(obj, dict) or not all(isinstance(k, str) for k in obj):
        raise ValueError(f"{role} file {path} holds a {type(obj).__name__}, not a state dict")
    if obj.get("format") == FORMAT:
        raise ValueError(f"{role} file {path} is an mmdl checkpoint, not a reference state dict: "
                         f"use it in a model directory of format 'mmdl' (docs/pipeline.md)")
    try:
        module = from_cosmikyu_state_dict(obj, role)
    except KeyError as err:
        raise _foreign(role, path, err.args[0]) from None
    except ValueError as err:
        raise _foreign(role, path, err) from None
    in_file = sum(t.numel() for k, t in obj.items() if not k.endswith(BUFFERS))
    used = sum(p.numel() for p in module.parameters())
    return ImportedNetwork(role, REFERENCE_FILES[role][0], in_file, used)


def reference_calibration(path_1d, path_2d) -> Calibration:
    """The reference's transfer functions as a :class:`Calibration`, marked as fitted to tiles cut
    the reference's way (``tile_extraction = "reference"``) where the record carries that field."""
    cal = read_cosmikyu_transfer(path_1d, path_2d)
    if "tile_extraction" in {f.name for f in dataclasses.fields(Calibration)}:
        cal = dataclasses.replace(cal, tile_extraction="reference")
    return cal


def _write_model_dir(build: Path, files: dict[str, Path], nets: list[ImportedNetwork], name: str) -> None:
    """The checked reference files as a model directory in ``build`` (without a ``transfer_2d``
    entry in ``files``: the 2-D transfer function left out, and said so)."""
    sources = {}
    for role, path in files.items():
        sources[role] = {"file": path.name, "path": str(path), "bytes": path.stat().st_size,
                         "sha256": sha256_file(path)}
    for net in nets:
        shutil.copyfile(files[net.role], build / net.file)
        if sha256_file(build / net.file) != sources[net.role]["sha256"]:
            raise OSError(f"the copy of {files[net.role]} in {build} differs from it")
    reference_calibration(files["transfer_1d"], files.get("transfer_2d")).write(build / "calibration.npz")
    table = read_cosmikyu_normalization(files["normalization"])
    norm = {"description": f"network normalisation of the reference file {files['normalization'].name}"}
    norm.update({comp: dataclasses.asdict(p) for comp, p in table.items()})
    (build / "normalization.json").write_text(json.dumps(norm, indent=1))
    meta = {"name": name,
            "description": "the MillimeterDL networks (Han, Sehgal & Villaescusa-Navarro 2021), "
                           "the reference code's checkpoints and transfer functions",
            "trained_on": "the Sehgal et al. 2010 simulation (the reference's training)",
            "format": "cosmikyu", "pixgan": nets[0].file, "vaegan": nets[1].file,
            "calibration": "calibration.npz", "normalization": "normalization.json",
            "imported": {"by": f"mmdl {__version__} model import-cosmikyu", "reference_files": sources}}
    if "transfer_2d" not in files:
        meta["imported"]["left_out"] = {"transfer_2d": TRANSFER_2D_LEFT_OUT}
    (build / "model.json").write_text(json.dumps(meta, indent=1))


def import_cosmikyu(out, pixgan, vaegan, transfer_1d, transfer_2d, normalization, name: str = "paper",
                    force: bool = False, keep_transfer_2d: bool = True
                    ) -> tuple[Model, list[ImportedNetwork]]:
    """Check the reference files (paths) and build the model directory ``out`` from them; returns
    the model as :func:`load_model` reads it and the two checked networks.

    ``keep_transfer_2d=False``: the 2-D transfer function (0.5' grid only, see the module doc) is
    left out; ``transfer_2d`` must then be None. Raises ``FileNotFoundError`` / ``ValueError``
    naming the file (and key) at fault before anything is written; ``out`` holding a model is
    replaced only with ``force``."""
    files = {"pixgan": pixgan, "vaegan": vaegan, "transfer_1d": transfer_1d, "transfer_2d": transfer_2d,
             "normalization": normalization}
    if not keep_transfer_2d:
        if transfer_2d is not None:
            raise ValueError(f"transfer_2d file {transfer_2d} given with keep_transfer_2d=False; give one or "
                             f"the other")
        del files["transfer_2d"]
    missing = [role for role, p in files.items() if p is None]
    if missing:
        raise ValueError(f"no file given for {', '.join(missing)} (or pass --from DIR)")
    files = {role: Path(p).resolve() for role, p in files.items()}
    out = Path(out).resolve()
    if (out / "model.json").exists() and not force:
        raise FileExistsError(f"{out} already holds a model (model.json); pass --force to replace it")
    if out.exists() and not (out / "model.json").exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} exists and is not a model directory; choose an empty or new --out")
    paper = load_preset("paper")
    shape = fullsky_geometry(paper.res_arcmin)[0]
    # cheap checks first, the two large state dicts last
    _check_exists(files)
    _check_transfer_1d(files["transfer_1d"], paper.lmax)
    if "transfer_2d" in files:
        _check_transfer_2d(files["transfer_2d"], shape)
    _check_normalization(files["normalization"])
    nets = [_check_network(files[role], role) for role in ("pixgan", "vaegan")]

    build = out.with_name(f".{out.name}.importing")
    shutil.rmtree(build, ignore_errors=True)
    build.mkdir(parents=True)
    try:
        _write_model_dir(build, files, nets, name)
        load_model(build)  # the directory reads back before it takes the place of ``out``
    except BaseException:
        shutil.rmtree(build, ignore_errors=True)
        raise
    if out.exists():
        old = out.with_name(f".{out.name}.replaced")
        shutil.rmtree(old, ignore_errors=True)
        out.rename(old)
        build.rename(out)
        shutil.rmtree(old)
    else:
        build.rename(out)
    return load_model(out), nets
