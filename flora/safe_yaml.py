"""Bounded YAML loading: PyYAML's SafeLoader, with limits on size, nesting and alias expansion, and unique keys.

``yaml.safe_load`` builds only plain Python types (PyYAML documentation: it "recognizes only standard YAML tags
and cannot construct an arbitrary Python object"), and this loader is a SafeLoader subclass that keeps that
property. But safe_load is neither bounded nor strict, and a file that costs nothing to write can cost a lot
to read:

* an alias is a reference to its anchor's node, so a few KB of anchors that alias each other ("billion
  laughs") stand for 10^9 nodes; PyYAML builds them as shared objects, but every later walk (validation,
  ``json.dumps``, ``copy.deepcopy``) visits each one, and merge keys (``<<: *a``) copy them outright;
* a mapping that repeats a key silently keeps the last value (the YAML 1.1 spec, §3.2.1.1, says keys are
  unique; PyYAML does not check);
* PyYAML's composer recurses once per nesting level, so a few hundred ``[`` exhaust the Python stack;
* the pure-Python parser reads roughly 100-200 KB a second, so the file size bounds the time to parse.

:func:`load_file` checks the size before parsing, the nesting while composing, and the rest on the composed
node graph, before anything is constructed. The graph holds each anchored node once, so the walk visits each
distinct node once, with its expanded size and height memoised: the check costs O(file size) however large
the expansion would be. Errors are
:class:`~flora.errors.ConfigError` whose key is the dotted path of the offending node (``base.reward.lr``)
and whose message names the file and line.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

import yaml

from flora.errors import ConfigError

if TYPE_CHECKING:
    import os

# The largest spec or config flora ships is ~4 KB; 128 KiB is 30x that, and parses in about a second with
# PyYAML's pure-Python parser (which this loader subclasses, so that it behaves the same on every install).
MAX_BYTES = 128 * 1024
# Nodes after alias expansion. A file at MAX_BYTES without aliases has at most ~65,000 (two bytes per flow
# item), so only alias expansion reaches this; 100,000 nodes validate in well under a second.
MAX_NODES = 100_000
# Nesting levels after alias expansion. A TrialConfig is 2 deep and a sweep spec's ``cases`` 5; 32 stays far
# below the ~300 levels at which PyYAML's composer (and later pydantic and json) run out of Python stack.
MAX_DEPTH = 32
_MERGE = "tag:yaml.org,2002:merge"  # the ``<<`` key (yaml.org/type/merge.html): its keys may be overridden


class _Limit(Exception):
    """Raised inside the loader; :func:`load_text` turns it into a ConfigError naming the file and line."""

    def __init__(self, key: str, problem: str, line: int, hint: str = ""):
        self.key, self.problem, self.line, self.hint = key, problem, line, hint
        super().__init__(problem)


def _join(path: str, part: Any) -> str:
    if isinstance(part, int):
        return f"{path}[{part}]"
    return f"{path}.{part}" if path else str(part)


class BoundedSafeLoader(yaml.SafeLoader):
    """SafeLoader that refuses deep nesting while composing and checks the composed graph before constructing."""

    def __init__(self, stream: str):
        super().__init__(stream)
        self._depth = 0
        self._path: list[str] = [""]

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node | None:
        # PyYAML composes mapping keys with index None, values with their key node, items with their position.
        part = index.value if isinstance(index, yaml.ScalarNode) else index if isinstance(index, int) else "?"
        path = self._path[-1] if parent is None else _join(self._path[-1], part)
        self._depth += 1
        self._path.append(path)
        try:
            if self._depth > MAX_DEPTH:
                line = self.peek_event().start_mark.line + 1
                raise _Limit(path, f"nested more than {MAX_DEPTH} levels deep", line)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1
            self._path.pop()

    def get_single_data(self) -> Any:
        node = self.get_single_node()
        if node is None:
            return None
        self._measure(node, "", 0, {}, set())
        return self.construct_document(node)

    def _measure(self, node: yaml.Node, path: str, depth: int, memo: dict, active: set) -> tuple[int, int]:
        """(expanded node count, height) of ``node``; raises _Limit past MAX_NODES / MAX_DEPTH or on a cycle."""
        line = node.start_mark.line + 1
        if depth > MAX_DEPTH:
            raise _Limit(path, f"nested more than {MAX_DEPTH} levels deep once aliases are expanded", line)
        if id(node) in memo:
            size, height = memo[id(node)]
        else:
            if id(node) in active:
                raise _Limit(path, "is an alias of a node that contains it", line, "it would never end")
            active.add(id(node))
            size, height = 1, 0
            for child_path, child in self._children(node, path):
                s, h = self._measure(child, child_path, depth + 1, memo, active)
                size, height = size + s, max(height, h + 1)
                if size > MAX_NODES:
                    raise _Limit(path, f"expands to more than {MAX_NODES:,} nodes through aliases", line,
                                 "write the values out, or reuse fewer anchors")
            active.discard(id(node))
            memo[id(node)] = (size, height)
        if depth + height > MAX_DEPTH:
            raise _Limit(path, f"nested more than {MAX_DEPTH} levels deep once aliases are expanded", line)
        return size, height

    def _children(self, node: yaml.Node, path: str) -> Iterator[tuple[str, yaml.Node]]:
        if isinstance(node, yaml.SequenceNode):
            yield from ((_join(path, i), item) for i, item in enumerate(node.value))
        elif isinstance(node, yaml.MappingNode):
            seen: dict[Any, yaml.Node] = {}
            for key_node, value_node in node.value:
                name = key_node.value if isinstance(key_node, yaml.ScalarNode) else "?"
                if isinstance(key_node, yaml.ScalarNode) and key_node.tag != _MERGE:
                    # the constructed key, so that 1 and 0x1 (or true and yes) count as the same key, as in a dict
                    key = self.construct_object(key_node)
                    first = seen.setdefault(key, key_node) if _hashable(key) else key_node
                    if first is not key_node:
                        raise _Limit(_join(path, name), "duplicate key", key_node.start_mark.line + 1,
                                     f"it is first at line {first.start_mark.line + 1}, and a key may appear once in "
                                     "a mapping")
                yield _join(path, name), key_node
                yield _join(path, name), value_node


def _hashable(key: Any) -> bool:
    try:
        hash(key)
    except TypeError:
        return False
    return True


def _yaml_error(exc: yaml.YAMLError, name: str) -> str:
    """One line: PyYAML's own messages span several (problem, context, and a snippet of the file)."""
    if isinstance(exc, yaml.reader.ReaderError):
        return f"{name} is not valid YAML: unacceptable character #x{exc.character:04x} at position {exc.position}"
    mark = getattr(exc, "problem_mark", None)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
    problem = getattr(exc, "problem", None) or getattr(exc, "context", None) or str(exc).splitlines()[0]
    if isinstance(exc, yaml.constructor.ConstructorError):  # valid YAML, but a tag SafeLoader will not build
        return f"{name}{where}: {problem} (flora reads standard YAML tags only)"
    return f"{name} is not valid YAML{where}: {problem}"


