"""``fite build-extension --out dist/``: the Blender extension zip.

Layout of the zip (what Blender's installer expects of an add-on extension)::

    blender_manifest.toml          the repository's blender_manifest.toml + a wheels entry
    __init__.py, operators.py ...  every file of fite_blender/addon/ = the extension's package
    wheels/fite_core-<v>-py3-none-any.whl

``fite_core`` travels as a wheel rather than as a sub-package: it imports itself by
absolute name (``from fite_core.body.lbs import ...``), and a wheel listed in the manifest
is Blender's own way to put such a package on ``sys.path`` (Blender unpacks it into the
extensions' shared site-packages when the extension is enabled; no network, no pip). The
wheel holds every file of ``fite_core`` (the assets included: the open body and the shipped
demo avatar), without ``__pycache__``. torch, scipy, trimesh and the rest are not bundled:
they are large, per-platform builds; the preferences install them (pip) or point at an
existing environment.

This module never imports ``bpy``.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import io
import re
import tomllib
import zipfile
from pathlib import Path

from fite_core.errors import FiteError
from fite_core.fileio import write_bytes_atomic

MANIFEST = "blender_manifest.toml"
ADDON_DIR = Path("fite_blender") / "addon"
# A fixed timestamp keeps the zip byte-identical between builds of the same tree.
ZIP_DATE = (2024, 1, 1, 0, 0, 0)
# Blender's limit on its one-line manifest texts (tagline, permission reasons).
TERSE_MAX = 64


def repo_root() -> Path:
    """The checkout holding ``fite_core/`` and ``fite_blender/addon/``."""
    return Path(__file__).resolve().parents[2]


def package_files(pkg_dir: Path) -> list[Path]:
    """Every file under ``pkg_dir``, sorted, except ``__pycache__``, compiled files and
    hidden (dot) files or folders."""
    files = []
    for p in sorted(pkg_dir.rglob("*")):
        rel = p.relative_to(pkg_dir).parts
        if not p.is_file() or "__pycache__" in rel or any(n.startswith(".") for n in rel):
            continue
        if p.suffix in (".pyc", ".pyo"):
            continue
        files.append(p)
    return files


def _zip_write(zf: zipfile.ZipFile, name: str, data: bytes) -> None:
    info = zipfile.ZipInfo(name, date_time=ZIP_DATE)
    info.compress_type = zipfile.ZIP_DEFLATED
    info.external_attr = 0o644 << 16
    zf.writestr(info, data)


def build_fite_core_wheel(root: Path, version: str) -> tuple[str, bytes]:
    """A pure-Python wheel of ``root/fite_core`` -> ``(filename, bytes)``."""
    pkg = root / "fite_core"
    if not (pkg / "__init__.py").exists():
        raise FiteError("fite_core package not found", path=pkg)
    dist = f"fite_core-{version}.dist-info"
    entries: list[tuple[str, bytes]] = [
        (p.relative_to(root).as_posix(), p.read_bytes()) for p in package_files(pkg)]
    metadata = (f"Metadata-Version: 2.1\nName: fite_core\nVersion: {version}\n"
                "Summary: FITE implicit-template clothed human avatars (library)\n"
                "License: GPL-3.0-or-later\nRequires-Python: >=3.11\n")
    wheel = ("Wheel-Version: 1.0\nGenerator: fite build-extension\nRoot-Is-Purelib: true\n"
             "Tag: py3-none-any\n")
    entries += [(f"{dist}/METADATA", metadata.encode()), (f"{dist}/WHEEL", wheel.encode()),
                (f"{dist}/top_level.txt", b"fite_core\n")]
    record = []
    for name, data in entries:
        digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
        record.append(f"{name},sha256={digest},{len(data)}")
    record.append(f"{dist}/RECORD,,")
    entries.append((f"{dist}/RECORD", ("\n".join(record) + "\n").encode()))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, data in entries:
            _zip_write(zf, name, data)
    return f"fite_core-{version}-py3-none-any.whl", buf.getvalue()


def _terse_problem(text: object) -> str | None:
    """Why Blender's validator would refuse ``text`` as a one-line manifest text, or None."""
    if not isinstance(text, str) or not text.strip():
        return "a non-empty string"
    if len(text) > TERSE_MAX:
        return f"<= {TERSE_MAX} characters"
    if not (text[-1].isalnum() or text[-1] in ")]}"):
        return "no trailing punctuation"
    return None


