"""The matrix file of ``teleop matrix``: axes, exclusions, expectations.

A matrix file is TOML. It names a base scenario, declares *axes* (each a list of
labelled values, each value a set of scenario overrides), and the matrix is the
cartesian product of the axes: one scenario, one *cell*, per combination::

    [matrix]
    name = "default"            # free text, used in the outputs
    description = "..."         # optional
    base = "scenarios/sec4_6.toml"   # optional base scenario, relative to this file
    duration = 10.0             # scenario.duration of every cell [s]
    seed = 1                    # scenario.seed of every cell (the same for all cells,
                                #   so schemes are compared on the same delays and
                                #   losses; a `seed` axis varies it)
    allow_unstable = true       # default true: run tunings that fail their start-up
                                #   check, so unstable cells are measured (the row's
                                #   `certified` column says which were certified)

    [base]                      # optional inline scenario tables, on top of `base`
    master.operator = { hold_time = 3.0 }

    [[axis.scheme]]             # one [[axis.NAME]] entry per value, in order
    label = "none"              # [A-Za-z0-9.+-] words joined by single "_"
    set = { scheme = { name = "none" } }
    [[axis.scheme]]
    label = "tdp"
    set = { scheme = { name = "tdp" } }
    optional = true             # not installed yet: skip its cells, say so

    [[axis.delay]]
    label = "var20-200"
    set = { "channel.delay" = { kind = "variable", d_min = 0.02, d_max = 0.2 } }

    [[exclude]]                 # cells left out, with the reason
    where = { scheme = "none", delay = ["d200", "var20-200"] }
    reason = "..."

    [[expect]]                  # checked on the results; a violation fails the run
    where = { scheme = "llewellyn", env = "Ke6e3" }
    stable = true
    max_contact_force_below = 50.0
    reason = "thesis Sec. 4.6, Fig. 4.4"

Axes (a fixed vocabulary; each may set only the scenario keys listed, so that an
axis means what its name says and the report can read it):

====================  ==================================================================
``scheme``            ``scheme``, ``impedance``, ``scenario.allow_unstable``
``delay``             ``channel.master_to_slave.delay``, ``channel.slave_to_master.delay``
``loss``              ``channel.master_to_slave.loss``, ``channel.slave_to_master.loss``
``env``               ``slave.environment``
``station``           ``master.kind|rate|substep|options``, ``slave.kind|rate|substep|options``,
                      ``scenario.dof``
``operator``          ``master.operator``
``seed``              ``scenario.seed``
====================  ==================================================================

``set`` is a partial scenario document: keys may be dotted (quote them:
``"slave.environment.stiffness" = 600``) or nested tables; nested tables merge key
by key, except the model tables ``scheme``, ``delay``, ``loss`` and ``options``,
which replace the base's whole. ``channel.delay`` and ``channel.loss`` set both
directions at once (each direction still draws from its own seed). The channel
models' keys are those of :mod:`teleop.channel.delay` and :mod:`teleop.channel.loss`;
a trace file's ``path`` is relative to the matrix file (or, in the base scenario,
to that file). Two axes may not set the same key.

Cell labels join the axes' value labels with ``__`` in the order the axes appear
in the file (``llewellyn__var20-200__loss0__Ke6e3``). Every cell runs in lockstep
(``scenario.clock`` is forced), named ``MATRIX:CELL``.

``where`` tables (of ``exclude`` and ``expect``) map axis names to a label or a list
of labels; a cell matches when it has one of the listed labels on every axis named
(an empty or missing ``where`` matches every cell). An ``expect`` entry holds
conditions on the row's columns (:data:`teleop.matrix.cell.COLUMNS`):
``NAME = true|false`` for the boolean columns (``stable``, ``finite``,
``certified``), ``NAME = N`` for an exact value, ``NAME_below = X`` (strictly less)
and ``NAME_above = X`` (strictly greater) for numeric ones. A failed cell, and a
value that is n/a or not finite, violate every condition on it.

``optional = true`` on an axis value tolerates exactly one error: the value names a
scheme or station kind that is not in its registry (``teleop.channel.schemes``,
``teleop.master.station``, ``teleop.slave.station``); its cells are then skipped and
the outputs list it as missing. Any other problem, optional or not, is an error.

Everything is checked when the file is loaded, before any cell runs: every cell's
scenario is built with :func:`~teleop.common.scenario.config.scenario_from_dict`, and a
problem raises :class:`MatrixError` (a ConfigError) naming the file, the entry
(``axis.delay[2] 'trace'``) and the scenario key.
"""

