"""The devkit tables of a nuScenes version folder, loaded in one place that names every fault.

:func:`load_devkit` is the one way the package builds the devkit's ``NuScenes``: a missing file is a
:class:`~polarbev.errors.MissingInputError`, and a table that does not parse or breaks the schema the
devkit and the package rely on is a :class:`~polarbev.errors.DatasetError` naming the table file, the
record (token, or ``#index`` when it has none), what was expected and what was found.

The happy path parses each table once (the devkit does) and checks only what is cheap: every table a
list, none empty but the annotation tables of a test split, and the small tables (one record per
class, sensor, log or scene: :data:`WHOLE_TABLES`) record by record. The large tables (one record per
sample, sensor reading or annotation) are checked record by record as the package reads them
(:func:`get_record`). Only when the devkit itself fails are the tables parsed again, to find and name
the fault (:func:`diagnose_tables`).
"""

from __future__ import annotations

import json
import math
import reprlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nuscenes.nuscenes import NuScenes

from polarbev.data.nuscenes_names import TABLE_NAMES, VISIBILITY_TOKENS
from polarbev.errors import DatasetError, MissingInputError

Record = dict[str, Any]


@dataclass(frozen=True)
class FieldKind:
    """What a record field must hold: ``expected`` says it in words, ``accepts`` tests a value."""

    expected: str
    accepts: Callable[[Any], bool]


def _finite_numbers(value: Any, count: int) -> bool:
    """``value`` is a list of ``count`` JSON numbers (not booleans), none of them infinite or NaN."""
    return (
        type(value) is list
        and len(value) == count
        and all(type(x) is int or (type(x) is float and math.isfinite(x)) for x in value)
    )


TEXT = FieldKind("a string", lambda value: type(value) is str)
FLAG = FieldKind("true or false", lambda value: type(value) is bool)
PIXELS = FieldKind("a whole number of pixels > 0", lambda value: type(value) is int and value > 0)
VECTOR = FieldKind("a list of 3 finite numbers (x, y, z metres)", lambda value: _finite_numbers(value, 3))
EXTENT = FieldKind(
    "a list of 3 finite numbers >= 0 (width, length, height metres)",
    lambda value: _finite_numbers(value, 3) and min(value) >= 0,
)
QUATERNION = FieldKind(
    "a list of 4 finite numbers (w, x, y, z), not all 0", lambda value: _finite_numbers(value, 4) and any(value)
)
MATRIX = FieldKind(
    "a 3x3 matrix (a list of 3 rows of 3 finite numbers)",
    lambda value: type(value) is list and len(value) == 3 and all(_finite_numbers(row, 3) for row in value),
)
TEXTS = FieldKind("a list of strings", lambda value: type(value) is list and all(type(x) is str for x in value))
VISIBILITY = FieldKind(
    f"one of the visibility tokens {list(VISIBILITY_TOKENS)}",
    lambda value: type(value) is str and value in VISIBILITY_TOKENS,
)

RECORD_FIELDS: dict[str, dict[str, FieldKind]] = {
    "category": {"token": TEXT, "name": TEXT},
    "attribute": {"token": TEXT},
    "visibility": {"token": TEXT},
    "instance": {"token": TEXT, "category_token": TEXT},
    "sensor": {"token": TEXT, "channel": TEXT, "modality": TEXT},
    "calibrated_sensor": {"token": TEXT, "sensor_token": TEXT, "translation": VECTOR, "rotation": QUATERNION},
    "ego_pose": {"token": TEXT, "translation": VECTOR, "rotation": QUATERNION},
    "log": {"token": TEXT},
    "scene": {"token": TEXT, "name": TEXT, "first_sample_token": TEXT},
    "sample": {"token": TEXT, "scene_token": TEXT, "next": TEXT},
    "sample_data": {
        "token": TEXT,
        "sample_token": TEXT,
        "ego_pose_token": TEXT,
        "calibrated_sensor_token": TEXT,
        "filename": TEXT,
        "is_key_frame": FLAG,
    },
    "sample_annotation": {
        "token": TEXT,
        "sample_token": TEXT,
        "instance_token": TEXT,
        "visibility_token": VISIBILITY,
        "translation": VECTOR,
        "size": EXTENT,
        "rotation": QUATERNION,
    },
    "map": {"token": TEXT, "filename": TEXT, "log_tokens": TEXTS},
}
"""Table -> the fields of its records that the devkit's indexing or the package reads, and their kinds."""

