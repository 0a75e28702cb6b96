"""samples/render_capture.py: an interrupted render resumes and keeps its finished views."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("bpy")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "samples"))
import render_capture as rc  # noqa: E402


def _tiny_spec():
    spec = rc.PRESETS["sample"]("small")
    cams = []
    for c in list(spec.rig)[:2]:                 # two cameras at 1/8 of the size
        K = c.K.copy()
        K[:2] /= 8.0
        cams.append(c.with_(width=40, height=30, K=K))
    from elastic_mesh_capture.core.capture import Rig

    spec.rig = Rig(cams, source="test")
    spec.vertices, spec.frames = spec.vertices[:2], spec.frames[:2]
    spec.samples = 1
    return spec


def test_interrupted_render_resumes_with_the_views_it_finished(tmp_path, monkeypatch):
    out = tmp_path / "cap"
    calls = []
    real = rc._save_render

    def save_then_stop(*a):
        if len(calls) == 3:
            raise KeyboardInterrupt("stopped by the test")
        calls.append(a[1])
        real(*a)

    monkeypatch.setattr(rc, "_save_render", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        rc.render_spec(_tiny_spec(), out, name="sample", size="small", log=lambda *a: None)
    assert not (out / "render.json").exists() and (out / "render.partial.json").exists()
    done = {p: p.stat().st_mtime_ns for p in calls}
    assert len(done) == 3 and not list(out.rglob("*.part.png"))

    monkeypatch.setattr(rc, "_save_render", real)
    info = rc.render_spec(_tiny_spec(), out, name="sample", size="small", log=lambda *a: None)
    assert info["resumed_views"] == 3
    assert {p: p.stat().st_mtime_ns for p in calls} == done, "finished views were rendered again"
    assert len(list((out / "images").rglob("*.png"))) == len(list((out / "masks").rglob("*.png"))) == 4
    assert not (out / "render.partial.json").exists()
    assert json.loads((out / "render.json").read_text())["resumed_views"] == 3

    # a different spec (more samples) starts over instead of mixing renders
    spec = _tiny_spec()
    spec.samples = 2
    (out / "render.partial.json").write_text(json.dumps({"signature": "something else"}))
    info = rc.render_spec(spec, out, name="sample", size="small", log=lambda *a: None)
    assert info["resumed_views"] == 0


def test_a_render_in_progress_elsewhere_is_recognised(tmp_path):
    import os
    import subprocess
    import time

    out = tmp_path / "cap"
    (out / "images" / "c0").mkdir(parents=True)
    assert not rc.render_in_progress(out)                     # nothing started
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        (out / "render.partial.json").write_text(json.dumps({"pid": other.pid, "host": rc._host()}))
        assert rc.render_in_progress(out)
    finally:
        other.kill()
        other.wait()
    assert not rc.render_in_progress(out)                     # that process is gone
    # written without a pid: judged by whether the views are still being written
    (out / "render.partial.json").write_text(json.dumps({"signature": "x"}))
    png = out / "images" / "c0" / "0000.png"
    png.write_bytes(b"")
    assert rc.render_in_progress(out)
    old = time.time() - 3600
    os.utime(png, (old, old))
    os.utime(out / "render.partial.json", (old, old))
    assert not rc.render_in_progress(out)
