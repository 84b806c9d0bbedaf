"""Shared test fixtures and settings."""
from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
SHARED_DATA = SHARED / "data"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data (third-party evaluation data); tests that need it skip without it."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is not present")
    return SHARED_DATA


@pytest.fixture(scope="session")
def station_captures(tmp_path_factory) -> Path:
    """Three synthetic captures at half the DSLR resolution (one station), for whole-station tests."""
    from avatarbooth.cli import main

    out = tmp_path_factory.mktemp("station_caps")
    assert main(["synth", "--out", str(out), "--count", "3", "--seed", "5", "--scale", "0.5", "--same-station"]) == 0
    return out


@pytest.fixture(scope="session")
def template_rig():
    """The template rig from assets/rig (paper §4), loaded once for the whole session: the rig every
    stage runs on, so tests check the algorithms on the shapes the station uses."""
    from avatarbooth.rig import load_rig

    return load_rig()


@pytest.fixture(scope="session")
def depth_camera():
    """The station's reference depth camera (DESIGN.md "The station": 512×424, 1.9 m from the mark)."""
    from avatarbooth.nodes.body_fitter.render import default_depth_camera

    return default_depth_camera()


@pytest.fixture(scope="session")
def body_ratios(template_rig, depth_camera):
    """The template rig's torso-width ratios a_0, a_m in that camera (§5.3.1 Eq. 4), measured once."""
    from avatarbooth.nodes.body_fitter.ratios import rig_body_ratios

    return rig_body_ratios(template_rig, depth_camera)