CAMERA_FIELDS: dict[str, dict[str, FieldKind]] = {
    "sample_data": {"width": PIXELS, "height": PIXELS},
    "calibrated_sensor": {"camera_intrinsic": MATRIX},
}
"""Table -> the fields the package also reads from the records of a camera (a lidar's have width and
height 0 and no intrinsics)."""

REFERENCES: tuple[tuple[str, str, str], ...] = (
    ("instance", "category_token", "category"),
    ("calibrated_sensor", "sensor_token", "sensor"),
    ("scene", "first_sample_token", "sample"),
    ("sample", "next", "sample"),
    ("sample_data", "sample_token", "sample"),
    ("sample_data", "ego_pose_token", "ego_pose"),
    ("sample_data", "calibrated_sensor_token", "calibrated_sensor"),
    ("sample_annotation", "sample_token", "sample"),
    ("sample_annotation", "instance_token", "instance"),
)
"""(table, field, target table): the field holds a token of the target table ("" for none)."""

WHOLE_TABLES = ("category", "attribute", "visibility", "sensor", "log", "scene", "map")
"""Tables of one record per class, sensor, log or scene (a few hundred at most): checked whole at load."""

ANNOTATION_TABLES = ("instance", "sample_annotation")
"""The tables that are empty in a split without annotations (``v1.0-test``): both empty or neither."""

_SHORT = reprlib.Repr()
_SHORT.maxstring, _SHORT.maxother, _SHORT.maxlist, _SHORT.maxlevel = 40, 40, 4, 2


def found(value: Any) -> str:
    """``value`` for a message: its JSON-ish type and a shortened repr."""
    return f"{type(value).__name__} {_SHORT.repr(value)}"


def table_path(dataroot: str | Path, version: str, table: str) -> Path:
    """``dataroot/version/table.json``."""
    return Path(dataroot) / version / f"{table}.json"


def devkit_table_path(nusc: NuScenes, table: str) -> Path:
    """The file the devkit read ``table`` from."""
    return table_path(nusc.dataroot, nusc.version, table)


def record_label(record: Any, index: int) -> str:
    """How a message names the record at ``index`` of its table: its token, or ``#index`` when it has no
    string token."""
    token = record.get("token") if isinstance(record, dict) else None
    return token if type(token) is str else f"#{index}"


def record_fault(record: Any, fields: Mapping[str, FieldKind]) -> str | None:
    """What is wrong with ``record`` against ``fields`` (the first fault, in words), None if nothing."""
    if not isinstance(record, dict):
        return f"expected a record (a JSON object), found {found(record)}"
    for name, kind in fields.items():
        if name not in record:
            return f"field {name!r} is missing; expected {kind.expected}"
        if not kind.accepts(record[name]):
            return f"field {name!r}: expected {kind.expected}, found {found(record[name])}"
    return None


def check_record(path: Path, record: Any, fields: Mapping[str, FieldKind], index: int) -> None:
    """:class:`DatasetError` naming ``path`` and the record (``index`` in its table) when ``record`` breaks
    ``fields``."""
    fault = record_fault(record, fields)
    if fault is not None:
        raise DatasetError(f"{path}: record {record_label(record, index)}: {fault}")


