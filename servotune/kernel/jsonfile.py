"""JSON files at the edges of the pipeline: a ``schema`` field, strict loading, atomic writes."""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np

from servotune.kernel.errors import InputError

JsonObject: TypeAlias = dict[str, Any]
"""A JSON object as it is read or about to be written: its values are any JSON value (or numpy
numbers before :func:`json_safe`), which the readers validate key by key."""

# Model and controller files are a few kB; anything far larger is not one of ours, and reading it
# whole (or /dev/zero) would exhaust memory before the parser could say so.
MAX_JSON_BYTES = 4 * 1024 * 1024
# Our files nest four levels; the json module recurses once per level and would raise
# RecursionError (a traceback) on a hostile file nested 100,000 deep.
MAX_JSON_DEPTH = 32
# The longest file name most file systems take (ext4, xfs, btrfs, tmpfs, NTFS in UTF-16 units).
NAME_MAX_BYTES = 255
# What mkstemp/mkdtemp add to the prefix: 8 random characters, and our longest suffix.
_TEMP_OVERHEAD_BYTES = 8 + len(".partial")


def name_max_bytes(folder: str | os.PathLike = ".") -> int:
    """The longest file name ``folder``'s file system takes (NAME_MAX_BYTES when it does not say)."""
    try:
        return min(int(os.pathconf(folder, "PC_NAME_MAX")), NAME_MAX_BYTES)
    except (OSError, ValueError):
        return NAME_MAX_BYTES


def temp_prefix(name: str, name_max: int = NAME_MAX_BYTES) -> str:
    """A hidden temporary-name prefix for ``name`` that keeps the whole name within ``name_max`` bytes.

    A legal 255-byte output name would otherwise give a temporary name the file system refuses.
    The name is cut on a character boundary (UTF-8), so the prefix stays valid text.
    """
    room = name_max - _TEMP_OVERHEAD_BYTES - 2  # the leading and trailing dots
    cut = os.fsencode(name)[:room].decode("utf-8", errors="ignore")
    return f".{cut}."


def json_safe(obj: object) -> Any:
    """A copy of ``obj`` that ``json.dumps(..., allow_nan=False)`` accepts.

    NaN/inf become None ("not defined" in every metric: json would otherwise write NaN, which is
    not JSON and which our own loader refuses), numpy scalars become Python numbers, keys strings.
    """
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def write_atomic(path: str | os.PathLike, data: bytes | str) -> None:
    """Write a file so that readers see either the old content or the new one, never a part.

    The data goes to a temporary file in the same folder, is flushed to disk, then renamed over
    the target, so a crash or a full disk leaves any existing file untouched.
    """
    path = Path(path)
    if isinstance(data, str):
        data = data.encode("utf-8")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"cannot write {path}: folder {folder} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=temp_prefix(path.name, name_max_bytes(folder)), suffix=".tmp", dir=folder)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
    try:
        # mkstemp makes the file 0600; give it the mode an ordinary write would (the existing
        # file's, or 0666 less the umask) so a replaced file keeps who may read it.
        try:
            mode = path.stat().st_mode & 0o777
        except FileNotFoundError:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        os.chmod(tmp, mode)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError):
            # Disk full, quota, read-only file system, a name too long: one line with the path.
            raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
        raise


def write_json(path: str | os.PathLike, obj: dict, schema: str) -> None:
    """Write ``obj`` with ``schema`` as its first key, atomically, as indented JSON.

    Parameters
    ----------
    path : path-like
        The file; replaced only once the new text is complete on disk (temp file + rename).
    obj : dict
        The content; a ``schema`` key in it is replaced. NaN and infinities become ``null``.
    schema : str
        The file's schema, ``"servotune.<kind>/<version>"``.
    """
    payload = {"schema": schema, **{k: v for k, v in obj.items() if k != "schema"}}
    text = json.dumps(json_safe(payload), indent=2, allow_nan=False) + "\n"
    write_atomic(path, text)


def read_json(path: str | os.PathLike, schema: str) -> dict:
    """Load a JSON object and check its ``schema`` field.

    Parameters
    ----------
    path : path-like
        File to read.
    schema : str
        Expected schema, ``"servotune.<kind>/<version>"``; only that exact schema loads.

    Raises
    ------
    InputError
        File missing, not JSON, not an object, or of another schema.
    """
    path = Path(path)
    text = read_text_bounded(path, MAX_JSON_BYTES, f"a {schema} file")
    depth = _nesting_depth(text)
    if depth > MAX_JSON_DEPTH:
        raise InputError(f"{path}: JSON nested {depth} levels deep (a {schema} file nests at most "
                         f"{MAX_JSON_DEPTH}); not one of our files")

    def _no_constants(name: str):
        raise InputError(f"{path}: {name} is not allowed in a {schema} file")

    try:
        data = json.loads(text, parse_constant=_no_constants)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except (ValueError, RecursionError) as exc:  # e.g. an integer of more than 4300 digits
        raise InputError(f"{path}: not a usable JSON file ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object, got {type(data).__name__}")
    found = data.get("schema")
    if not isinstance(found, str):
        raise InputError(f"{path}: no 'schema' field; expected a {schema} file")
    if found != schema:
        raise InputError(f"{path}: schema is {found!r}, expected {schema!r}")
    return data


def describe_missing(path: Path) -> str:
    """Why ``path`` cannot be read as a file, in words that say what it is instead."""
    if path.is_dir():
        return f"{path}: is a folder, not a file"
    if path.exists():
        return f"{path}: is not a regular file (a device, a pipe or a socket); give a file saved on disk"
    if path.is_symlink():
        return f"{path}: is a broken symbolic link"
    return f"{path}: no such file"


def read_text_bounded(path: str | os.PathLike, max_bytes: int, what: str) -> str:
    """The UTF-8 text of a regular file of at most ``max_bytes`` bytes (``InputError`` otherwise).

    Reads at most ``max_bytes + 1`` bytes, so a huge file or a device never fills memory.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(describe_missing(path))
    try:
        with open(path, "rb") as fh:
            raw = fh.read(max_bytes + 1)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if len(raw) > max_bytes:
        raise InputError(f"{path}: larger than {max_bytes // 1024} kB; too large for {what}")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start}); re-save it as UTF-8") from None


def _nesting_depth(text: str) -> int:
    """Deepest bracket nesting of JSON ``text``, brackets inside strings not counted (no recursion)."""
    depth = deepest = 0
    for ch in re.sub(r'"(?:[^"\\]|\\.)*"', "", text):
        if ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def object_with_keys(data: object, required: tuple[str, ...], allowed: tuple[str, ...], what: str,
                     where: str) -> JsonObject:
    """``data`` as a JSON object holding every ``required`` key and no key outside ``allowed``.

    Parameters
    ----------
    data : object
        The JSON value read.
    required, allowed : tuple of str
        Keys that must be there (named in this order in the error), and keys that may.
    what : str
        The object's name in errors (``'compensation.ripple'``).
    where : str
        The file named in errors.

    Returns
    -------
    dict

    Raises
    ------
    InputError
        One line naming ``where`` and ``what``.
    """
    if not isinstance(data, dict) or not set(required) <= set(data):
        raise InputError(f"{where}: {what} must be an object with {' and '.join(required)}")
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise InputError(f"{where}: {what} has unknown key(s) {', '.join(unknown)}")
    return data
