"""Reading text files and writing outputs: the file plumbing of every command (re-exported by :mod:`optcal.io`).

Every input file goes through :func:`read_text` (and :func:`read_json` / :func:`read_csv_table` on top of
it): UTF-8 text, a byte-order mark accepted; a binary, UTF-16 or Latin-1 file, a directory, an unreadable
or missing file is one :class:`~optcal.errors.OptcalError` line naming it.

Every output goes through :func:`write_outputs`: all targets are checked first (an existing parent
directory we may write in, not a directory, not a device), each file is written to a temporary file next
to its target, and only when every temporary is complete are they renamed into place. On any failure the
temporaries are removed and every pre-existing file is left as it was.

This module knows files, not robots: it imports nothing of optcal but :mod:`optcal.errors` and
:mod:`optcal._signals`.
"""

from __future__ import annotations

import array
import codecs
import csv
import json
import math
import os
import re
import stat
import tempfile
from pathlib import Path

import numpy as np

from . import _signals
from .errors import OptcalError

__all__ = ["read_text", "decode_text", "read_json", "read_csv_rows", "match_columns", "read_csv_table",
           "check_output", "check_outputs", "write_outputs", "atomic_write", "atomic_write_bytes", "write_json",
           "to_json", "MAX_INPUT_BYTES"]


MAX_INPUT_BYTES = 256 * 2**20
"""The largest input file read (256 MiB): a measurement CSV of a million rows is about 150 MB."""


def _is_number(cell):
    try:
        float(cell)
        return True
    except ValueError:
        return False


# --- reading --------------------------------------------------------------------------------------------

def read_text(path, what="input"):
    """The text of an input file: UTF-8 (a byte-order mark is accepted and dropped).

    Parameters
    ----------
    path : path-like
    what : str
        What the file is, for messages (``"configuration"`` gives "configuration file not found: …").

    Raises
    ------
    OptcalError
        One line: the file is missing, a directory, not a regular file, unreadable (permissions), larger
        than :data:`MAX_INPUT_BYTES`, binary, UTF-16/32 or not valid UTF-8 (e.g. Latin-1).
    """
    path = Path(path)
    try:
        st = path.stat()
    except (FileNotFoundError, NotADirectoryError):
        raise OptcalError(f"{what} file not found: {path}") from None
    except OSError as exc:
        raise OptcalError(f"cannot read {what} file {_clip(str(path))}: {_reason(exc)}") from None
    except ValueError as exc:  # an embedded NUL character
        raise OptcalError(f"cannot read {what} file {str(path)!r}: {exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise OptcalError(f"{path} is a directory, not a {what} file")
    if not stat.S_ISREG(st.st_mode):
        raise OptcalError(f"{path} is not a regular file (a {what} file is needed)")
    if st.st_size > MAX_INPUT_BYTES:
        raise OptcalError(f"{path} is {st.st_size / 2**20:.0f} MiB, larger than the {MAX_INPUT_BYTES // 2**20} MiB "
                          f"a {what} file may have")
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_INPUT_BYTES + 1)
    except OSError as exc:
        raise OptcalError(f"cannot read {what} file {path}: {_reason(exc)}") from None
    return decode_text(data, path)


def _clip(text, limit=200):
    """``text`` shortened to ``limit`` characters for a message."""
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _reason(exc):
    if isinstance(exc, PermissionError):
        return "permission denied"
    return exc.strerror.lower() if exc.strerror else str(exc)


_UTF16_32 = ((codecs.BOM_UTF32_LE, "UTF-32"), (codecs.BOM_UTF32_BE, "UTF-32"), (codecs.BOM_UTF16_LE, "UTF-16"),
             (codecs.BOM_UTF16_BE, "UTF-16"))


def decode_text(data, path):
    """``data`` (bytes) decoded as UTF-8 with an optional byte-order mark; OptcalError naming ``path`` if not."""
    for bom, name in _UTF16_32:
        if data.startswith(bom):
            raise OptcalError(f"{path} is not UTF-8 text (it is {name}); save it as UTF-8")
    if b"\0" in data:
        even, odd = data[0::2], data[1::2]
        if data and (even.count(0) > 0.4 * len(even) or odd.count(0) > 0.4 * len(odd)):
            raise OptcalError(f"{path} is not UTF-8 text (it looks like UTF-16); save it as UTF-8")
        raise OptcalError(f"{path} is not UTF-8 text (it holds binary data: byte 0x00 at offset {data.index(0)})")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        byte = data[exc.start]
        line = data.count(b"\n", 0, exc.start) + 1
        raise OptcalError(f"{path} is not UTF-8 text (byte 0x{byte:02x} on line {line}, offset {exc.start}; "
                          "Latin-1 or another encoding?); save it as UTF-8") from None


def _no_constant(name):
    raise ValueError(f"{name} is not a JSON number")