def get_record(nusc: NuScenes, table: str, token: str, referrer: str) -> Record:
    """The record of ``table`` with ``token``, checked against :data:`RECORD_FIELDS`.

    ``referrer`` says where the token came from (e.g. ``"sample_data.json record 83ec... field 'ego_pose_token'"``);
    :class:`DatasetError` names the table file, the token and the referrer when no record has it.
    """
    try:
        record = nusc.get(table, token)
    except (KeyError, TypeError):
        missing = f"no record has token {token!r}, which {referrer} names"
        for index, candidate in enumerate(getattr(nusc, table)):  # a record whose token is broken explains it
            fault = record_fault(candidate, {"token": TEXT})
            if fault is not None:
                raise DatasetError(f"{devkit_table_path(nusc, table)}: record #{index}: {fault} ({missing})") from None
        raise DatasetError(
            f"{devkit_table_path(nusc, table)}: {missing}; expected the token of a record of {table}.json"
        ) from None
    check_fields(nusc, table, record, RECORD_FIELDS[table])
    return record


def check_fields(nusc: NuScenes, table: str, record: Record, fields: Mapping[str, FieldKind]) -> None:
    """:func:`check_record` of a record the devkit holds, naming its file and index only on a fault."""
    if record_fault(record, fields) is not None:
        check_record(devkit_table_path(nusc, table), record, fields, nusc.getind(table, record["token"]))


def follow(nusc: NuScenes, table: str, record: Record, field: str, target: str) -> Record:
    """The ``target`` record whose token ``record`` (of ``table``) holds in ``field``, via :func:`get_record`."""
    return get_record(nusc, target, record[field], f"{table}.json record {record['token']} field {field!r}")


def table_fault(table: str, records: Any) -> str | None:
    """What is wrong with a whole table's content (not a list, or empty where records are needed)."""
    if type(records) is not list:
        return f"expected a JSON list of {table} records, found {found(records)}"
    if not records and table not in ANNOTATION_TABLES:
        return f"holds no records ([]); expected a list of {table} records"
    return None


def annotation_fault(tables: Mapping[str, Sequence[Any]]) -> str | None:
    """Instances without annotations, or annotations without instances (of a parsed version folder)."""
    instances, annotations = (len(tables[name]) for name in ANNOTATION_TABLES)
    if bool(instances) != bool(annotations):
        empty = "sample_annotation" if instances else "instance"
        return (
            f"{empty}.json holds no records, but the other annotation table holds "
            f"{max(instances, annotations)}; expected both empty (a split without annotations) or neither"
        )
    return None


def check_table_contents(folder: Path, tables: dict[str, Any], record_tables: Iterable[str]) -> None:
    """Check the ``tables`` (name -> content) read from the version folder ``folder``: each a list of
    records, empty only where allowed, the annotations beside their instances, and every record of
    ``record_tables`` against :data:`RECORD_FIELDS`; :class:`DatasetError` names the table file and
    the record."""
    for table, records in tables.items():
        fault = table_fault(table, records)
        if fault is not None:
            raise DatasetError(f"{folder / table}.json: {fault}")
    fault = annotation_fault(tables)
    if fault is not None:
        raise DatasetError(f"{folder}: {fault}")
    for table in record_tables:
        for index, record in enumerate(tables[table]):
            check_record(folder / f"{table}.json", record, RECORD_FIELDS[table], index)


def check_tables(nusc: NuScenes) -> None:
    """The cheap whole-table checks of a loaded devkit (see the module docstring); :class:`DatasetError`
    names the table file and the record."""
    tables = {table: getattr(nusc, table) for table in TABLE_NAMES}
    check_table_contents(Path(nusc.dataroot) / nusc.version, tables, WHOLE_TABLES)


def check_dataroot(dataroot: str | Path, version: str) -> None:
    """:class:`MissingInputError` naming the missing dataroot, version folder or table file."""
    root = Path(dataroot)
    if not root.is_dir():
        raise MissingInputError(f"nuScenes dataroot {root} does not exist or is not a folder")
    folder = root / version
    if not folder.is_dir():
        present = sorted(path.name for path in root.iterdir() if path.is_dir() and path.name.startswith("v1.0"))
        raise MissingInputError(f"nuScenes version folder {folder} does not exist (version folders present: {present})")
    for name in TABLE_NAMES:
        if not table_path(root, version, name).is_file():
            raise MissingInputError(f"nuScenes table file {table_path(root, version, name)} is missing")


