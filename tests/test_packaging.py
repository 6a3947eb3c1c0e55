"""pyproject.toml is read by the build backend without a warning, so `make setup` prints none of ours."""

from __future__ import annotations

import warnings
from pathlib import Path

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def test_pyproject_license_is_an_spdx_expression_read_without_warnings():
    """setuptools >= 77 reads ``license = "Apache-2.0"`` (PEP 639) and deprecates the old ``{text = ...}`` table,
    which it warned about twice per install; build-system.requires must ask for a setuptools that reads it."""
    import setuptools
    from setuptools.config.pyprojecttoml import apply_configuration, read_configuration
    from setuptools.dist import Distribution

    assert int(setuptools.__version__.split(".")[0]) >= 77, f"this environment's setuptools {setuptools.__version__}"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a deprecation warning fails the test
        cfg = read_configuration(PYPROJECT, expand=False)
        dist = apply_configuration(Distribution(), PYPROJECT)
    assert "setuptools>=77" in cfg["build-system"]["requires"]
    assert dist.metadata.license_expression == "Apache-2.0"
