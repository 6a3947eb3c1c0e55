"""Fixtures of the export tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from clon.cli import main


@pytest.fixture(scope="session")
def cube_set(tmp_path_factory):
    """An onboarded one-object set: the wheel's 2 m cube, read as cm (20 mm)."""
    import pybullet_data

    out = tmp_path_factory.mktemp("cube_set") / "objects"
    cube = Path(pybullet_data.getDataPath()) / "cube.obj"
    assert main(["onboard", str(cube), "--units", "cm", "--names", "cube", "--out", str(out), "--no-previews"]) == 0
    return out