def load_text(text: str, name: str = "<string>") -> Any:
    """Parse one YAML document with :class:`BoundedSafeLoader`. Raises ConfigError naming ``name``."""
    loader = None
    try:
        loader = BoundedSafeLoader(text)  # PyYAML's reader rejects non-printable characters already here
        return loader.get_single_data()
    except _Limit as exc:
        hint = f"; {exc.hint}" if exc.hint else ""
        raise ConfigError(exc.key, f"{exc.problem} at line {exc.line} of {name}{hint}") from None
    except yaml.YAMLError as exc:
        raise ConfigError("", _yaml_error(exc, name)) from None
    finally:
        if loader is not None:
            loader.dispose()


def load_file(path: str | os.PathLike[str], what: str = "file") -> Any:
    """Read ``path`` (at most MAX_BYTES, UTF-8) and parse it with :func:`load_text`.

    ``what`` ("spec", "config") names the file in errors. Only MAX_BYTES + 1 bytes are ever read, so a
    device such as /dev/zero is refused like any other large file.
    """
    p = Path(path)
    try:
        with open(p, "rb") as f:
            raw = f.read(MAX_BYTES + 1)
    except OSError as exc:
        raise ConfigError("", f"cannot read {what} {p}: {exc.strerror or exc}") from None
    if len(raw) > MAX_BYTES:
        raise ConfigError("", f"{what} {p} is larger than {MAX_BYTES // 1024} KiB, the most flora reads (a spec "
                              "is a few KB); list fewer values")
    try:
        text = raw.decode("utf-8-sig")  # YAML streams are Unicode; a UTF-8 byte-order mark is allowed
    except UnicodeDecodeError as exc:
        raise ConfigError("", f"{what} {p} is not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}); "
                              "save it as UTF-8") from None
    return load_text(text, str(p))


def read_mapping(path: str | Path, key: str) -> dict[str, Any]:
    """A YAML file that must hold a mapping (a TrialConfig, a sweep's base), read by this bounded loader; every way
    it can fail is one ConfigError naming ``key`` (the flag or argument that named the file) and the file."""
    if not Path(path).exists():
        raise ConfigError(key, f"{path} does not exist")
    try:
        data = load_file(path, "config")
    except ConfigError as exc:
        raise ConfigError(key, str(exc)) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(key, f"{path} must hold a mapping of TrialConfig fields, got {type(data).__name__}")
    return data
