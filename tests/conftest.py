"""Shared fixtures. The curated CMU clips live outside the repo (../shared/mocap/cmu_bvh);
HVC_MOCAP_DIR overrides the location."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

import hvc_core  # noqa: F401  (GL backend before mujoco)

REPO = Path(__file__).resolve().parents[1]
MOCAP_DIR = Path(os.environ.get("HVC_MOCAP_DIR", REPO.parent / "shared" / "mocap" / "cmu_bvh"))


def mocap_files() -> list[Path]:
    return sorted(MOCAP_DIR.glob("*.bvh"))


@pytest.fixture(scope="session")
def mocap_dir() -> Path:
    if not mocap_files():
        pytest.skip(f"CMU BVH clips not found in {MOCAP_DIR}")
    return MOCAP_DIR


@pytest.fixture(scope="session")
def importer():
    from hvc_core.mocap.importer import ClipImporter
    return ClipImporter()


@pytest.fixture(scope="session")
def shipped_library():
    from hvc_core.mocap.clip_library import load_library
    return load_library()
