import pathlib

import pytest
from skies import write_realization

RESOURCES = pathlib.Path(__file__).resolve().parents[2] / "shared" / "cosmikyu-resources"
DATA = pathlib.Path(__file__).resolve().parent / "data"


@pytest.fixture
def resources_dir():
    """The reference code's small data files (shared/cosmikyu-resources), when present beside the checkout."""
    if not RESOURCES.is_dir():
        pytest.skip(f"reference resources not found at {RESOURCES}")
    return RESOURCES


@pytest.fixture(scope="module")
def two_seeds(tmp_path_factory):
    """Two small stored realizations (seeds 0, 1) in one root: (root, {seed: {product key: map}})."""
    root = tmp_path_factory.mktemp("root")
    maps = {s: write_realization(root, s)[0] for s in (0, 1)}
    return root, maps