def read_manifest(path: Path) -> dict:
    """Parse and check the fields Blender requires; a :class:`FiteError` names the field.

    The one-line texts (``tagline``, each ``[permissions]`` reason) are held to Blender's
    rules (at most 64 characters, ending in a letter, digit or closing bracket)."""
    if not path.exists():
        raise FiteError("extension manifest not found", path=path)
    try:
        data = tomllib.loads(path.read_text("utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise FiteError("not valid TOML", path=path, found=str(exc)) from exc
    for key in ("schema_version", "id", "name", "tagline", "version", "type", "maintainer",
                "license", "blender_version_min"):
        if key not in data:
            raise FiteError("missing key", path=path, field=key, expected="present")
    if data["type"] != "add-on":
        raise FiteError("wrong extension type", path=path, field="type", expected="add-on",
                        found=str(data["type"]))
    permissions = data.get("permissions", {})
    if not isinstance(permissions, dict):
        raise FiteError("wrong type", path=path, field="permissions",
                        expected="a table of reasons", found=type(permissions).__name__)
    texts = {"tagline": data["tagline"],
             **{f"permissions.{k}": v for k, v in permissions.items()}}
    for field, text in texts.items():
        problem = _terse_problem(text)
        if problem is not None:
            raise FiteError("rejected by Blender's manifest rules", path=path, field=field,
                            expected=problem, found=repr(text))
    if "wheels" in data:
        raise FiteError("the wheels entry is written by build-extension", path=path,
                        field="wheels", expected="absent in the source manifest")
    return data


def _manifest_with_wheels(text: str, wheels: list[str]) -> str:
    """Insert a top-level ``wheels = [...]`` before the first table of the manifest."""
    line = "wheels = [" + ", ".join(f'"{w}"' for w in wheels) + "]\n\n"
    m = re.search(r"^\[", text, flags=re.MULTILINE)
    if m is None:
        return text.rstrip("\n") + "\n" + line
    return text[:m.start()] + line + text[m.start():]


def build_extension(out_dir: str | Path, root: str | Path | None = None) -> Path:
    """Write ``<out_dir>/fite-<version>.zip`` and return its path."""
    root = Path(root) if root is not None else repo_root()
    addon_dir = root / ADDON_DIR
    manifest_path = root / MANIFEST
    manifest = read_manifest(manifest_path)
    version = str(manifest["version"])
    import fite_core

    core_version = getattr(fite_core, "__version__", version)
    if core_version != version:
        raise FiteError("extension and fite_core versions differ", path=manifest_path,
                        field="version", expected=core_version, found=version)
    wheel_name, wheel_bytes = build_fite_core_wheel(root, version)
    wheel_rel = f"wheels/{wheel_name}"
    text = _manifest_with_wheels(manifest_path.read_text("utf-8"), [f"./{wheel_rel}"])
    tomllib.loads(text)  # still valid TOML
    if not (addon_dir / "__init__.py").exists():
        raise FiteError("extension package not found", path=addon_dir)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        _zip_write(zf, MANIFEST, text.encode("utf-8"))
        for p in package_files(addon_dir):
            _zip_write(zf, p.relative_to(addon_dir).as_posix(), p.read_bytes())
        _zip_write(zf, wheel_rel, wheel_bytes)
    out = Path(out_dir) / f"{manifest['id']}-{version}.zip"
    write_bytes_atomic(out, buf.getvalue())
    return out


def _cmd_build(args: argparse.Namespace) -> int:
    from fite_core.cli.output import print_json

    path = build_extension(args.out, args.root)
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
    print_json({"extension": str(path), "bytes": path.stat().st_size, "files": len(names),
                "wheels": [n for n in names if n.endswith(".whl")]})
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("build-extension", help="build the Blender extension zip",
                       description="Zip fite_blender/addon/ (the extension with its "
                                   "manifest) and a fite_core wheel into an extension package "
                                   "that Blender's 'Install from Disk' accepts.")
    p.add_argument("--out", default="dist", help="output folder (default dist/)")
    p.add_argument("--root", default=None, help="repository root (default: this checkout)")
    p.set_defaults(func=_cmd_build)
