"""Shared test fixtures: locating ../shared and the skip-or-fail policy for it.

Tests that need ../shared (real CamVid frames, the TFLite files) skip with a reason when it
is absent, and *fail* instead when FSJAX_REQUIRE_ASSETS=1 (as CI sets it).
"""

import os
from pathlib import Path

import pytest

SHARED_DIR = Path(__file__).resolve().parents[1].parent / "shared"


def require_shared(*relative: str) -> Path:
    """Path to ../shared (or a file/folder in it); skip, or fail under FSJAX_REQUIRE_ASSETS=1."""
    path = SHARED_DIR.joinpath(*relative)
    if path.exists():
        return path
    message = f"needs {path} (the project's ../shared folder)"
    if os.environ.get("FSJAX_REQUIRE_ASSETS") == "1":
        pytest.fail(message + " and FSJAX_REQUIRE_ASSETS=1 is set")
    pytest.skip(message)


@pytest.fixture
def shared_dir() -> Path:
    return require_shared()


@pytest.fixture
def camvid_dir() -> Path:
    return require_shared("data", "camvid")


@pytest.fixture
def assets_dir() -> Path:
    return require_shared("assets")