from __future__ import annotations

import copy
import itertools
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from teleop.common.errors import ConfigError
from teleop.common.runtime.scenario import scenario_from_dict
from teleop.common.scenario.config import Scenario, parse_override
from teleop.matrix.cell import COLUMNS

__all__ = [
    "AXES",
    "AxisValue",
    "Cell",
    "Condition",
    "Exclusion",
    "Expectation",
    "ExpectationResult",
    "Matrix",
    "MatrixError",
    "check_expectations",
    "load_matrix",
    "matches",
]

_DIRS = ("master_to_slave", "slave_to_master")

#: axis name -> the scenario key prefixes its values may set
AXES: dict[str, tuple[str, ...]] = {
    "scheme": ("scheme", "impedance", "scenario.allow_unstable"),
    "delay": tuple(f"channel.{d}.delay" for d in _DIRS),
    "loss": tuple(f"channel.{d}.loss" for d in _DIRS),
    "env": ("slave.environment",),
    "station": tuple(f"{r}.{k}" for r in ("master", "slave") for k in ("kind", "rate", "substep", "options"))
    + ("scenario.dof",),
    "operator": ("master.operator",),
    "seed": ("scenario.seed",),
}

#: tables whose value replaces the base's whole (as in the scenario loader)
_RAW = frozenset({"scheme", "options", "delay", "loss"})
_LABEL = re.compile(r"^[A-Za-z0-9.+-]+(_[A-Za-z0-9.+-]+)*$")
_MATRIX_KEYS = {"name", "description", "base", "duration", "seed", "allow_unstable"}
_TOP_KEYS = {"matrix", "base", "axis", "exclude", "expect"}

Path_ = tuple[str, ...]


class MatrixError(ConfigError):
    """A matrix file is malformed.

    Attributes:
        key: where in the matrix file (``axis.delay[2]``), and the scenario key when
            the problem is a scenario value.
    """


# ---------------------------------------------------------------------------------------
# Data.

@dataclass(frozen=True)
class AxisValue:
    """One value of an axis.

    Attributes:
        axis: axis name.
        index: position in the axis.
        label: readable label.
        leaves: the overrides, as (scenario key path, value) pairs.
        optional: skip (not fail) when its scheme or station kind is not installed.
        note: free text.
    """

    axis: str
    index: int
    label: str
    leaves: tuple[tuple[Path_, Any], ...]
    optional: bool = False
    note: str = ""

    @property
    def where(self) -> str:
        """Its place in the matrix file, for messages."""
        return f"axis.{self.axis}[{self.index}] {self.label!r}"


def matches(where: Mapping[str, Sequence[str]], axes: Mapping[str, str]) -> bool:
    """Whether a cell with axis labels ``axes`` matches a ``where`` table."""
    return all(axes.get(axis) in labels for axis, labels in where.items())


@dataclass(frozen=True)
class Exclusion:
    """An ``[[exclude]]`` entry: the cells it matches are not run."""

    index: int
    where: Mapping[str, tuple[str, ...]]
    reason: str


@dataclass(frozen=True)
class Condition:
    """One condition of an expectation on a row column.

    Attributes:
        key: as written (``max_contact_force_below``).
        column: the row column.
        op: ``"=="``, ``"<"`` or ``">"``.
        value: the bound or the wanted value.
    """

    key: str
    column: str
    op: str
    value: Any

    def violation(self, row: Mapping[str, Any]) -> str | None:
        """None if the row meets the condition, else what it got."""
        if row.get("status") != "ok":
            return f"{self.key}: cell {row.get('status')} ({row.get('error', '')})"
        got = row.get(self.column)
        if got is None:
            return f"{self.key}: {self.column} is n/a"
        if isinstance(got, float) and not math.isfinite(got) and self.op != "==":
            return f"{self.key}: {self.column} = {got}"
        ok = {"==": lambda: got == self.value, "<": lambda: got < self.value,
              ">": lambda: got > self.value}[self.op]()
        if ok:
            return None
        want = {"==": "", "<": "< ", ">": "> "}[self.op]
        return f"{self.column} = {_fmt(got)}, want {want}{_fmt(self.value)}"


