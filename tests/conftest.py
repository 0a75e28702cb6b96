import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from tools.pkg import load_package  # noqa: E402

load_package()

SHARED_DATA = Path(os.environ.get("EMC_SHARED_DATA", ROOT.parent / "shared" / "data"))


def shared_data(*parts) -> Path:
    """Path under ../shared/data, or skip the test with a reason when it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real capture data not found at {p} (it lives outside the repository, "
                    "in ../shared/data; set EMC_SHARED_DATA to point elsewhere)")
    return p
