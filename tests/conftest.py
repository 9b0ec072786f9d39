import os
import pathlib
import shutil

import ducc0
import pytest
import torch
from skies import write_realization

from mmdl.pipeline.process import LIBRARY_THREAD_VARS

DATA = pathlib.Path(__file__).resolve().parent / "data"
SHARED = pathlib.Path(__file__).resolve().parents[2] / "shared" / "cosmikyu-resources"
PACKAGE_REFERENCE = pathlib.Path(__file__).resolve().parents[1] / "mmdl" / "data" / "reference"
# the reference code's transfer functions and normalisation: the shared copy beside the checkout
# when there is one, else the byte-identical test copies (tests/data/cosmikyu/README.md)
RESOURCES = SHARED if SHARED.is_dir() else DATA / "cosmikyu"


@pytest.fixture(autouse=True)
def library_threads():
    """Each test starts with the session's library threads: a stage run in this process with a
    dask worker's share (``mmdl.pipeline.process.set_threads``) changes torch's and ducc0's
    threads, and with them the rounding of the next test's networks and transforms."""
    env = {k: os.environ.get(k) for k in LIBRARY_THREAD_VARS}
    torch_threads, pool = torch.get_num_threads(), ducc0.misc.thread_pool_size()
    yield
    for key, value in env.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value
    if torch.get_num_threads() != torch_threads:
        torch.set_num_threads(torch_threads)
    if ducc0.misc.thread_pool_size() != pool:
        ducc0.misc.resize_thread_pool(pool)


@pytest.fixture(scope="session")
def resources_dir(tmp_path_factory):
    """All seven reference data files in one directory: the shared copy beside the checkout, or (a
    clean clone) links to the test copies and to the package's shipped ones (mmdl/data/reference)."""
    if SHARED.is_dir():
        return SHARED
    out = tmp_path_factory.mktemp("cosmikyu-resources")
    for f in [*(DATA / "cosmikyu").glob("*.np[yz]"), *PACKAGE_REFERENCE.glob("*.np[yz]"),
              *PACKAGE_REFERENCE.glob("*.dat")]:
        (out / f.name).symlink_to(f)
    return out


@pytest.fixture(scope="module")
def module_tmp(request, tmp_path_factory):
    """``module_tmp(name)``: a new directory for a module's fixtures, removed once the module's
    tests are done unless one of them failed. pytest keeps what ``tmp_path_factory`` makes until
    the session ends; a whole run kept ~3.5 GB that way (and ~6 GB more of ``tmp_path`` before
    ``tmp_path_retention_policy = "failed"`` in pyproject.toml), more than a CI disk had free."""
    made, failed = [], request.session.testsfailed

    def mktemp(name):
        made.append(tmp_path_factory.mktemp(name))
        return made[-1]

    yield mktemp
    if request.session.testsfailed == failed:
        for path in made:
            shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="module")
def two_seeds(module_tmp):
    """Two small stored realizations (seeds 0, 1) in one root: (root, {seed: {product key: map}})."""
    root = module_tmp("root")
    maps = {s: write_realization(root, s)[0] for s in (0, 1)}
    return root, maps
