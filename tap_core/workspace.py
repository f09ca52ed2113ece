"""The workspace: a folder the app and CLI write into (default ./workspace,
`TAP_WORKSPACE` selects another), seeded from fixtures/ on first use so that
nothing written lands in fixtures/."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from tap_core.errors import TapError

REPO_ROOT = Path(__file__).resolve().parents[1]
FIXTURES = REPO_ROOT / "fixtures"


def workspace_dir() -> Path:
    """The workspace folder, created and seeded from fixtures/ on first use."""
    root = Path(os.environ.get("TAP_WORKSPACE", REPO_ROOT / "workspace")).resolve()
    marker = root / ".seeded"
    if not marker.exists():
        root.mkdir(parents=True, exist_ok=True)
        if FIXTURES.is_dir():
            for item in FIXTURES.iterdir():
                _seed(item, root / item.name)
        marker.write_text("seeded from fixtures/\n")
    return root


def _seed(item: Path, target: Path) -> None:
    """Copy one fixture to `target` unless it is there, safe against a second seeder
    (another process, or a thread on another workspace call) at the same moment: the copy
    is staged beside it and moved into place in one step that refuses an existing target."""
    if target.exists():
        return
    staging = Path(tempfile.mkdtemp(prefix=f".seeding-{item.name}-", dir=target.parent))
    try:
        copy = staging / item.name
        if item.is_dir():
            shutil.copytree(item, copy)
            move = os.rename  # refuses a non-empty target directory
        else:
            shutil.copy2(item, copy)
            move = os.link  # refuses any existing target
        try:
            move(copy, target)
        except OSError:
            if not target.exists():
                raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def resolve_in_workspace(user_path: str | os.PathLike, root: Path | None = None) -> Path:
    """Resolve a path typed by a user inside the workspace; refuse anything outside it."""
    root = (root or workspace_dir()).resolve()
    path = Path(user_path)
    path = (path if path.is_absolute() else root / path).resolve()
    if path != root and root not in path.parents:
        raise TapError(f"path {str(user_path)!r} lies outside the workspace {root}")
    return path


def default_db_url(root: Path | None = None) -> str:
    """SQLAlchemy URL of the workspace's results / label store."""
    return f"sqlite:///{(root or workspace_dir()) / 'results.db'}"
