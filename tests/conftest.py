"""Session-wide fixtures. Helpers that tests import live in support.py."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from mirrorlimb.robots import Robot, load_robot


@pytest.fixture(scope="session", autouse=True)
def _private_data_dir(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """Certificates and latest-frame files go to a throwaway directory, not the user's."""
    path = tmp_path_factory.mktemp("mirrorlimb-data")
    old = os.environ.get("MIRRORLIMB_DATA_DIR")
    os.environ["MIRRORLIMB_DATA_DIR"] = str(path)
    yield path
    if old is None:
        os.environ.pop("MIRRORLIMB_DATA_DIR", None)
    else:
        os.environ["MIRRORLIMB_DATA_DIR"] = old


@pytest.fixture(scope="session")
def g1() -> Robot:
    """The g1_dex robot, loaded once per session (modules may shadow it with their own)."""
    return load_robot("g1_dex")
