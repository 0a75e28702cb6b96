"""Build the installable extension ``.zip`` (``./emc build``).

The zip bundles the wheels of the dependencies that Blender does not ship (SciPy and OpenCV,
and the pure-Python threadpoolctl once for all; never NumPy, which Blender 4.2-5.0 bundle as
1.26.x) for every supported platform, so
that Blender installs the right ones into its extensions' site-packages on install.

Steps:

1. read the exact pins of :data:`BUNDLED` from ``requirements.txt``;
2. ``pip download`` each pin for each Blender platform (CPython 3.11 ABI, binary only, no
   dependencies) into ``.cache/wheels/<platform>/`` (gitignored). A wheel already in the cache
   is reused without touching the network;
3. copy the package (root ``__init__.py``, ``blender_manifest.toml``, ``core/``, ``addon/``)
   and the wheels into a staging folder under ``build/``, writing ``wheels = [...]`` and
   ``platforms = [...]`` into the *staged* manifest only (the repository's manifest keeps
   ``wheels = []`` so that a developer's checkout is never tied to downloaded files);
4. validate and build with Blender's own ``blender_ext.py`` (shipped in the ``bpy`` module),
   then validate the zip it wrote.

Usage::

    ./emc build [--out DIR] [--platforms linux-x64 windows-x64 ...] [--split] [--refresh]
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CACHE_DIR = ROOT / ".cache" / "wheels"
DIST_DIR = ROOT / "dist"
BUILD_DIR = ROOT / "build"

#: Distributions bundled as wheels (their exact pins are read from requirements.txt).
BUNDLED = ("scipy", "opencv-python-headless", "threadpoolctl")
#: Never bundled: Blender ships it, and a second copy would shadow Blender's own.
NEVER_BUNDLED = ("numpy",)

#: Blender's Python (4.2 - 5.0) as pip's target interpreter.
PYTHON_VERSION = "3.11"
ABI = "cp311"

#: pip ``--platform`` tags tried per Blender platform, most preferred first. pip ranks the
#: tags in the order given, so the oldest OS release comes first: the chosen wheel is then the
#: one that runs on the widest range of systems (e.g. SciPy 1.13.1's ``macosx_10_9_x86_64``
#: rather than its Accelerate build ``macosx_12_0_x86_64``). Blender 4.2+ itself needs
#: glibc 2.28 on Linux and macOS 11.2, so nothing newer than what Blender needs is excluded;
#: tags up to macOS 15 are accepted because OpenCV 4.11.0.86 only publishes ``macosx_13_0``
#: wheels (the zip then needs macOS 13 on Mac; the build prints that).
PLATFORM_TAGS: dict[str, tuple[str, ...]] = {
    "linux-x64": ("manylinux2014_x86_64", "manylinux_2_28_x86_64"),
    "windows-x64": ("win_amd64",),
    "macos-arm64": tuple(f"macosx_{v}_arm64" for v in ("11_0", "12_0", "13_0", "14_0", "15_0")),
    "macos-x64": tuple(f"macosx_{v}_x86_64" for v in (
        "10_9", "10_10", "10_11", "10_12", "10_13", "10_14", "10_15",
        "11_0", "12_0", "13_0", "14_0", "15_0")),
}
PLATFORMS = tuple(PLATFORM_TAGS)


class BuildError(RuntimeError):
    """The extension could not be built; the message says which step and why."""


@dataclass(frozen=True)
class Wheel:
    """A bundled wheel: distribution, version, target Blender platform and cached file."""

    name: str
    version: str
    platform: str
    path: Path


# --------------------------------------------------------------------------- pins and tags

def read_pins(requirements: Path, names=BUNDLED) -> dict[str, str]:
    """Exact versions of ``names`` pinned in a requirements file.

    Parameters
    ----------
    requirements : Path
        A pip requirements file with ``name==version`` lines.
    names : sequence of str
        Distribution names to look up (compared after PEP 503 normalisation).

    Returns
    -------
    dict of str to str
        ``{name: version}`` for each of ``names``.

    Raises
    ------
    BuildError
        If a name is missing or not pinned with ``==``.
    """
    found: dict[str, str] = {}
    specs: dict[str, str] = {}
    for lineno, raw in enumerate(requirements.read_text().splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        m = re.match(r"^([A-Za-z0-9][A-Za-z0-9._-]*)\s*(.*)$", line)
        if not m:
            continue
        key = _normalise(m.group(1))
        specs[key] = f"{requirements}:{lineno}: {raw.strip()}"
        pin = re.fullmatch(r"==\s*([A-Za-z0-9.+!-]+)", m.group(2).split(";", 1)[0].strip())
        if pin:
            found[key] = pin.group(1)
    out = {}
    for name in names:
        key = _normalise(name)
        if key not in found:
            where = specs.get(key)
            raise BuildError(
                f"{requirements}: {name} must be pinned exactly (name==version) to be bundled"
                + (f"; found {where!r}" if where else "; it is not listed"))
        out[name] = found[key]
    return out


def wheel_platforms(filename: str) -> set[str]:
    """Blender platforms a wheel file name targets.

    Parameters
    ----------
    filename : str
        Wheel file name ``{dist}-{version}(-{build})?-{python}-{abi}-{platform}.whl``; the
        platform part may be a compressed tag set (``manylinux_2_17_x86_64.manylinux2014_x86_64``).

    Returns
    -------
    set of str
        Subset of ``{"linux-x64", "linux-arm64", "windows-x64", "macos-x64", "macos-arm64"}``;
        ``{"any"}`` for pure wheels; empty for platforms Blender does not run on.
    """
    parts = Path(filename).name[:-len(".whl")].split("-")
    if len(parts) not in (5, 6):
        raise BuildError(f"{filename}: not a wheel file name (dist-version-python-abi-platform.whl)")
    out: set[str] = set()
    for tag in parts[-1].split("."):
        if tag == "any":
            out.add("any")
        elif tag in ("win_amd64",):
            out.add("windows-x64")
        elif tag in ("win_arm64",):
            out.add("windows-arm64")
        elif re.fullmatch(r"(many|musl)?linux(1|2010|2014|_\d+_\d+)?_x86_64", tag):
            out.add("linux-x64")
        elif re.fullmatch(r"(many|musl)?linux(1|2010|2014|_\d+_\d+)?_aarch64", tag):
            out.add("linux-arm64")
        elif m := re.fullmatch(r"macosx_\d+_\d+_(x86_64|arm64|universal2)", tag):
            arch = m.group(1)
            if arch in ("x86_64", "universal2"):
                out.add("macos-x64")
            if arch in ("arm64", "universal2"):
                out.add("macos-arm64")
    return out


def _normalise(name: str) -> str:
    """PEP 503 name as used in wheel file names (``opencv-python-headless`` -> ``opencv_python_headless``)."""
    return re.sub(r"[-_.]+", "_", name).lower()


def _macos_min(filename: str) -> tuple[int, int] | None:
    """Oldest macOS release a wheel accepts (from its tags), or None if not a macOS wheel."""
    versions = [(int(a), int(b)) for a, b in re.findall(r"macosx_(\d+)_(\d+)_", filename)]
    return min(versions) if versions else None


# --------------------------------------------------------------------------- download

def fetch_wheels(pins: dict[str, str], platforms=PLATFORMS, cache_dir: Path = CACHE_DIR,
                 *, refresh: bool = False, log=print) -> list[Wheel]:
    """Make sure the wheel of every pin for every platform is in the cache.

    Parameters
    ----------
    pins : dict of str to str
        ``{distribution: version}`` to bundle (see :func:`read_pins`).
    platforms : sequence of str
        Blender platforms, keys of :data:`PLATFORM_TAGS`.
    cache_dir : Path
        Cache root; wheels go to ``cache_dir/<platform>/``.
    refresh : bool
        Download again even if a cached wheel exists.
    log : callable
        Progress messages.

    Returns
    -------
    list of Wheel
        One per (pin, platform), in ``pins`` then ``platforms`` order.

    Raises
    ------
    BuildError
        If a distribution in :data:`NEVER_BUNDLED` is requested, a platform is unknown, or pip
        finds no binary wheel of the pinned version for a platform.
    """
    for name in pins:
        if _normalise(name) in {_normalise(n) for n in NEVER_BUNDLED}:
            raise BuildError(f"{name} must not be bundled: Blender ships its own copy")
    unknown = [p for p in platforms if p not in PLATFORM_TAGS]
    if unknown:
        raise BuildError(f"unknown platform(s) {unknown}; choose from {list(PLATFORMS)}")
    wheels = []
    for name, version in pins.items():
        for platform in platforms:
            wheels.append(_fetch_one(name, version, platform, cache_dir / platform, refresh, log))
    return wheels


def _cached(name: str, version: str, platform: str, folder: Path) -> list[Path]:
    """Cached wheels of ``name==version`` in ``folder`` that target ``platform``."""
    if not folder.is_dir():
        return []
    pattern = f"{_normalise(name)}-{version}-*.whl"
    hits = [p for p in folder.glob(pattern)
            if platform in wheel_platforms(p.name) or "any" in wheel_platforms(p.name)]
    return sorted(hits, key=lambda p: (_macos_min(p.name) or (0, 0), p.name))


def _fetch_one(name, version, platform, folder: Path, refresh: bool, log) -> Wheel:
    """One wheel from the cache, downloading it with pip when missing (or ``refresh``)."""
    hits = [] if refresh else _cached(name, version, platform, folder)
    if hits:
        return Wheel(name, version, platform, hits[0])
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder, prefix=".download-") as tmp:
        cmd = [sys.executable, "-m", "pip", "download", "--disable-pip-version-check",
               "--quiet", "--only-binary=:all:", "--no-deps",
               "--python-version", PYTHON_VERSION, "--implementation", "cp", "--abi", ABI]
        for tag in PLATFORM_TAGS[platform]:
            cmd += ["--platform", tag]
        cmd += ["--dest", tmp, f"{name}=={version}"]
        log(f"downloading {name}=={version} for {platform} ...")
        proc = subprocess.run(cmd, capture_output=True, text=True)
        got = [p for p in Path(tmp).glob("*.whl")]
        if proc.returncode != 0 or len(got) != 1:
            detail = (proc.stderr or proc.stdout).strip().splitlines()
            raise BuildError(
                f"no binary wheel of {name}=={version} for {platform} (CPython {PYTHON_VERSION}, "
                f"platform tags {', '.join(PLATFORM_TAGS[platform])}): "
                + (detail[-1] if detail else f"pip wrote {len(got)} files"))
        if platform not in wheel_platforms(got[0].name) and "any" not in wheel_platforms(got[0].name):
            raise BuildError(f"pip returned {got[0].name} for {platform}, which does not target it")
        dest = folder / got[0].name
        os.replace(got[0], dest)
    return Wheel(name, version, platform, dest)


# --------------------------------------------------------------------------- staging

#: What the extension consists of (relative to the repository root). Everything else (tests,
#: samples, tools, docs, caches) stays out; the manifest's [build] excludes are applied on top.
PACKAGE_FILES = ("__init__.py", "blender_manifest.toml")
PACKAGE_DIRS = ("core", "addon")
_IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache", ".DS_Store")


def manifest_with_wheels(text: str, wheel_files, platforms) -> str:
    """Manifest text with its ``wheels`` and ``platforms`` lists set.

    Parameters
    ----------
    text : str
        ``blender_manifest.toml`` contents with a top-level ``wheels = [...]`` assignment.
    wheel_files : sequence of str
        Wheel file names; listed as ``./wheels/<file>``.
    platforms : sequence of str
        Blender platforms the package supports.

    Returns
    -------
    str
        The edited manifest (``platforms`` is replaced if present, else added after ``wheels``).
    """
    wheel_re = re.compile(r"^wheels\s*=\s*\[[^\]]*\]", re.MULTILINE)
    if not wheel_re.search(text):
        raise BuildError("blender_manifest.toml: no top-level 'wheels = [...]' line to fill in")
    items = "".join(f'  "./wheels/{name}",\n' for name in wheel_files)
    text = wheel_re.sub(lambda _: f"wheels = [\n{items}]", text, count=1)
    plat_line = "platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]"
    plat_re = re.compile(r"^platforms\s*=\s*\[[^\]]*\]", re.MULTILINE)
    if plat_re.search(text):
        text = plat_re.sub(lambda _: plat_line, text, count=1)
    else:
        text = wheel_re.sub(lambda m: m.group(0) + "\n" + plat_line, text, count=1)
    return text


def stage_extension(staging: Path, wheels, platforms, root: Path = ROOT) -> Path:
    """Copy the package and its wheels to ``staging`` with the wheels listed in its manifest.

    Parameters
    ----------
    staging : Path
        Empty or missing folder to fill.
    wheels : sequence of Wheel
        Wheels to bundle (hard-linked from the cache when possible).
    platforms : sequence of str
        Written to the staged manifest's ``platforms``.
    root : Path
        Repository root.

    Returns
    -------
    Path
        ``staging``.
    """
    staging.mkdir(parents=True, exist_ok=True)
    for rel in PACKAGE_FILES:
        if not (root / rel).is_file():
            raise BuildError(f"{root / rel}: missing; it is part of the extension package")
        shutil.copy2(root / rel, staging / rel)
    for rel in PACKAGE_DIRS:
        if not (root / rel).is_dir():
            raise BuildError(f"{root / rel}: missing; it is part of the extension package")
        shutil.copytree(root / rel, staging / rel, ignore=_IGNORE)
    (staging / "wheels").mkdir()
    names = []
    for w in wheels:
        dest = staging / "wheels" / w.path.name
        if dest.exists():  # e.g. a universal2 wheel serving two platforms
            continue
        try:
            os.link(w.path, dest)
        except OSError:
            shutil.copy2(w.path, dest)
        names.append(w.path.name)
    manifest = staging / "blender_manifest.toml"
    manifest.write_text(manifest_with_wheels(manifest.read_text(), names, platforms))
    data = tomllib.loads(manifest.read_text())
    if sorted(data.get("wheels", [])) != sorted(f"./wheels/{n}" for n in names) \
            or list(data.get("platforms", [])) != list(platforms):
        raise BuildError(f"{manifest}: editing wheels/platforms produced an unexpected manifest")
    return staging


# --------------------------------------------------------------------------- blender_ext

def blender_ext_path() -> Path:
    """Path of Blender's ``blender_ext.py`` inside the installed ``bpy`` module (not imported)."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise BuildError("the bpy module is not installed in this Python; run ./emc once to set up .venv")
    bpy_dir = Path(list(spec.submodule_search_locations)[0])
    hits = sorted(bpy_dir.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not hits:
        raise BuildError(f"{bpy_dir}: no */scripts/addons_core/bl_pkg/cli/blender_ext.py in bpy")
    return hits[-1]


def run_blender_ext(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Run ``blender_ext.py ARGS`` with this Python; raise :class:`BuildError` on failure if ``check``."""
    cmd = [sys.executable, str(blender_ext_path()), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if check and proc.returncode != 0:
        raise BuildError(f"blender_ext {args[0]} failed (exit {proc.returncode}):\n"
                         + (proc.stdout + proc.stderr).strip())
    return proc


def validate(path: Path, what: str | None = None) -> str:
    """Validate a package folder or zip with ``blender_ext.py validate``; return its output.

    ``what`` names the thing validated in the error message (default: ``path``).
    """
    proc = run_blender_ext("validate", str(path), check=False)
    if proc.returncode != 0:
        raise BuildError(f"{what or path} is not a valid Blender extension "
                         f"(blender_ext validate, exit {proc.returncode}):\n"
                         + (proc.stdout + proc.stderr).strip())
    return proc.stdout.strip()


# --------------------------------------------------------------------------- build

def build(out_dir: Path = DIST_DIR, platforms=PLATFORMS, *, split: bool = False,
          refresh: bool = False, root: Path = ROOT, cache_dir: Path = CACHE_DIR,
          log=print) -> list[Path]:
    """Build the extension zip(s).

    Parameters
    ----------
    out_dir : Path
        Where the zip(s) go (created).
    platforms : sequence of str
        Blender platforms to bundle wheels for (default all of :data:`PLATFORMS`).
    split : bool
        One zip per platform (``blender_ext build --split-platforms``) instead of one for all.
    refresh : bool
        Re-download cached wheels.
    root, cache_dir : Path
        Repository root and wheel cache.
    log : callable
        Progress messages.

    Returns
    -------
    list of Path
        The zip file(s) written, each already validated.
    """
    platforms = list(dict.fromkeys(platforms))
    pins = read_pins(root / "requirements.txt")
    wheels = fetch_wheels(pins, platforms, cache_dir, refresh=refresh, log=log)
    for w in wheels:
        log(f"  {w.platform:12s} {w.path.name}")
    macs = [(_macos_min(w.path.name), w.path.name) for w in wheels
            if w.platform.startswith("macos") and _macos_min(w.path.name) is not None]
    if macs:
        need, which = max(macs)
        log(f"note: on macOS the zip needs macOS >= {need[0]}.{need[1]} (because of {which})")

    manifest = tomllib.loads((root / "blender_manifest.toml").read_text())
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    BUILD_DIR.mkdir(exist_ok=True)
    staging_root = Path(tempfile.mkdtemp(prefix="extension-", dir=BUILD_DIR))
    try:
        staging = stage_extension(staging_root / manifest["id"], wheels, platforms, root)
        validate(staging, f"{root / 'blender_manifest.toml'} (with the wheels and platforms filled in)")
        if split:
            before = set(out_dir.glob("*.zip"))
            run_blender_ext("build", "--source-dir", str(staging), "--output-dir", str(out_dir),
                            "--split-platforms")
            stem = f"{manifest['id']}-{manifest['version']}-"
            zips = sorted(out_dir / f"{stem}{p.replace('-', '_')}.zip" for p in platforms)
            missing = [z for z in zips if not z.is_file()]
            if missing:
                raise BuildError(f"blender_ext build did not write {missing}; new files: "
                                 f"{sorted(set(out_dir.glob('*.zip')) - before)}")
        else:
            zips = [out_dir / f"{manifest['id']}-{manifest['version']}.zip"]
            run_blender_ext("build", "--source-dir", str(staging), "--output-filepath", str(zips[0]))
    finally:
        shutil.rmtree(staging_root, ignore_errors=True)
    for z in zips:
        validate(z)
    return zips


def main(argv=None) -> int:
    """``./emc build``: build the installable extension zip into dist/."""
    parser = argparse.ArgumentParser(
        prog="emc build",
        description="Build the installable Blender extension zip, bundling the SciPy and OpenCV "
                    "wheels pinned in requirements.txt for each platform (never NumPy).")
    parser.add_argument("--out", type=Path, default=DIST_DIR,
                        help="output folder (default: dist/)")
    parser.add_argument("--platforms", nargs="+", default=list(PLATFORMS), choices=PLATFORMS,
                        metavar="PLATFORM",
                        help=f"Blender platforms to bundle wheels for (default: all of {' '.join(PLATFORMS)})")
    parser.add_argument("--split", action="store_true",
                        help="write one smaller zip per platform instead of one for all")
    parser.add_argument("--refresh", action="store_true",
                        help="download the wheels again even if they are in .cache/wheels/")
    args = parser.parse_args(argv)
    try:
        zips = build(args.out, args.platforms, split=args.split, refresh=args.refresh)
    except BuildError as ex:
        print(f"emc build: error: {ex}", file=sys.stderr)
        return 1
    for z in zips:
        print(f"{z}  ({z.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
