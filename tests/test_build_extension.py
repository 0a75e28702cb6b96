"""The installable extension zip: contents, Blender's validation, and a real install into bpy.

Builds the zip with tools/build_extension.py (wheels come from .cache/wheels/, downloaded with
pip on first use, so a cold cache needs the network), then installs it into the bpy module in a
subprocess whose Blender user folders are redirected to a temporary directory and whose
``sys.path`` hides the venv's own SciPy and OpenCV: the operator can only import them from the
wheels Blender unpacked from the zip.
"""
from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from tools import build_extension as be  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.blender]

PINS = be.read_pins(ROOT / "requirements.txt")
PKG_ID = "elastic_mesh_capture"
#: What the subprocess must not see from the venv (so it has to use the bundled wheels).
HIDDEN = re.compile(r"^(scipy|cv2|opencv_python_headless)([-.].*)?$")


@pytest.fixture(scope="module")
def built_zip(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    zips = be.build(out, log=lambda *a: None)
    assert len(zips) == 1 and zips[0].is_file()
    yield zips[0]
    zips[0].unlink()  # ~340 MB; pytest keeps its last temp folders around


def test_read_pins_requires_exact_pins(tmp_path):
    req = tmp_path / "requirements.txt"
    req.write_text("scipy>=1.13\nopencv-python-headless==4.11.0.86  # comment\n")
    with pytest.raises(be.BuildError, match="scipy must be pinned exactly"):
        be.read_pins(req, ("scipy", "opencv-python-headless"))
    req.write_text("scipy==1.13.1\nopencv_python_headless == 4.11.0.86\n")
    names = ("scipy", "opencv-python-headless")
    assert be.read_pins(req, names) == {"scipy": "1.13.1", "opencv-python-headless": "4.11.0.86"}
    with pytest.raises(be.BuildError, match="threadpoolctl .*not listed"):
        be.read_pins(req, names + ("threadpoolctl",))


def test_wheel_platforms_maps_tags_to_blender_platforms():
    assert be.wheel_platforms(
        "scipy-1.13.1-cp311-cp311-manylinux_2_17_x86_64.manylinux2014_x86_64.whl") == {"linux-x64"}
    assert be.wheel_platforms("opencv_python_headless-4.11.0.86-cp37-abi3-win_amd64.whl") == {"windows-x64"}
    assert be.wheel_platforms("x-1-cp311-cp311-macosx_12_0_arm64.whl") == {"macos-arm64"}
    assert be.wheel_platforms("x-1-cp311-cp311-macosx_10_9_universal2.whl") == {"macos-x64", "macos-arm64"}
    assert be.wheel_platforms("x-1-cp311-cp311-manylinux_2_17_aarch64.whl") == {"linux-arm64"}


def test_manifest_with_wheels_fills_lists_only_in_the_copy():
    text = (ROOT / "blender_manifest.toml").read_text()
    assert tomllib.loads(text)["wheels"] == [], "the repository's manifest must keep wheels = []"
    out = tomllib.loads(be.manifest_with_wheels(text, ["a-1-py3-none-any.whl"], ["linux-x64"]))
    assert out["wheels"] == ["./wheels/a-1-py3-none-any.whl"]
    assert out["platforms"] == ["linux-x64"]
    assert out["id"] == PKG_ID
    with pytest.raises(be.BuildError, match="wheels"):
        be.manifest_with_wheels("id = 'x'\n", [], [])


def test_never_bundles_numpy(tmp_path):
    with pytest.raises(be.BuildError, match="numpy must not be bundled"):
        be.fetch_wheels({"numpy": "1.26.4"}, ["linux-x64"], tmp_path)


def test_missing_wheel_fails_naming_package_and_platform(tmp_path):
    # No such release: pip (network) finds nothing, and the error says what was looked for.
    with pytest.raises(be.BuildError, match=r"no binary wheel of scipy==1\.13\.99 for linux-x64"):
        be.fetch_wheels({"scipy": "1.13.99"}, ["linux-x64"], tmp_path, log=lambda *a: None)
    assert not list(tmp_path.rglob("*.whl"))


def test_zip_bundles_scipy_and_opencv_for_every_platform_and_no_numpy(built_zip):
    with zipfile.ZipFile(built_zip) as zf:
        names = zf.namelist()
        manifest = tomllib.loads(zf.read("blender_manifest.toml").decode())
    wheels = sorted(n for n in names if n.endswith(".whl"))
    assert all(n.startswith("wheels/") for n in wheels)
    expected = 0
    for dist, version in PINS.items():
        prefix = f"wheels/{dist.replace('-', '_')}-{version}-"
        ours = [n for n in wheels if n.startswith(prefix)]
        for platform in be.PLATFORMS:
            hits = [n for n in ours if {platform, "any"} & be.wheel_platforms(n)]
            assert len(hits) == 1, f"{dist}=={version} for {platform}: {hits} in {wheels}"
        expected += 1 if any("any" in be.wheel_platforms(n) for n in ours) else len(be.PLATFORMS)
    assert len(wheels) == expected, "one wheel per platform, one for a pure-Python distribution"
    assert not [n for n in names if re.search(r"(^|/)numpy", n)], "numpy must not be bundled"
    assert sorted(manifest["wheels"]) == sorted("./" + n for n in wheels)
    assert manifest["platforms"] == list(be.PLATFORMS)
    assert manifest["id"] == PKG_ID
    # The package, and nothing of the development tree.
    assert "__init__.py" in names and "core/capture.py" in names and "addon/__init__.py" in names
    for top in ("tests/", "tools/", "samples/", "docs/", ".ci/", ".venv/", ".cache/", ".git/"):
        assert not [n for n in names if n.startswith(top)], f"{top} must not be in the zip"
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]


