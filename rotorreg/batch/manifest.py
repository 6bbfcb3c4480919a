"""Reading and checking a batch manifest: the pairs to align, before any of them runs.

A manifest is CSV with a header (columns in any order; ``,``, tab or ``;`` separated, chosen from
the header line) or JSON Lines (``.jsonl``/``.ndjson``, or any file whose first non-blank character
is ``{``). Columns/keys: ``source``, ``target`` (required); ``id``, ``correspondences``, ``weights``,
``output``, ``matrix_out``, ``aligned``, ``rerun``, ``inliers_out`` (optional; an empty CSV cell or a
JSON ``null``/``""`` means absent). A pair without an id gets its 1-based line number in the manifest
(CSV: the header is line 1) as id; ids must be unique. Relative paths are relative to the manifest's
folder, and the pairs (so the records) carry absolute paths, the same whatever the working directory
or the engine. Any problem with the manifest itself is a :class:`~rotorreg.errors.FileError` naming
the manifest and the line; a missing or bad *pair* file is that pair's error record, later.
"""

from __future__ import annotations

import csv
import io
import json
import os

from ..errors import FileError

__all__ = ["read_manifest", "FIELDS", "REQUIRED_FIELDS", "INPUT_FIELDS", "OUTPUT_FIELDS", "PATH_FIELDS"]

INPUT_FIELDS = ("source", "target", "correspondences", "weights")
OUTPUT_FIELDS = ("output", "matrix_out", "aligned", "rerun", "inliers_out")
PATH_FIELDS = INPUT_FIELDS + OUTPUT_FIELDS
#: Every column/key a manifest may have.
FIELDS = ("id",) + PATH_FIELDS
REQUIRED_FIELDS = ("source", "target")


def one_line(text) -> str:
    """``text`` with every run of whitespace (newlines included) as one space."""
    return " ".join(str(text).split())


def _manifest_error(path, line, message):
    return FileError(path, f"line {line}: {message}" if line else message)


def _unknown_message(names) -> str:
    import difflib

    parts = []
    for name in names:
        close = difflib.get_close_matches(name, FIELDS, n=1, cutoff=0.6)
        parts.append(repr(name) + (f" (did you mean {close[0]!r}?)" if close else ""))
    return (f"unknown column{'s' if len(names) > 1 else ''} {', '.join(parts)}; "
            f"the columns are {', '.join(FIELDS)} (source and target required)")


def _check_columns(path, line, names, what="column"):
    unknown = [n for n in names if n not in FIELDS]
    if unknown:
        raise _manifest_error(path, line, _unknown_message(unknown))
    missing = [n for n in REQUIRED_FIELDS if n not in names]
    if missing:
        raise _manifest_error(path, line, f"missing required {what}{'s' if len(missing) > 1 else ''} "
                                          f"{', '.join(map(repr, missing))}")


def _csv_rows(path, text):
    """(line, {column: str or None}) per data row of a CSV manifest with a header."""
    first = next((ln for ln in text.splitlines() if ln.strip()), "")
    delimiter = "," if "," in first else "\t" if "\t" in first else ";" if ";" in first else ","
    reader = csv.reader(io.StringIO(text, newline=""), delimiter=delimiter, strict=True)
    header = None
    header_line = 0
    rows = []
    line = 1
    while True:
        try:
            row = next(reader)
        except StopIteration:
            break
        except csv.Error as exc:
            raise _manifest_error(path, line, f"not valid CSV ({one_line(exc)})") from exc
        start, line = line, reader.line_num + 1
        if not any(cell.strip() for cell in row):
            continue
        if header is None:
            header = [cell.strip().lower() for cell in row]
            header_line = start
            for i, name in enumerate(header):
                if not name:
                    raise _manifest_error(path, start, f"column {i + 1} of the header has no name")
                if header.index(name) != i:
                    raise _manifest_error(path, start, f"column {name!r} appears twice in the header")
            _check_columns(path, start, header)
            continue
        if len(row) != len(header):
            raise _manifest_error(path, start, f"{len(row)} value{'' if len(row) == 1 else 's'}, but the header "
                                               f"(line {header_line}) has {len(header)} columns")
        rows.append((start, {name: (cell.strip() or None) for name, cell in zip(header, row)}))
    if header is None:
        raise FileError(path, "empty manifest: expected a CSV header (source,target,...) and one row "
                                        "per pair, or JSON Lines")
    return rows


