"""What the wire records and the scenario file's tables share: the id types, the
building blocks of a table (:class:`Table`, :func:`one_of`, :func:`says` and :func:`said`
for what a type cannot say), and msgspec's :class:`msgspec.ValidationError` said as one
line, ``dotted.path: expected …, found …``.

msgspec says what it expected and where (``$.followers[1].x0``, ``$.weights[...]``,
```key` in `$.weights```); :func:`explain` walks the document along that path to name
each step (a mapping's entry by its key, a table in a list by its ``id``: the scenario's
agents) and to say what it found there.
"""

from __future__ import annotations

import functools
import re
import reprlib
import typing
from collections.abc import Callable
from typing import Annotated, Any, Final

import msgspec
from msgspec import Meta

#: an agent id, or swarm name; (?!\n): Python's $ matches before a final newline, ECMA's not
ID_PATTERN: Final = r"^[A-Za-z][A-Za-z0-9_\-]{0,63}$(?!\n)"
ID_TEXT: Final = "an id (a letter, then letters, digits, _ or -)"
Id = Annotated[str, Meta(pattern=ID_PATTERN)]  # a scenario table's: msgspec matches it
#: a wire record's: the same JSON Schema (``type`` given too, for the same key order), but
#: matched by the decoder through :func:`check_ids` -- msgspec would run Python's ``re`` on
#: every id and every key of ``weights`` of every record, most of a telemetry's decode
WireId = Annotated[str, Meta(extra_json_schema={"type": "string", "pattern": ID_PATTERN})]
_ID_RE: Final = re.compile(ID_PATTERN)
_MATCHED: Final[set[str]] = set()  # ids that matched ID_PATTERN: a swarm's, matched once each
_MAX_MATCHED: Final = 1 << 16
Positive = Annotated[float, Meta(gt=0)]
NonNegative = Annotated[float, Meta(ge=0)]
Pair = tuple[float, float]
_WORDS: Final = {"float": "a number", "int": "an integer", "str": "a string", "array": "a list",
                 "object": "a table", "bool": "true or false"}


