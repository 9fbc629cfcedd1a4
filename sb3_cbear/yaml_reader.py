"""The one YAML reader of the package: hyperparameter files, search-space files and ``-params`` values.

PyYAML's ``safe_load`` runs no code but trusts its input in other ways, each of which a user met:

- a repeated key keeps the last value without a word (a second ``bear:`` block shadowing the first), so a repeated
  key is refused at any depth, naming the key, the file and the line;
- an alias bomb (``billion laughs``) is a few hundred bytes whose value expands to billions of items once walked
  (by ``repr`` in an error message), so a document may hold at most :data:`MAX_ALIASES` aliases and at most
  :data:`MAX_NODES` values, counted with its aliases expanded too;
- deep nesting makes PyYAML's look-ahead quadratic and its composer recurse, so at most :data:`MAX_DEPTH` levels;
- a large file takes minutes to parse, so a file may hold at most :data:`MAX_FILE_BYTES` and a ``-params`` value
  at most :data:`MAX_TEXT_CHARS` characters;
- YAML 1.1's scalar rules read ``1:30`` as 90, ``yes`` / ``on`` as true and ``012`` as 10, but ``1e-5`` as a string,
  so the scalars are read by the YAML 1.2 core schema: ``1e-5``, ``1.0e-3``, ``.5`` and ``.inf`` are floats,
  decimal, ``0o`` and ``0x`` integers are ints, only ``true`` / ``false`` (``True``, ``TRUE``, ...) are booleans,
  ``null``, ``~`` and the empty value are None, and everything else (``1:30``, ``yes``, ``2024-01-01``) a string.

Merge keys (``<<: *defaults``, which rl-zoo's files use) are kept: a key given by a merge and again beside it is
the merge's documented override, not a repeat.
"""

from __future__ import annotations

import os
import re
from typing import Any

import yaml

from sb3_cbear.common.messages import short_repr, shorten

MAX_FILE_BYTES = 1 << 20  # 1 MiB: a hyperparameter or search-space file is a few KB
MAX_TEXT_CHARS = 10_000  # one -params value, e.g. policy_kwargs:{net_arch: [256, 256]}
MAX_ALIASES = 100  # rl-zoo's files use a handful (one <<: *defaults per env)
MAX_NODES = 10_000  # values, counted as parsed and again with the aliases expanded; a packaged file holds < 200
MAX_DEPTH = 64  # nesting levels; PyYAML's composer recurses once per level


class YAMLReadError(ValueError):
    """A YAML document refused: not YAML, over a cap, or a repeated key. The message is one line and names the
    source (the file, or ``-params: key K``) and, where there is one, the line."""


class _Refused(yaml.MarkedYAMLError):
    """The loader's own refusal (a cap, a repeated key, a scalar its tag does not fit), at the node it is about."""

    def __init__(self, problem: str, mark: yaml.Mark) -> None:
        super().__init__(problem=problem, problem_mark=mark)


_TAG = "tag:yaml.org,2002:"
# the YAML 1.2 core schema's patterns (https://yaml.org/spec/1.2.2/#1032-tag-resolution)
_CORE_BOOL = re.compile(r"true|True|TRUE|false|False|FALSE")
_CORE_INT = re.compile(r"[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+")
_CORE_FLOAT = re.compile(r"[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?|[-+]?(\.inf|\.Inf|\.INF)|\.nan|\.NaN|\.NAN")
_KEPT_RESOLVERS = {_TAG + "null", _TAG + "merge"}  # SafeLoader's null (~, null, empty) is 1.2's; merge is kept


class StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` with the YAML 1.2 core schema's scalars, repeated keys refused and the aliases, the
    expanded size and the depth of a document capped (see the module docstring). One loader reads one document."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._aliases = 0
        self._nodes = 0
        self._depth = 0
        self._keys_checked: set[int] = set()  # ids of the mapping nodes whose keys were checked

    # ------------------------------------------------------------------ composing: the caps
    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node:
        self._nodes += 1
        if self._nodes > MAX_NODES:  # counted while parsing, so that a large file stops early (PyYAML reads ~20K/s)
            raise _Refused(f"more than {MAX_NODES} values in one document", self.peek_event().start_mark)
        if self.check_event(yaml.AliasEvent):
            self._aliases += 1
            if self._aliases > MAX_ALIASES:
                raise _Refused(f"more than {MAX_ALIASES} aliases (*name) in one document", self.peek_event().start_mark)
        self._depth += 1
        if self._depth > MAX_DEPTH:
            raise _Refused(f"more than {MAX_DEPTH} levels of nesting", self.peek_event().start_mark)
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def compose_document(self) -> yaml.Node:
        node = super().compose_document()
        _check_expanded_size(node)  # before anything walks the aliases: the constructor does not copy them
        return node

    # ------------------------------------------------------------------ constructing: repeated keys
    def flatten_mapping(self, node: yaml.MappingNode) -> None:
        # SafeConstructor merges the ``<<`` mappings into node.value here, in place (and first into the mappings it
        # merges): the keys are checked before, once per node, so a merged key overridden beside it is no repeat
        if id(node) not in self._keys_checked:
            self._keys_checked.add(id(node))
            self._refuse_repeated_keys(node)
        super().flatten_mapping(node)

    def _refuse_repeated_keys(self, node: yaml.MappingNode) -> None:
        """Raise naming a key given twice in ``node`` (the mapping's own keys, merge keys aside).

        :param node: a mapping node not yet flattened
        """
        first_line: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == _TAG + "merge" or not isinstance(key_node, yaml.ScalarNode):
                continue  # a mapping or list as a key is refused by SafeConstructor itself (unhashable)
            key = self.construct_object(key_node)
            try:
                seen = key in first_line
            except TypeError:
                continue
            if seen:
                raise _Refused(f"key {short_repr(key)} is given twice (first at line {first_line[key]})",
                               key_node.start_mark)
            first_line[key] = key_node.start_mark.line + 1

    # ------------------------------------------------------------------ the 1.2 core scalars (explicit tags too)
    def construct_core_bool(self, node: yaml.ScalarNode) -> bool:
        value = self.construct_scalar(node)
        if not _CORE_BOOL.fullmatch(value):
            raise _Refused(f"{short_repr(value)} is not true or false", node.start_mark)
        return value.lower() == "true"

    def construct_core_int(self, node: yaml.ScalarNode) -> int:
        value = self.construct_scalar(node)
        if not _CORE_INT.fullmatch(value):
            raise _Refused(f"{short_repr(value)} is not an integer", node.start_mark)
        try:
            if value.startswith(("0o", "0x")):
                return int(value[2:], 8 if value[1] == "o" else 16)
            return int(value, 10)  # "012" is twelve (YAML 1.1 read it as octal ten)
        except ValueError as e:  # more than Python's 4300 digits
            raise _Refused(f"integer too long ({e})", node.start_mark) from None

    def construct_core_float(self, node: yaml.ScalarNode) -> float:
        value = self.construct_scalar(node)
        if not (_CORE_FLOAT.fullmatch(value) or _CORE_INT.fullmatch(value) and value[:2] not in ("0o", "0x")):
            raise _Refused(f"{short_repr(value)} is not a number", node.start_mark)
        if value.lower().lstrip("+-") == ".inf":
            return float("-inf") if value.startswith("-") else float("inf")
        return float("nan") if value.lower() == ".nan" else float(value)


# SafeLoader's implicit resolvers are YAML 1.1's; keep its null and merge and add the core schema's bool, int, float
# (in that order: a decimal integer also matches the float pattern, and the first match wins)
StrictLoader.yaml_implicit_resolvers = {
    first: [(tag, regexp) for tag, regexp in resolvers if tag in _KEPT_RESOLVERS]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
for _tag, _pattern, _first in (
    ("bool", _CORE_BOOL, "tTfF"),
    ("int", _CORE_INT, "-+0123456789"),
    ("float", _CORE_FLOAT, "-+0123456789."),
):
    StrictLoader.add_implicit_resolver(_TAG + _tag, re.compile(rf"(?:{_pattern.pattern})\Z"), list(_first))
StrictLoader.add_constructor(_TAG + "bool", StrictLoader.construct_core_bool)
StrictLoader.add_constructor(_TAG + "int", StrictLoader.construct_core_int)
StrictLoader.add_constructor(_TAG + "float", StrictLoader.construct_core_float)


def _check_expanded_size(root: yaml.Node | None) -> None:
    """Refuse a document of more than :data:`MAX_NODES` values counted with its aliases expanded, or a recursive
    one (``&a [*a]``), which expands without end.

    The walk follows the document's order, so an alias reaches either a node already counted or one of the nodes
    being counted (a cycle); its recursion is bounded by :data:`MAX_DEPTH`.
    """
    counted: dict[int, int | None] = {}  # node id -> expanded size, None while its children are being counted

    def size(node: yaml.Node) -> int:
        known = counted.get(id(node), 0)
        if known is None:
            raise _Refused("an alias inside its own anchor (a recursive value)", node.start_mark)
        if known:
            return known
        counted[id(node)] = None
        total = 1
        if isinstance(node, yaml.SequenceNode):
            total += sum(size(child) for child in node.value)
        elif isinstance(node, yaml.MappingNode):
            total += sum(size(key) + size(value) for key, value in node.value)
        if total > MAX_NODES:
            raise _Refused(f"more than {MAX_NODES} values (aliases expanded)", node.start_mark)
        counted[id(node)] = total
        return total

    if root is not None:
        size(root)


_FLOW_BRACKET = re.compile(r"[\[\]{}]")


def _refuse_deep_flow_nesting(text: str, source: str) -> None:
    """Refuse more than :data:`MAX_DEPTH` unclosed ``[`` / ``{`` before PyYAML sees them.

    PyYAML's scanner looks ahead over every open bracket of a line before the composer can count the levels (each
    may start a key), at a cost that grows with the square of their number: 4000 of them took 14 s, so a 1 MiB file
    of them would take hours. The count here ignores quotes and comments: it is an upper bound, and no
    hyperparameter holds 64 brackets unclosed.
    """
    if text.count("[") + text.count("{") <= MAX_DEPTH:
        return
    depth = 0
    for match in _FLOW_BRACKET.finditer(text):
        depth = depth + 1 if match.group() in "[{" else max(0, depth - 1)
        if depth > MAX_DEPTH:
            line = text.count("\n", 0, match.start()) + 1
            raise YAMLReadError(f"{source}: line {line}: more than {MAX_DEPTH} levels of nesting ([ or {{ unclosed)")


def _one_line(error: yaml.YAMLError, source: str) -> str:
    """PyYAML's error as one line: ``SOURCE: line N, column C: PROBLEM``, the problem cut to a readable length."""
    mark = getattr(error, "problem_mark", None)
    problem = getattr(error, "problem", None)
    if problem is None:  # a ReaderError (a control character) or a plain YAMLError: its first line says it all
        lines = str(error).strip().splitlines()
        problem = lines[0] if lines else type(error).__name__
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    return f"{source}: {where}{shorten(problem)}"


def load_yaml(text: str, source: str) -> Any:
    """The one YAML document of ``text``, read by :class:`StrictLoader` (None when empty).

    :param text: the document
    :param source: how the messages name it (a file's path, ``-params: key K``)
    :raises YAMLReadError: not one YAML document, a repeated key, or a cap passed
    """
    _refuse_deep_flow_nesting(text, source)
    loader = None
    try:
        loader = StrictLoader(text)  # its reader refuses control characters here already
        return loader.get_single_data()
    except yaml.YAMLError as e:
        # a syntax error reads "not valid YAML"; the loader's own refusals (caps, repeated keys) say what they are
        raise YAMLReadError(_one_line(e, source) + ("" if isinstance(e, _Refused) else " (not valid YAML)")) from None
    finally:
        if loader is not None:
            loader.dispose()


def load_yaml_value(text: str, source: str) -> Any:
    """A short YAML value given on the command line (``-params key:VALUE``), at most :data:`MAX_TEXT_CHARS` long.

    :param text: the value's text
    :param source: how the messages name it (``-params: key K``)
    :raises YAMLReadError: too long, or refused by :func:`load_yaml`
    """
    if len(text) > MAX_TEXT_CHARS:
        raise YAMLReadError(f"{source}: the value is {len(text)} characters long; at most {MAX_TEXT_CHARS} are read")
    return load_yaml(text, source)


def read_yaml_file(path: str) -> Any:
    """The YAML document of the file ``path`` (None when empty), at most :data:`MAX_FILE_BYTES` bytes of UTF-8.

    :param path: an existing file
    :raises OSError: the file cannot be read
    :raises YAMLReadError: too large, not UTF-8, or refused by :func:`load_yaml`
    """
    size = os.path.getsize(path)
    if size > MAX_FILE_BYTES:
        raise YAMLReadError(f"{path}: {size} bytes; a YAML file is read up to {MAX_FILE_BYTES} bytes (1 MiB)")
    with open(path, "rb") as f:
        data = f.read(MAX_FILE_BYTES + 1)  # the size said by stat may be stale (a file being written)
    if len(data) > MAX_FILE_BYTES:
        raise YAMLReadError(f"{path}: more than {MAX_FILE_BYTES} bytes; a YAML file is read up to that (1 MiB)")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise YAMLReadError(f"{path}: not UTF-8 text (byte {e.start} cannot be decoded)") from None
    return load_yaml(text, path)
