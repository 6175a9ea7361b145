"""Small file helpers: atomic writes, TOML configs next to artefacts, checked npz reads."""

from __future__ import annotations

import dataclasses
import io
import numbers
import os
import shutil
import tempfile
import tomllib
import typing
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import tomli_w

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


@contextmanager
def atomic_folder(path: str | Path) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``path``; on success it replaces ``path``
    (an existing folder is moved aside first and deleted after), so an interrupted write
    leaves the old folder or nothing, never half of the new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}-", dir=path.parent))
    try:
        yield tmp
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}-old-{tmp.name[-8:]}")
            path.rename(old)
        tmp.rename(path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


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


class NpzArrays(dict):
    """Arrays read from an ``.npz`` (a dict), remembering every key the file holds
    (``file_keys``) when only some were read, so errors can list them."""

    file_keys: list[str]

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.file_keys = sorted(self)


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
        keys = data.file_keys if isinstance(data, NpzArrays) else sorted(data)
        raise FiteError("missing key", path=path, field=key, expected="present",
                        found=f"keys {keys}")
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


def _plain(value: Any) -> Any:
    """A config value as TOML can hold it: paths as text, tuples as lists, None left out of
    tables (TOML has no null), nested dataclasses as tables."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.generic):
        return value.item()
    return value


def toml_text(data: Any) -> str:
    """TOML text of a dict or a dataclass (nested dataclasses and dicts become tables)."""
    try:
        return tomli_w.dumps(_plain(data))
    except TypeError as exc:
        raise FiteError("cannot write this value to TOML", found=str(exc)) from exc


def write_toml(path: str | Path, data: Any) -> None:
    """Write a dict or dataclass as TOML, atomically (see :func:`toml_text`)."""
    write_text_atomic(path, toml_text(data))


def save_config(obj: Any, path: str | Path) -> None:
    """Write a (nested) dataclass config, or a dict, as TOML beside an artefact, atomically."""
    write_toml(path, obj)


def read_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.exists():
        raise FiteError("file not found", path=path)
    try:
        return tomllib.loads(path.read_text("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise FiteError("not valid TOML", path=path, found=str(exc)) from exc


def config_from_dict(cls: type[T], data: dict[str, Any], path: str | Path | None = None,
                     _prefix: str = "") -> T:
    """Build dataclass ``cls`` from ``data``: a field whose type is a dataclass is read from a
    table (recursively), a list where the default is a tuple becomes a tuple. Unknown keys
    and a value where a table is expected are errors naming the key."""
    hints = typing.get_type_hints(cls)
    names = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise FiteError("unknown config keys", path=path, field=_prefix + unknown[0],
                        expected=f"one of {sorted(names)}", found=str(unknown))
    kwargs = {}
    for k, v in data.items():
        sub = hints.get(k)
        if dataclasses.is_dataclass(sub):
            if not isinstance(v, dict):
                raise FiteError("wrong type", path=path, field=_prefix + k,
                                expected=f"a [{_prefix + k}] table", found=type(v).__name__)
            v = config_from_dict(sub, v, path, f"{_prefix}{k}.")
        elif isinstance(v, list) and isinstance(_default_of(names[k]), tuple):
            v = tuple(v)
        kwargs[k] = v
    try:
        return cls(**kwargs)
    except FiteError as exc:  # a config's own checks: name the file and the table
        if exc.path is not None:
            raise
        field = None if exc.field is None else _prefix + exc.field
        raise FiteError(exc.message, path=path, field=field, expected=exc.expected,
                        found=exc.found) from exc


def check_field_types(config: Any) -> None:
    """Refuse a dataclass ``config`` whose ``int``, ``float``, ``str`` or ``bool`` field holds
    a value of another type (a TOML ``steps = "300"``); any integer (numpy's too) passes for
    an ``int``, any real number for a ``float``, but not a ``bool``. Fields of other types are
    not checked."""
    hints = typing.get_type_hints(type(config))
    for f in dataclasses.fields(config):
        want, got = hints.get(f.name), getattr(config, f.name)
        if want is float:
            ok = isinstance(got, numbers.Real) and not isinstance(got, bool)
        elif want is int:
            ok = isinstance(got, numbers.Integral) and not isinstance(got, bool)
        elif want in (str, bool):
            ok = isinstance(got, want)
        else:
            continue
        if not ok:
            raise FiteError("wrong type", field=f.name, expected=want.__name__,
                            found=f"{got!r} ({type(got).__name__})")


def check_fields(message: str, checks: list[tuple[str, bool, str, Any]]) -> None:
    """Raise :class:`FiteError` ``message`` for the first ``(field, ok, expected, found)``
    whose ``ok`` is false."""
    for field, ok, want, got in checks:
        if not ok:
            raise FiteError(message, field=field, expected=want, found=repr(got))


def _default_of(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return None


def updated_config(config: T, overrides: dict[str, Any]) -> T:
    """A copy of dataclass ``config`` with ``overrides``; a dict given for a nested dataclass
    field updates that part (recursively). Unknown keys are an error naming the key."""
    names = {f.name for f in dataclasses.fields(config)}  # type: ignore[arg-type]
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        if key not in names:
            raise FiteError("unknown config key", field=key, expected=f"one of {sorted(names)}",
                            found=repr(key))
        current = getattr(config, key)
        if isinstance(value, dict) and dataclasses.is_dataclass(current):
            value = updated_config(current, value)
        changes[key] = value
    return dataclasses.replace(config, **changes)  # type: ignore[type-var]


def config_to_dict(obj: Any) -> dict[str, Any]:
    """A (nested) dataclass config as plain nested dicts of TOML-ready values."""
    return _plain(obj)


def load_config(cls: type[T], path: str | Path) -> T:
    return config_from_dict(cls, read_toml(path), path)
