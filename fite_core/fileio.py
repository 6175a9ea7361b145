"""Small file helpers: atomic writes, TOML configs next to artefacts, checked npz reads."""

from __future__ import annotations

import dataclasses
import io
import os
import tempfile
import tomllib
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from fite_core.errors import FiteError

T = TypeVar("T")


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix,
                               dir=path.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def save_npz_atomic(path: str | Path, compressed: bool = True, **arrays: Any) -> None:
    """Write an ``.npz`` atomically (no half-written file survives an interrupt)."""
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    write_bytes_atomic(path, buf.getvalue())


def require_zip(path: Path) -> None:
    """A :class:`FiteError` unless ``path`` exists and starts like a zip archive (an ``.npz``);
    catches text or other files renamed ``.npz`` before numpy guesses at them."""
    if not path.exists():
        raise FiteError("file not found", path=path)
    with open(path, "rb") as fh:
        head = fh.read(8)
    if head[:4] not in (b"PK\x03\x04", b"PK\x05\x06"):
        what = "an empty file" if not head else (
            "a single .npy array" if head.startswith(b"\x93NUMPY") else f"bytes {head!r}")
        raise FiteError("not an .npz archive", path=path, expected="a numpy .npz (zip) file",
                        found=what)


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Read an ``.npz`` without pickles; any failure is a :class:`FiteError` naming the file."""
    path = Path(path)
    if not path.exists():
        raise FiteError("file not found", path=path)
    if not zipfile.is_zipfile(path):
        raise FiteError("not a readable .npz archive", path=path,
                        expected="a numpy .npz (zip) file", found="no zip archive in the file")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, OSError, EOFError, zlib.error, KeyError) as exc:
        raise FiteError(
            "not a readable .npz archive", path=path, expected="a numpy .npz (zip) file",
            found=f"{type(exc).__name__}: {exc}",
        ) from exc
    except ValueError as exc:
        raise FiteError(
            "the archive holds object arrays (pickles), which are refused", path=path,
            expected="plain numeric arrays", found=str(exc),
        ) from exc


def load_npz_format(path: str | Path, tag: str, what: str) -> dict[str, np.ndarray]:
    """:func:`load_npz`, then check the archive's ``format`` tag: a file of another kind is a
    :class:`FiteError` saying "not a <what>"."""
    data = load_npz(path)
    fmt = str(data.get("format", ""))
    if fmt != tag:
        raise FiteError(f"not a {what}", path=path, field="format", expected=tag,
                        found=fmt or "missing")
    return data


def require_array(
    data: dict[str, np.ndarray],
    key: str,
    path: str | Path,
    shape: tuple[int | None, ...] | None = None,
    finite: bool = True,
    dtype_kind: str = "fiu",
) -> np.ndarray:
    """Fetch ``data[key]``; check presence, shape (None = any size), dtype kind, finiteness."""
    if key not in data:
        raise FiteError("missing key", path=path, field=key, expected="present",
                        found=f"keys {sorted(data)}")
    arr = np.asarray(data[key])
    if arr.dtype.kind not in dtype_kind:
        raise FiteError("wrong dtype", path=path, field=key, expected=f"kind in '{dtype_kind}'",
                        found=str(arr.dtype))
    if shape is not None:
        ok = arr.ndim == len(shape) and all(
            s is None or s == a for s, a in zip(shape, arr.shape, strict=False))
        if not ok:
            want = "[" + ",".join("*" if s is None else str(s) for s in shape) + "]"
            raise FiteError("wrong shape", path=path, field=key, expected=want,
                            found=str(list(arr.shape)))
    if finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).sum())
        raise FiteError("non-finite values", path=path, field=key, expected="finite numbers",
                        found=f"{bad} NaN/inf")
    return arr



# ---------------------------------------------------------------- TOML configs


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str | Path):
        s = str(v).replace("\\", "\\\\").replace('"', '\\"')
        return f'"{s}"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(data: dict[str, Any]) -> str:
    """Serialise a nested dict of scalars/lists (None values are left out) to TOML text."""
    lines: list[str] = []
    tables: list[tuple[str, dict]] = []
    for k, v in data.items():
        if v is None:
            continue
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")

    def emit(prefix: str, table: dict) -> None:
        lines.append("")
        lines.append(f"[{prefix}]")
        sub = []
        for k, v in table.items():
            if v is None:
                continue
            if isinstance(v, dict):
                sub.append((f"{prefix}.{k}", v))
            else:
                lines.append(f"{k} = {_toml_value(v)}")
        for p, t in sub:
            emit(p, t)

    for k, t in tables:
        emit(k, t)
    return "\n".join(lines).strip() + "\n"


def save_config(obj: Any, path: str | Path) -> None:
    """Write a dataclass (or dict) as TOML, atomically."""
    data = dataclasses.asdict(obj) if dataclasses.is_dataclass(obj) else dict(obj)
    write_text_atomic(path, to_toml(data))


def read_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.exists():
        raise FiteError("file not found", path=path)
    try:
        return tomllib.loads(path.read_text("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise FiteError("not valid TOML", path=path, found=str(exc)) from exc


def config_from_dict(cls: type[T], data: dict[str, Any], path: str | Path | None = None) -> T:
    """Build dataclass ``cls`` from ``data``; unknown keys are an error naming the key."""
    names = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise FiteError("unknown config keys", path=path, field=unknown[0],
                        expected=f"one of {sorted(names)}", found=str(unknown))
    kwargs = {}
    for k, v in data.items():
        default = getattr(cls, k, None)
        if isinstance(v, list) and isinstance(default, tuple):
            v = tuple(v)
        kwargs[k] = v
    return cls(**kwargs)


def load_config(cls: type[T], path: str | Path) -> T:
    return config_from_dict(cls, read_toml(path), path)