def _jsonl_rows(path, text):
    """(line, {key: str or None}) per object of a JSON Lines manifest."""
    rows = []
    for number, raw in enumerate(text.split("\n"), 1):
        if not raw.strip():
            continue
        try:
            obj = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise _manifest_error(path, number, f"not valid JSON ({exc.msg} at column {exc.colno})") from exc
        if not isinstance(obj, dict):
            raise _manifest_error(path, number, f"expected a JSON object {{\"source\": ..., \"target\": ...}}, "
                                                f"got {type(obj).__name__}")
        _check_columns(path, number, list(obj), what="key")
        rec = {}
        for key, value in obj.items():
            if value is None or value == "":
                rec[key] = None
            elif key == "id" and isinstance(value, int) and not isinstance(value, bool):
                rec[key] = str(value)
            elif isinstance(value, str):
                rec[key] = value.strip() or None
            else:
                raise _manifest_error(path, number, f"{key!r} must be a string"
                                                    f"{' or an integer' if key == 'id' else ''}, got {value!r}")
        rows.append((number, rec))
    return rows


def _is_jsonl(path, text) -> bool:
    suffix = os.path.splitext(path)[1].lower()
    if suffix in (".jsonl", ".ndjson"):
        return True
    if suffix in (".csv", ".tsv"):
        return False
    return text.lstrip()[:1] == "{"


#: A manifest is read whole; this bounds it (about 2 million pairs of long paths).
MAX_MANIFEST_BYTES = 1 << 30


def read_manifest(manifest) -> list[dict]:
    """The pairs of a manifest, in manifest order.

    Parameters
    ----------
    manifest : str or os.PathLike
        A CSV (with a header) or JSON Lines manifest.

    Returns
    -------
    list of dict
        One dict per pair with ``id``, ``line``, ``explicit_id`` and every field of :data:`FIELDS`
        (absolute paths: joined to the manifest's folder; absent ones ``None``).

    Raises
    ------
    FileError
        The manifest is missing, unreadable or invalid; the message names it and the 1-based line.
    """
    from ..files import read_bytes

    path = os.fspath(manifest)
    if not os.path.exists(path):
        raise FileError(path, "cannot read the manifest: no such file")
    if os.path.isdir(path):
        raise FileError(path, "is a directory, expected a manifest file (CSV with a header, or JSON Lines)")
    if not os.path.isfile(path):
        raise FileError(path, "is not a regular file (a device or FIFO?), expected a manifest file")
    raw = read_bytes(path, limit=MAX_MANIFEST_BYTES, what="manifest")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise _manifest_error(path, line, f"not UTF-8 text ({exc.reason}); a manifest is CSV or JSON Lines") from exc
    if "\x00" in text:
        line = text.count("\n", 0, text.index("\x00")) + 1
        raise _manifest_error(path, line, "contains a NUL byte; a manifest is CSV or JSON Lines text")
    rows = _jsonl_rows(path, text) if _is_jsonl(path, text) else _csv_rows(path, text)
    if not rows:
        raise FileError(path, "empty manifest: no pairs listed")

    base = os.path.dirname(os.path.abspath(path))    # absolute: any engine's workers read the same files
    pairs, ids, outputs = [], {}, {}
    for line, rec in rows:
        for name in REQUIRED_FIELDS:
            if not rec.get(name):
                raise _manifest_error(path, line, f"empty {name!r}: every pair needs a source and a target")
        pair_id = rec.get("id") or str(line)
        if pair_id in ids:
            hint = "" if rec.get("id") and pairs[ids[pair_id]]["explicit_id"] else \
                " (a pair without an id gets its line number as id)"
            raise _manifest_error(path, line, f"duplicate id {pair_id!r}, also the id of the pair on line "
                                              f"{pairs[ids[pair_id]]['line']}{hint}; ids must be unique")
        pair = {"id": pair_id, "line": line, "explicit_id": bool(rec.get("id"))}
        for name in PATH_FIELDS:
            value = rec.get(name)
            pair[name] = None if value is None else os.path.join(base, os.path.expanduser(value))
        for name in OUTPUT_FIELDS:
            if pair[name] is not None:
                real = os.path.realpath(pair[name])
                if real in outputs:
                    other_line, other_name = outputs[real]
                    raise _manifest_error(path, line, f"{name} {rec[name]} is also the {other_name} of the pair on "
                                                      f"line {other_line}; give each output its own file")
                outputs[real] = (line, name)
        ids[pair_id] = len(pairs)
        pairs.append(pair)
    return pairs