def _fmt(x: Any) -> str:
    if isinstance(x, bool) or not isinstance(x, float):
        return str(x).lower() if isinstance(x, bool) else str(x)
    return f"{x:.4g}"


@dataclass(frozen=True)
class Expectation:
    """An ``[[expect]]`` entry: conditions every matching cell must meet."""

    index: int
    where: Mapping[str, tuple[str, ...]]
    conditions: tuple[Condition, ...]
    reason: str = ""

    def describe(self) -> str:
        """``where`` and conditions as one line."""
        w = ", ".join(f"{a}={'|'.join(v)}" for a, v in self.where.items()) or "every cell"
        c = ", ".join(f"{k.key} = {_fmt(k.value)}" for k in self.conditions)
        return f"expect[{self.index}] ({w}): {c}"


@dataclass(frozen=True)
class Cell:
    """One cell: a combination of axis values and its validated scenario.

    Attributes:
        index: position in the expanded matrix (excluded cells not counted).
        label: axis labels joined by ``__``.
        axes: axis -> label.
        data: the scenario document.
        scenario: the validated scenario.
    """

    index: int
    label: str
    axes: Mapping[str, str]
    data: Mapping[str, Any]
    scenario: Scenario


@dataclass
class Matrix:
    """A loaded, validated and expanded matrix file.

    Attributes:
        path: the matrix file.
        name: ``[matrix] name``.
        description: ``[matrix] description``.
        base_dir: directory of the matrix file (relative paths are taken from it).
        axes: axis -> its values, in file order.
        exclusions: the ``[[exclude]]`` entries.
        expectations: the ``[[expect]]`` entries.
        cells: the cells to run.
        excluded: (label, axes, reason) of each excluded cell.
        skipped: (axis value, reason) of each optional value left out.
        settings: duration, seed and allow_unstable applied to every cell.
    """

    path: Path
    name: str
    description: str
    base_dir: Path
    axes: dict[str, list[AxisValue]]
    exclusions: list[Exclusion]
    expectations: list[Expectation]
    cells: list[Cell] = field(default_factory=list)
    excluded: list[tuple[str, dict[str, str], str]] = field(default_factory=list)
    skipped: list[tuple[AxisValue, str]] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)

    def labels(self, axis: str) -> list[str]:
        """The labels of an axis, in file order (skipped values included)."""
        return [v.label for v in self.axes.get(axis, [])]

    @property
    def missing_schemes(self) -> list[str]:
        """Scheme names of skipped ``scheme`` values (not in the registry)."""
        out = []
        for value, _ in self.skipped:
            if value.axis == "scheme":
                for path, v in value.leaves:
                    if path == ("scheme",) and isinstance(v, Mapping):
                        out.append(str(v.get("name")))
                    elif path == ("scheme", "name"):
                        out.append(str(v))
        return out


# ---------------------------------------------------------------------------------------
# Parsing.

def _err(path: Path, where: str, message: str) -> MatrixError:
    return MatrixError(f"{path.name}: {where}" if where else path.name, message)


def _split(key: str, where: str, path: Path) -> Path_:
    parts = tuple(p.strip() for p in key.split("."))
    if not all(parts):
        raise _err(path, where, f"empty part in key {key!r}")
    return parts