def test_zip_passes_blender_ext_validate(built_zip):
    proc = be.run_blender_ext("validate", str(built_zip), check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr


_INSTALL_SCRIPT = r"""
import importlib.util, json, sys
sys.path.insert(0, {site!r})
# The venv's SciPy/OpenCV are hidden: after installing, they can only come from the zip's wheels.
before = {{m: importlib.util.find_spec(m) is not None for m in ("scipy", "cv2")}}
import bpy
result = {{"before": before,
          "user_extensions": bpy.utils.user_resource('EXTENSIONS'),
          "user_config": bpy.utils.user_resource('CONFIG')}}
result["install"] = sorted(bpy.ops.extensions.package_install_files(
    filepath={zip!r}, repo="user_default", enable_on_install=True))
result["enabled"] = sorted(a.module for a in bpy.context.preferences.addons)
result["about"] = sorted(bpy.ops.emc.about())
about = sys.modules["bl_ext.user_default.{pkg}.addon.operators.about"]
result["deps"] = about.dependency_report()
result["version"] = about.extension_version()
print("RESULT " + json.dumps(result))
"""


def _masked_site_packages(dest: Path) -> Path:
    """A folder of symlinks to the venv's site-packages minus SciPy and OpenCV."""
    spec = importlib.util.find_spec("bpy")
    site = Path(spec.origin).resolve().parent.parent
    dest.mkdir()
    for entry in site.iterdir():
        if not HIDDEN.match(entry.name) and not entry.name.endswith(".pth"):
            (dest / entry.name).symlink_to(entry, target_is_directory=entry.is_dir())
    return dest


def test_zip_installs_into_blender_and_uses_the_bundled_wheels(built_zip, tmp_path):
    user = tmp_path / "blender-user"
    site = _masked_site_packages(tmp_path / "site-packages")
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("BLENDER_USER_", "BLENDER_SYSTEM_", "PYTHONPATH"))}
    env["BLENDER_USER_RESOURCES"] = str(user)  # config, scripts, extensions: never the developer's
    script = _INSTALL_SCRIPT.format(site=str(site), zip=str(built_zip), pkg=PKG_ID)
    # -S: no site module, so the venv's site-packages are not on sys.path (only the masked copy).
    proc = subprocess.run([sys.executable, "-S", "-c", script], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    r = json.loads(lines[-1][len("RESULT "):])

    assert r["before"] == {"scipy": False, "cv2": False}, "the venv's scipy/cv2 leaked into the test"
    assert Path(r["user_extensions"]).is_relative_to(user)
    assert Path(r["user_config"]).is_relative_to(user)
    assert r["install"] == ["FINISHED"]
    assert f"bl_ext.user_default.{PKG_ID}" in r["enabled"]
    assert (user / "extensions" / "user_default" / PKG_ID / "__init__.py").is_file()
    assert r["about"] == ["FINISHED"]
    assert r["version"] == tomllib.loads((ROOT / "blender_manifest.toml").read_text())["version"]

    local = (user / "extensions" / ".local").resolve()
    deps = r["deps"]
    assert deps["scipy"]["version"] == PINS["scipy"]
    assert deps["cv2"]["version"] == ".".join(PINS["opencv-python-headless"].split(".")[:3])
    for mod in ("scipy", "cv2"):
        assert Path(deps[mod]["file"]).resolve().is_relative_to(local), deps[mod]
    # NumPy is Blender's own (here: the venv's, which stands in for Blender's bundled 1.26).
    assert deps["numpy"]["version"].startswith("1.26.")
    assert not Path(deps["numpy"]["file"]).resolve().is_relative_to(local)
    assert "Info: Elastic Mesh Capture" in proc.stdout + proc.stderr
