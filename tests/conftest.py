import pathlib

import pytest

RESOURCES = pathlib.Path(__file__).resolve().parents[2] / "shared" / "cosmikyu-resources"
DATA = pathlib.Path(__file__).resolve().parent / "data"


@pytest.fixture
def resources_dir():
    """The reference code's small data files (shared/cosmikyu-resources), when present beside the checkout."""
    if not RESOURCES.is_dir():
        pytest.skip(f"reference resources not found at {RESOURCES}")
    return RESOURCES