class Table(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One table of a scenario file: a field per key; any other key is an error. (Each
    subclass says ``frozen=True`` again for mypy; msgspec inherits it.)"""


def one_of(*options: str) -> Meta:
    """A string that is one of ``options`` (a pattern: msgspec's error then lists them)."""
    return Meta(pattern=f"^({'|'.join(options)})$")


def says(**extra: Any) -> Meta:
    """What a key's type cannot say, for a check by hand (:func:`said`)."""
    return Meta(extra=extra)


def explain(exc: msgspec.ValidationError, doc: Any, check: Callable[[Any], object]) -> str:
    """``exc`` (raised on ``doc``) as ``path: expected …, found …``, ``unknown key 'path'``
    or ``missing key 'path'``. ``check(doc)`` validates a document as the one that raised
    (on a copy whose mappings it narrows, to find the entry that fails); ``doc`` is
    ``msgspec.UNSET`` where it cannot be read. Never raises."""
    text, _, at = str(exc).partition(" - at ")
    on_key = at.startswith("`key` in ")
    path, node = "", doc
    steps = re.findall(r"\.(\w+)|\[(\d+|\.\.\.)\]", at.rpartition("$")[2])
    for i, (name, index) in enumerate(steps + [("", "...")] * on_key):
        if index != "...":
            node = _step(node, name or int(index))
            keyed = isinstance(node, dict) and isinstance(node.get("id"), str) and not name
            path += f".{name}" if name else f".{node['id']}" if keyed else f"[{index}]"
            if name == "id" and isinstance(node, str) and path.endswith(f".{node}.id"):
                path = f"{path.removesuffix(f'.{node}.id')} key {node!r}"  # the table's key
        elif (key := _failing(doc, node, check, at)) is msgspec.UNSET:
            node = msgspec.UNSET
        elif on_key and i == len(steps):  # the key itself fails
            path, node = f"{path} key {key!r}", key
        else:
            path, node = f"{path}.{key}", node[key]
    path = path.lstrip(".")
    if exc.__cause__ is not None:  # raised by a dec_hook: its message says it all
        return f"{path}: {exc.__cause__}"
    if m := re.match(r"Object (contains unknown|missing required) field `(\w+)`", text):
        word = "unknown" if m[1].startswith("contains") else "missing"
        return f"{word} key {f'{path}.{m[2]}'.lstrip('.')!r}"
    if not (m := re.fullmatch(r"Expected `([^`]+)`(.*?)(?:, got .*)?", text)):
        return f"{path or 'document'}: {text[:1].lower()}{text[1:]}"
    kinds = " or ".join(_WORDS.get(k, k) for k in m[1].split(" | ") if k != "null")
    bound = re.sub(r"-?\d+\.\d+", lambda x: f"{float(x[0]):g}", m[2].strip())
    if choices := re.fullmatch(r"matching regex '\^\((.*)\)\$'", bound):
        expected = "one of " + ", ".join(choices[1].split("|"))
    elif bound == f"matching regex {ID_PATTERN!r}":
        expected = ID_TEXT
    else:
        expected = f"{kinds} {bound}" if bound.startswith(("of", "matching")) else bound or kinds
    found = "" if node is msgspec.UNSET else f", found {reprlib.repr(node)}"
    return f"{path or 'document'}: expected {expected}{found}"


@functools.cache
def said(cls: type, what: str) -> dict[str, Any]:
    """``{field: value}`` for each field of struct ``cls`` whose type carries
    ``says(what=value)`` (or ``Meta(extra=…)``): what the type cannot say."""
    return {f.name: m.extra[what] for f in msgspec.structs.fields(cls)
            for m in getattr(f.type, "__metadata__", ()) if what in (m.extra or {})}


def _step(node: Any, at: str | int) -> Any:
    try:
        return node[at]
    except (KeyError, IndexError, TypeError):
        return msgspec.UNSET


def _failing(doc: Any, mapping: Any, check: Callable[[Any], object], at: str) -> Any:
    """The first key of ``mapping`` (inside ``doc``) that alone still fails ``at``."""
    for key, value in list(mapping.items()) if isinstance(mapping, dict) else ():
        mapping.clear()
        mapping[key] = value
        try:
            check(doc)
        except msgspec.ValidationError as exc:
            if str(exc).partition(" - at ")[2] == at:
                return key
    return msgspec.UNSET


def is_id(value: str) -> bool:
    """Whether ``value`` matches :data:`ID_PATTERN`; one that does is remembered (up to
    65,536; then they are forgotten and matched again), so the next look is a set's."""
    if value in _MATCHED:
        return True
    if not _ID_RE.match(value):
        return False
    if len(_MATCHED) >= _MAX_MATCHED:
        _MATCHED.clear()
    _MATCHED.add(value)
    return True


def checked_id(value: str, field: str, error: type[Exception]) -> str:
    """``value`` if it is an id, else ``error`` naming ``field``."""
    if not is_id(value):
        raise error(f"{field}: expected an agent id, found {value!r}")
    return value


@functools.cache
def id_fields(cls: type) -> tuple[tuple[str, bool], ...]:
    """``(field, keyed)`` for each field of struct ``cls`` that is a :data:`WireId`
    (``keyed`` False) or a mapping whose keys are (True)."""
    return tuple((f.name, typing.get_origin(f.type) is dict)
                 for f in msgspec.structs.fields(cls)
                 if WireId in (f.type, *typing.get_args(f.type)[:1]))


def check_ids(rec: msgspec.Struct, error: type[Exception]) -> None:
    """``error`` saying what :func:`explain` would of the first of ``rec``'s ids
    (:func:`id_fields`) that is not an id (``agent_id: expected an id …, found …``,
    ``weights key 'x': …``); nothing if each is one."""
    for name, keyed in id_fields(type(rec)):
        value = getattr(rec, name)
        if keyed:
            if not _MATCHED.issuperset(value):
                for k in value:
                    if not is_id(k):
                        raise error(f"{name} key {k!r}: expected {ID_TEXT}, found "
                                    f"{reprlib.repr(k)}")
        elif value not in _MATCHED and not is_id(value):
            raise error(f"{name}: expected {ID_TEXT}, found {reprlib.repr(value)}")
