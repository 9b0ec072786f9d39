import pathlib

import pytest
from skies import write_realization

DATA = pathlib.Path(__file__).resolve().parent / "data"
SHARED = pathlib.Path(__file__).resolve().parents[2] / "shared" / "cosmikyu-resources"
PACKAGE_REFERENCE = pathlib.Path(__file__).resolve().parents[1] / "mmdl" / "data" / "reference"
# the reference code's transfer functions and normalisation: the shared copy beside the checkout
# when there is one, else the byte-identical test copies (tests/data/cosmikyu/README.md)
RESOURCES = SHARED if SHARED.is_dir() else DATA / "cosmikyu"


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
def two_seeds(tmp_path_factory):
    """Two small stored realizations (seeds 0, 1) in one root: (root, {seed: {product key: map}})."""
    root = tmp_path_factory.mktemp("root")
    maps = {s: write_realization(root, s)[0] for s in (0, 1)}
    return root, maps
