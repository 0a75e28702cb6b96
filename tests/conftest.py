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


@pytest.fixture
def folding_projection(monkeypatch):
    """Make the remesher's last projection onto the hull push vertex 0 through the far side of
    the surface, as a fold at a sharp concave crease would (much more): its fan of faces then
    crosses the mesh. Yields the unpatched projection."""
    from elastic_mesh_capture.core import remesh

    real = remesh._Surface.project

    def project(self, P, k=None):
        Q = real(self, P, k)
        if k is None:                                   # the last iteration's projection
            c = Q.mean(0)
            Q[0] = c - 1.3 * (Q[0] - c)
        return Q

    monkeypatch.setattr(remesh._Surface, "project", project)
    yield real