def read_json(path, what="JSON"):
    """The decoded content of a JSON input file (through :func:`read_text`).

    Strict JSON: ``NaN`` and ``Infinity`` are refused; a syntax error names its line and column.
    """
    path = Path(path)
    text = read_text(path, what)
    try:
        return json.loads(text, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        raise OptcalError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno}, column {exc.colno})") from None
    except RecursionError:
        raise OptcalError(f"{path}: not valid JSON for optcal (nested too deeply)") from None
    except ValueError as exc:  # NaN / Infinity, integers with too many digits
        raise OptcalError(f"{path}: not valid JSON ({exc})") from None


_LINE = re.compile(r"[^\r\n]*(?:\r\n|\r|\n)|[^\r\n]+\Z")


def _iter_csv_rows(path, what="CSV"):
    """:func:`read_csv_rows` one row at a time. The text is split into lines as ``io.StringIO(text,
    newline="")`` would (``\\r\\n``, ``\\r``, ``\\n``, endings kept) without StringIO's four-bytes-a-character
    copy of the whole file."""
    text = read_text(path, what)
    try:
        reader = csv.reader((m.group() for m in _LINE.finditer(text)), strict=True)
        for cells in reader:
            if cells and any(c.strip() for c in cells):
                yield reader.line_num, cells
    except csv.Error as exc:
        raise OptcalError(f"{path}: malformed CSV ({exc})") from None


def read_csv_rows(path, what="CSV"):
    """The non-blank rows of a CSV input file as ``(line_number, cells)`` (through :func:`read_text`)."""
    path = Path(path)
    return list(_iter_csv_rows(path, what))


def match_columns(path, header, needed, *, optional=(), hints=None):
    """Column positions of ``needed`` (and present ``optional``) names in a CSV ``header``, by name.

    Duplicate, unknown and missing columns are errors naming them; ``hints`` maps a column name to a
    sentence added to the message when that column is unknown or missing (e.g. a prismatic joint's
    ``q3_deg``).
    """
    def hint(names):
        sentences = dict.fromkeys(hints[c] for c in names if hints and c in hints)
        return "".join(f"; {h}" for h in sentences)

    dup = sorted({c for c in header if header.count(c) > 1})
    if dup:
        raise OptcalError(f"{path}: duplicate column(s) {', '.join(dup)}")
    allowed = set(needed) | set(optional)
    unknown = [c for c in header if c not in allowed]
    if unknown:
        shown = ", ".join(_clip(repr(c) if (not c or not c.isprintable()) else c, 40) for c in unknown[:8])
        shown += ", ..." if len(unknown) > 8 else ""
        raise OptcalError(f"{path}: unknown column(s) {shown} (expected {','.join(needed)}){hint(unknown)}")
    missing = [c for c in needed if c not in header]
    if missing:
        raise OptcalError(f"{path}: missing column(s) {', '.join(missing)} (expected {','.join(needed)})"
                          f"{hint(missing)}")
    return {c: header.index(c) for c in header}


def read_csv_table(path, columns, *, optional=(), what="CSV", example=None, hints=None):
    """The numeric table of a CSV input file whose header names ``columns`` (any order).

    Returns ``(values, lines)``: ``values`` of shape (n, len(columns)) in the order of ``columns``, and the
    file line of each row. A header is required; cells must be finite numbers; ``optional`` columns may be
    present (and are not read).
    """
    path = Path(path)
    rows = _iter_csv_rows(path, what)   # row by row: a million rows are not held as Python strings
    example = example or ",".join(columns)
    first = next(rows, None)
    if first is None:
        raise OptcalError(f"{path}: empty file (expected a header row {example})")
    header = [c.strip() for c in first[1]]
    if any(_is_number(c) for c in header):
        raise OptcalError(f"{path}: the first row must be a header naming the columns ({example})")
    if hints is None:
        hints = {}
    col = match_columns(path, header, list(columns), optional=optional, hints=hints)
    flat, lines = array.array("d"), []
    for line, cells in rows:
        if len(cells) != len(header):
            raise OptcalError(f"{path}: line {line} has {len(cells)} cells, the header has {len(header)}")
        for name in columns:
            cell = cells[col[name]].strip()
            try:
                v = float(cell)
            except ValueError:
                raise OptcalError(f"{path}: line {line}, column {name}: {cell!r} is not a number") from None
            if not math.isfinite(v):
                raise OptcalError(f"{path}: line {line}, column {name}: {cell!r} is not a finite number")
            flat.append(v)
        lines.append(line)
    if not lines:
        raise OptcalError(f"{path}: no {what}s after the header")
    return np.frombuffer(flat, dtype=float).reshape(len(lines), len(columns)).copy(), lines


# --- writing --------------------------------------------------------------------------------------------