def _leaves(table: Mapping[str, Any], where: str, path: Path, prefix: Path_ = ()) -> list[tuple[Path_, Any]]:
    """Flattens a ``set`` table into (key path, value) pairs, stopping at model tables
    and expanding the ``channel.delay`` / ``channel.loss`` shorthands."""
    out: list[tuple[Path_, Any]] = []
    for key, value in table.items():
        p = prefix + _split(str(key), where, path)
        if isinstance(value, Mapping) and p[-1] not in _RAW and p not in (("channel", "delay"), ("channel", "loss")):
            out.extend(_leaves(value, where, path, p))
            continue
        if len(p) >= 2 and p[0] == "channel" and p[1] in ("delay", "loss"):
            out.extend(((p[0], d, *p[1:]), copy.deepcopy(value)) for d in _DIRS)
        else:
            out.append((p, value))
    return out


def _allowed(axis: str, p: Path_) -> bool:
    return any(p[:len(q)] == q for q in (tuple(a.split(".")) for a in AXES[axis]))


def _put(doc: dict[str, Any], p: Path_, value: Any, where: str, path: Path) -> None:
    node = doc
    for i, part in enumerate(p[:-1]):
        nxt = node.get(part)
        if nxt is None:
            nxt = node[part] = {}
        elif not isinstance(nxt, dict):
            raise _err(path, where, f"{'.'.join(p)}: {'.'.join(p[:i + 1])} is not a table")
        node = nxt
    node[p[-1]] = copy.deepcopy(value)


def _merge_doc(base: dict[str, Any], leaves: Sequence[tuple[Path_, Any]], where: str, path: Path) -> None:
    for p, v in leaves:
        _put(base, p, v, where, path)


def _resolve_paths(doc: dict[str, Any], base_dir: Path) -> None:
    """Makes relative trace-file paths of the channel models absolute."""
    channel = doc.get("channel")
    if not isinstance(channel, dict):
        return
    for d in _DIRS:
        delay = channel.get(d, {}).get("delay") if isinstance(channel.get(d), dict) else None
        if isinstance(delay, dict) and isinstance(delay.get("path"), str):
            p = Path(delay["path"])
            if not p.is_absolute():
                delay["path"] = str((base_dir / p).resolve())


