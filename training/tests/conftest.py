from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SHARED = ROOT.parent / "shared" / "data" / "ngsim-real"


@pytest.fixture
def root() -> Path:
    return ROOT


@pytest.fixture
def shared() -> Path:
    # the real fragments sit beside every checkout and in CI: their absence is a broken set-up, not a
    # reason to pass silently
    if not SHARED.exists():
        pytest.fail(f"{SHARED} is missing: the real NGSIM fragments are needed (see DEVELOPERS.md)")
    return SHARED