def check_output(path, what="output"):
    """Validate an output target before anything is computed or written; returns the path to write.

    The parent directory must exist and be writable; the target must not be a directory or anything but
    a regular file (a device, a FIFO). A symbolic link is followed: its target is what gets replaced.
    """
    if "\0" in str(path):
        raise OptcalError(f"cannot write {what} {str(path)!r}: embedded null character in the name")
    try:
        return _check_output(Path(path), what)
    except OSError as exc:  # a name too long, a symbolic-link loop, ...
        raise OptcalError(f"cannot write {what} {_clip(str(path))}: {_reason(exc)}") from None
    except ValueError as exc:
        if isinstance(exc, OptcalError):
            raise
        raise OptcalError(f"cannot write {what} {str(path)!r}: {exc}") from None


def _check_output(path, what):
    if not str(path) or path.name in ("", ".", ".."):
        raise OptcalError(f"cannot write {what} {str(path)!r}: not a file name")
    if path.is_dir():
        raise OptcalError(f"cannot write {what} {path}: it is a directory")
    if path.is_symlink():
        path = Path(os.path.realpath(path))
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.exists():
        raise OptcalError(f"cannot write {what} {path}: directory {directory} does not exist")
    if not directory.is_dir():
        raise OptcalError(f"cannot write {what} {path}: {directory} is not a directory")
    if not os.access(directory, os.W_OK | os.X_OK):
        raise OptcalError(f"cannot write {what} {path}: directory {directory} is not writable")
    if path.exists() and not path.is_file():
        raise OptcalError(f"cannot write {what} {path}: it exists and is not a regular file")
    if path.exists() and not os.access(path, os.W_OK):
        raise OptcalError(f"cannot write {what} {path}: the file is read-only")
    return path


def check_outputs(named):
    """Validate several output targets (``{what: path}``; None values skipped) and that they differ.

    Returns ``{what: checked path}`` (see :func:`check_output`).
    """
    out, seen = {}, {}
    for what, path in named.items():
        if path is None:
            continue
        checked = check_output(path, what)
        key = os.path.realpath(checked)
        if key in seen:
            raise OptcalError(f"{seen[key]} and {what} name the same file {path}")
        seen[key] = what
        out[what] = checked
    return out


def write_outputs(outputs):
    """Write several files all or nothing: ``outputs`` maps a path to its content (str: UTF-8 text; bytes).

    Every target is checked (:func:`check_outputs`), every content written to a temporary file in its
    target's directory, and only when all of them are complete are they renamed over their targets (the
    renames are the last step and do not fail on a sane file system). On any failure, or an interrupt,
    the temporaries are removed and every existing file is left untouched; a SIGINT, SIGTERM or SIGHUP
    arriving during the renames takes effect after the last one (:func:`optcal._signals.deferred`).
    """
    items = [(Path(p), c) for p, c in (outputs.items() if isinstance(outputs, dict) else outputs)]
    for path, content in items:
        if not isinstance(content, (str, bytes, bytearray)):
            raise TypeError(f"output {path}: content must be str or bytes, got {type(content).__name__}")
    targets = list(check_outputs({str(p): p for p, _ in items}).values()) if items else []
    if len(targets) != len(items):  # two keys naming one file are caught by check_outputs; paranoia
        raise OptcalError("two outputs name the same file")
    temps = []
    try:
        for target, (_, content) in zip(targets, items):
            try:
                fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
            except OSError as exc:
                raise OptcalError(f"cannot write {target}: {_reason(exc)}") from None
            temps.append(tmp)
            try:
                with os.fdopen(fd, "wb") as fh:
                    fh.write(content.encode("utf-8") if isinstance(content, str) else bytes(content))
                os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual permissions
            except OSError as exc:
                raise OptcalError(f"cannot write {target}: {_reason(exc)}") from None
        with _signals.deferred():  # a SIGTERM between two renames would leave one output new, one old
            for target, tmp in zip(targets, temps):
                try:
                    os.replace(tmp, target)
                except OSError as exc:
                    raise OptcalError(f"cannot write {target}: {_reason(exc)}") from None
            temps = []
    finally:
        for tmp in temps:
            try:
                os.unlink(tmp)
            except OSError:
                pass
    return targets


def atomic_write(path, text):
    """Write ``text`` to ``path`` through a temporary file and a rename: no half-written file, ever."""
    write_outputs({path: text})


def atomic_write_bytes(path, data):
    """Binary twin of :func:`atomic_write` (images, archives)."""
    write_outputs({path: bytes(data)})


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def to_json(obj):
    """JSON text with numpy scalars and arrays converted, NaN refused, stable key order."""
    def default(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, Path):
            return str(o)
        raise TypeError(f"cannot serialise {type(o).__name__}")
    return json.dumps(obj, indent=2, default=default, allow_nan=False) + "\n"


def write_json(path, obj):
    atomic_write(path, to_json(obj))