def _read_toml(file: Path, what: str) -> dict[str, Any]:
    if not file.is_file():
        raise MatrixError(str(file), f"{what} not found")
    try:
        return tomllib.loads(file.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise MatrixError(str(file), f"TOML syntax error: {exc}") from exc


def _where(raw: Any, axes: Mapping[str, list[AxisValue]], where: str, path: Path) -> dict[str, tuple[str, ...]]:
    if raw is None:
        return {}
    if not isinstance(raw, Mapping):
        raise _err(path, f"{where}.where", "must be a table of axis = label(s)")
    out = {}
    for axis, labels in raw.items():
        if axis not in axes:
            raise _err(path, f"{where}.where.{axis}",
                       f"no such axis in this matrix; axes: {', '.join(axes)}")
        items = [labels] if isinstance(labels, str) else labels
        if not isinstance(items, list) or not items or not all(isinstance(x, str) for x in items):
            raise _err(path, f"{where}.where.{axis}", "must be a label or a non-empty list of labels")
        known = [v.label for v in axes[axis]]
        for x in items:
            if x not in known:
                raise _err(path, f"{where}.where.{axis}",
                           f"no value labelled {x!r} on axis {axis!r}; labels: {', '.join(known)}")
        out[axis] = tuple(items)
    return out


_BOOL_COLUMNS = {c.name for c in COLUMNS if c.kind == "bool"}
_NUM_COLUMNS = {c.name for c in COLUMNS if c.kind in ("int", "float")}


def _conditions(entry: Mapping[str, Any], where: str, path: Path) -> tuple[Condition, ...]:
    out = []
    for key, value in entry.items():
        if key in ("where", "reason", "note"):
            continue
        if key in _BOOL_COLUMNS:
            if not isinstance(value, bool):
                raise _err(path, f"{where}.{key}", f"must be true or false, got {value!r}")
            out.append(Condition(key, key, "==", value))
            continue
        column, op = key, "=="
        if key.endswith("_below") and key[:-6] in _NUM_COLUMNS:
            column, op = key[:-6], "<"
        elif key.endswith("_above") and key[:-6] in _NUM_COLUMNS:
            column, op = key[:-6], ">"
        elif key not in _NUM_COLUMNS:
            known = sorted(_BOOL_COLUMNS) + sorted(_NUM_COLUMNS)
            raise _err(path, f"{where}.{key}",
                       "unknown condition; conditions: " + ", ".join(known)
                       + " (numeric ones also as NAME_below / NAME_above)")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _err(path, f"{where}.{key}", f"must be a number, got {value!r}")
        out.append(Condition(key, column, op, value))
    if not out:
        raise _err(path, where, "an expectation needs at least one condition (e.g. stable = true)")
    return tuple(out)


def _axis_values(name: str, raw: Any, path: Path) -> list[AxisValue]:
    where = f"axis.{name}"
    if name not in AXES:
        raise _err(path, where, f"unknown axis {name!r}; known: {', '.join(AXES)}")
    if not isinstance(raw, list):
        raise _err(path, where, "must be an array of tables ([[axis.NAME]] entries)")
    if not raw:
        raise _err(path, where, "empty axis: give it at least one value")
    values: list[AxisValue] = []
    seen: set[str] = set()
    for i, entry in enumerate(raw):
        w = f"{where}[{i}]"
        if not isinstance(entry, Mapping):
            raise _err(path, w, "must be a table with label and set")
        extra = sorted(set(entry) - {"label", "set", "optional", "note"})
        if extra:
            raise _err(path, f"{w}.{extra[0]}", "unknown key; known: label, set, optional, note")
        label = entry.get("label")
        if not isinstance(label, str) or not _LABEL.match(label):
            raise _err(path, f"{w}.label", "needs a label of letters, digits and . + - "
                       f"(words joined by single _), got {label!r}")
        if label in seen:
            raise _err(path, f"{w}.label", f"duplicate label {label!r} on axis {name!r}")
        seen.add(label)
        w = f"{w} {label!r}"
        table = entry.get("set", {})
        if not isinstance(table, Mapping):
            raise _err(path, f"{w}.set", "must be a table of scenario overrides")
        leaves = _leaves(table, f"{w}.set", path)
        for p, _ in leaves:
            if not _allowed(name, p):
                raise _err(path, f"{w}.set", f"key {'.'.join(p)} is not for axis {name!r}; "
                           f"it may set: {', '.join(AXES[name])}")
        optional = entry.get("optional", False)
        if not isinstance(optional, bool):
            raise _err(path, f"{w}.optional", "must be true or false")
        values.append(AxisValue(name, i, label, tuple(leaves), optional, str(entry.get("note", ""))))
    return values


def _check_overlaps(axes: Mapping[str, list[AxisValue]], path: Path) -> None:
    owner: dict[Path_, AxisValue] = {}
    for values in axes.values():
        for v in values:
            for p, _ in v.leaves:
                for q, other in owner.items():
                    if other.axis != v.axis and (p[:len(q)] == q or q[:len(p)] == p):
                        raise _err(path, v.where, f"sets {'.'.join(p)}, which {other.where} sets "
                                   "too: two axes may not set the same key")
                owner.setdefault(p, v)


def _base_document(data: Mapping[str, Any], path: Path, base_dir: Path,
                   overrides: Sequence[str]) -> tuple[dict[str, Any], dict[str, Any]]:
    m = data.get("matrix", {})
    if not isinstance(m, Mapping):
        raise _err(path, "matrix", "must be a table")
    extra = sorted(set(m) - _MATRIX_KEYS)
    if extra:
        raise _err(path, f"matrix.{extra[0]}", f"unknown key; known: {', '.join(sorted(_MATRIX_KEYS))}")
    doc: dict[str, Any] = {}
    if "base" in m:
        if not isinstance(m["base"], str):
            raise _err(path, "matrix.base", "must be the path of a scenario TOML file")
        bfile = Path(m["base"])
        bfile = bfile if bfile.is_absolute() else base_dir / bfile
        doc = _read_toml(bfile, "matrix.base: base scenario file")
        _resolve_paths(doc, bfile.resolve().parent)
    inline = data.get("base", {})
    if not isinstance(inline, Mapping):
        raise _err(path, "base", "must be a table of scenario tables")
    _merge_doc(doc, _leaves(inline, "base", path), "base", path)
    settings: dict[str, Any] = {"allow_unstable": True}
    for key in ("duration", "seed", "allow_unstable"):
        if key in m:
            settings[key] = m[key]
    d = settings.get("duration", 1.0)
    if isinstance(d, bool) or not isinstance(d, (int, float)) or not d > 0 or not math.isfinite(d):
        raise _err(path, "matrix.duration", f"must be a positive number of seconds, got {d!r}")
    if "seed" in settings and (isinstance(settings["seed"], bool) or not isinstance(settings["seed"], int)):
        raise _err(path, "matrix.seed", f"must be an integer, got {settings['seed']!r}")
    if not isinstance(settings["allow_unstable"], bool):
        raise _err(path, "matrix.allow_unstable", "must be true or false")
    for key in ("name", "description"):
        if key in m and not isinstance(m[key], str):
            raise _err(path, f"matrix.{key}", "must be a string")
    scen = doc.setdefault("scenario", {})
    if not isinstance(scen, dict):
        raise _err(path, "base.scenario", "must be a table")
    scen.update(settings)
    for text in overrides:
        keys, value = parse_override(text)
        _merge_doc(doc, _leaves({".".join(keys): value}, f"--set {text}", path), f"--set {text}", path)
    return doc, settings


def _blame(exc: ConfigError, cell_axes: Mapping[str, AxisValue]) -> str:
    """The matrix entry whose override the failing scenario key comes from."""
    key = tuple(exc.key.split(".")) if exc.key else ()
    for v in cell_axes.values():
        for p, _ in v.leaves:
            if key[:len(p)] == p or p[:len(key)] == key:
                return v.where
    return "base"


def _registry_error(exc: ConfigError) -> bool:
    """A scheme or station kind that is not in its registry (what optional tolerates)."""
    return exc.key in ("scheme.name", "master.kind", "slave.kind") and "unknown" in str(exc)


def _check_stations(sc: Scenario) -> None:
    from teleop.master.station import MASTER_STATIONS
    from teleop.slave.station import SLAVE_STATIONS

    for role, registry in (("master", MASTER_STATIONS), ("slave", SLAVE_STATIONS)):
        kind = getattr(sc, role).kind
        if kind not in registry:
            raise ConfigError(f"{role}.kind", f"unknown station kind {kind!r}; known: {', '.join(sorted(registry))}")


def load_matrix(path: str | Path, overrides: Sequence[str] = ()) -> Matrix:
    """Loads, validates and expands a matrix file.

    Args:
        path: the matrix TOML file.
        overrides: ``KEY=VALUE`` scenario overrides applied to the base of every cell
            (after ``[matrix]`` settings, before the axes).

    Raises:
        MatrixError: the first problem found, naming where it is.
    """
    path = Path(path)
    data = _read_toml(path, "matrix file")
    base_dir = path.resolve().parent
    extra = sorted(set(data) - _TOP_KEYS)
    if extra:
        raise _err(path, extra[0], f"unknown table; known: {', '.join(sorted(_TOP_KEYS))}")
    m = data.get("matrix", {})
    base_doc, settings = _base_document(data, path, base_dir, overrides)
    raw_axes = data.get("axis", {})
    if not isinstance(raw_axes, Mapping) or not raw_axes:
        raise _err(path, "axis", "no axes: declare at least one [[axis.NAME]] value; "
                   f"axes: {', '.join(AXES)}")
    axes = {name: _axis_values(name, raw, path) for name, raw in raw_axes.items()}
    _check_overlaps(axes, path)
    exclusions = []
    for i, entry in enumerate(_entries(data, "exclude", path)):
        extra = sorted(set(entry) - {"where", "reason"})
        if extra:
            raise _err(path, f"exclude[{i}].{extra[0]}", "unknown key; known: where, reason")
        reason = entry.get("reason")
        if not isinstance(reason, str) or not reason.strip():
            raise _err(path, f"exclude[{i}].reason", "an exclusion states its reason")
        exclusions.append(Exclusion(i, _where(entry.get("where"), axes, f"exclude[{i}]", path), reason))
    expectations = []
    for i, entry in enumerate(_entries(data, "expect", path)):
        expectations.append(Expectation(i, _where(entry.get("where"), axes, f"expect[{i}]", path),
                                        _conditions(entry, f"expect[{i}]", path),
                                        str(entry.get("reason", entry.get("note", "")))))
    name = m.get("name", path.stem)
    matrix = Matrix(path=path, name=str(name), description=str(m.get("description", "")),
                    base_dir=base_dir, axes=axes, exclusions=exclusions, expectations=expectations,
                    settings=settings)
    _expand(matrix, base_doc)
    return matrix


def _entries(data: Mapping[str, Any], key: str, path: Path) -> list[Mapping[str, Any]]:
    raw = data.get(key, [])
    if not isinstance(raw, list) or not all(isinstance(e, Mapping) for e in raw):
        raise _err(path, key, f"must be an array of tables ([[{key}]] entries)")
    return raw


def _expand(matrix: Matrix, base_doc: dict[str, Any]) -> None:
    """Builds every cell's scenario (the validation), applying exclusions and optional
    values."""
    path = matrix.path
    names = list(matrix.axes)
    skipped: dict[tuple[str, str], str] = {}
    for combo in itertools.product(*(matrix.axes[n] for n in names)):
        by_axis = dict(zip(names, combo, strict=True))
        labels = {n: v.label for n, v in by_axis.items()}
        label = "__".join(v.label for v in combo)
        if any((v.axis, v.label) in skipped for v in combo):
            continue
        reason = next((e.reason for e in matrix.exclusions if matches(e.where, labels)), None)
        if reason is not None:
            matrix.excluded.append((label, labels, reason))
            continue
        doc = copy.deepcopy(base_doc)
        for v in combo:
            _merge_doc(doc, v.leaves, v.where, path)
        _resolve_paths(doc, matrix.base_dir)
        scen = doc.setdefault("scenario", {})
        scen["clock"] = "lockstep"
        scen["name"] = f"{matrix.name}:{label}"
        try:
            sc = scenario_from_dict(doc, base_dir=matrix.base_dir)
            _check_stations(sc)
        except ConfigError as exc:
            culprit = _blame(exc, by_axis)
            value = next((v for v in combo if v.where == culprit), None)
            if value is not None and value.optional and _registry_error(exc):
                skipped[(value.axis, value.label)] = str(exc)
                matrix.skipped.append((value, str(exc)))
                continue
            raise _err(path, f"{culprit} (cell {label})", str(exc)) from exc
        matrix.cells.append(Cell(len(matrix.cells), label, labels, doc, sc))
    # cells built (or excluded) before an optional value was found missing
    def live(axes: Mapping[str, str]) -> bool:
        return not any((a, lab) in skipped for a, lab in axes.items())

    matrix.cells = [c for c in matrix.cells if live(c.axes)]
    matrix.excluded = [e for e in matrix.excluded if live(e[1])]
    matrix.cells = [Cell(i, c.label, c.axes, c.data, c.scenario) for i, c in enumerate(matrix.cells)]
    if not matrix.cells:
        raise _err(path, "", "no cell left to run (every combination excluded or skipped)")


@dataclass
class ExpectationResult:
    """How one expectation fared.

    Attributes:
        expectation: the entry.
        checked: cells it applied to (run, not excluded or skipped).
        violations: (cell label, what failed) of each violating cell.
    """

    expectation: Expectation
    checked: int
    violations: list[tuple[str, list[str]]]

    @property
    def ok(self) -> bool:
        """No violation."""
        return not self.violations


def check_expectations(matrix: Matrix, rows: Sequence[Mapping[str, Any]]) -> list[ExpectationResult]:
    """Checks every expectation of the matrix on the result rows."""
    out = []
    for e in matrix.expectations:
        checked = 0
        violations = []
        for row in rows:
            axes = {a: row.get(a) for a in matrix.axes}
            if not matches(e.where, axes):  # type: ignore[arg-type]
                continue
            checked += 1
            bad = [msg for c in e.conditions if (msg := c.violation(row)) is not None]
            if bad:
                violations.append((str(row["cell"]), bad))
        out.append(ExpectationResult(e, checked, violations))
    return out
