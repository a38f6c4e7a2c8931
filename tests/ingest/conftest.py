"""Fixtures of the ingest tests: the hand-built minimal dataroot (once per session) and corruptible copies."""
from __future__ import annotations

import shutil

import pytest
from minimal_dataroot import MinimalDataroot, write_minimal_dataroot


@pytest.fixture(scope="session")
def minimal_root(tmp_path_factory) -> MinimalDataroot:
    """Read-only: tests that modify files use ``minimal_copy``."""
    return write_minimal_dataroot(str(tmp_path_factory.mktemp("minimal") / "dataroot"))


@pytest.fixture
def minimal_copy(minimal_root, tmp_path) -> MinimalDataroot:
    """A private copy of the minimal dataroot, free to corrupt."""
    root = str(tmp_path / "dataroot")
    shutil.copytree(minimal_root.root, root)
    return MinimalDataroot(root=root, version=minimal_root.version, occ3d_dir=f"{root}/gts", scene_names=list(minimal_root.scene_names))