def parse_fault(path: Path, text: str, error: json.JSONDecodeError) -> str:
    """A JSON parse error of the table file ``path`` (content ``text``) in words."""
    if not text.strip():
        return f"{path}: the file is empty ({len(text)} characters); expected a JSON list of records"
    return (
        f"{path}: not valid JSON ({error.msg}: line {error.lineno} column {error.colno}, character {error.pos} "
        f"of {len(text)}; is the file cut short?); expected a JSON list of records"
    )


def _file_holding(folder: Path, text: str) -> Path | None:
    """The ``.json`` file of ``folder`` whose content is ``text`` (the document of a parse error)."""
    size = len(text.encode())
    for path in sorted(folder.glob("*.json")):
        if path.stat().st_size == size and path.read_text() == text:
            return path
    return None


def _parse_table(path: Path) -> Any:
    """A table file's content; :class:`DatasetError` names the file and the position of a fault."""
    data = path.read_bytes()
    try:
        text = data.decode()
    except UnicodeDecodeError as error:
        raise DatasetError(
            f"{path}: not UTF-8 text ({error.reason} at byte {error.start}); expected a JSON list of records"
        ) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise DatasetError(parse_fault(path, text, error)) from None


def diagnose_tables(folder: Path) -> None:
    """Parse and check every table of the version folder ``folder`` in full, and raise
    :class:`DatasetError` (:class:`MissingInputError` for a missing map file) naming the first fault:
    a parse error, a table that is not a list or is empty, a record that breaks :data:`RECORD_FIELDS`,
    a token that names no record (:data:`REFERENCES`), a log no map covers. Returns when all is well."""
    tables = {table: _parse_table(folder / f"{table}.json") for table in TABLE_NAMES}
    check_table_contents(folder, tables, TABLE_NAMES)
    tokens = {table: {record["token"] for record in records} for table, records in tables.items()}
    for table, field, target in REFERENCES:
        for record in tables[table]:
            if record[field] and record[field] not in tokens[target]:
                raise DatasetError(
                    f"{folder / table}.json: record {record['token']}: field {field!r} is {record[field]!r}, "
                    f"which names no record of {target}.json; expected the token of one of its records"
                )
    mapped = {token for record in tables["map"] for token in record["log_tokens"]}
    for record in tables["log"]:
        if record["token"] not in mapped:
            raise DatasetError(
                f"{folder / 'log'}.json: record {record['token']}: no record of map.json lists this log in its "
                "log_tokens; expected every log to be covered by a map"
            )
    for record in tables["map"]:
        if not (folder.parent / record["filename"]).is_file():
            raise MissingInputError(
                f"{folder / 'map'}.json: record {record['token']}: map file {folder.parent / record['filename']} "
                "does not exist"
            )


def load_devkit(dataroot: str | Path, version: str, verbose: bool = False) -> NuScenes:
    """The devkit's ``NuScenes`` of ``dataroot/version``, its tables checked (module docstring).

    Raises:
        MissingInputError: the dataroot, the version folder, a table file or a map file is missing.
        DatasetError: a table does not parse or breaks the schema; the message names the file, the
            position or the record, what was expected and what was found.
    """
    check_dataroot(dataroot, version)
    folder = Path(dataroot) / version
    try:
        nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=verbose)
    except (OSError, MemoryError):
        raise
    except Exception as error:
        if isinstance(error, json.JSONDecodeError):
            path = _file_holding(folder, error.doc)
            if path is not None:
                raise DatasetError(parse_fault(path, error.doc, error)) from None
        diagnose_tables(folder)
        raise DatasetError(
            f"{folder}: nuscenes-devkit cannot index these tables ({type(error).__name__}: {error}), and no "
            "table breaks the schema the package checks"
        ) from error
    check_tables(nusc)
    return nusc
