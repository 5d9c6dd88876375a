"""Mitsuba 3 XML: line-numbered element trees, messages that quote them, typed property values.

- :func:`parse` builds the tree of one file as :class:`Node` (tag, attributes, children,
  file and line) with expat, so every later error can name ``file:line``;
  :func:`file_version` reads its root's ``version``. Includes, ``<path>``, ``$name``
  parameters and upgrades of old files are `document`'s.
- :class:`Context` builds errors and warnings that name ``file:line: <element>``, on one line
  and with long quoted values shortened.
- :func:`property_value` turns a property element (``<float>``, ``<rgb>``, ``<transform>``, ...)
  into a Python value; :class:`Properties` hands those values to a plugin and reports any
  parameter the plugin did not use, like Mitsuba's "unreferenced property" error.
"""
import os
import re
import warnings
from dataclasses import dataclass, field
from xml.parsers import expat

import numpy as np

from ..errors import SceneError
from . import spectra, transform
from .resolver import FileResolver

PROPERTY_TAGS = {"integer", "float", "boolean", "string", "rgb", "spectrum", "point", "vector",
                 "transform"}
_FLOAT = re.compile(r"\s*[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?\s*", re.ASCII)
_INTEGER = re.compile(r"\s*[+-]?\d+\s*", re.ASCII)
_VERSION = re.compile(r"\s*(\d+)(?:\.(\d+))?(?:\.(\d+))?\s*", re.ASCII)
FLOAT32_MAX = float(np.finfo(np.float32).max)
INT64_RANGE = (-2 ** 63, 2 ** 63)    # Mitsuba's integer properties are int64 ...
INT32_RANGE = (-2 ** 31, 2 ** 31)    # ... which its plugins read as int or uint32
MAX_DEPTH = 100     # element nesting: far beyond what scenes need, well within recursion
MAX_QUOTED = 80     # a quoted value longer than this is shortened in messages
SHOWN_WARNINGS = 3  # occurrences a repeated warning lists


@dataclass
class Node:
    """One XML element with the file and line it starts on."""
    tag: str
    attrs: dict
    line: int
    children: list = field(default_factory=list)
    file: str = ""

    def describe(self) -> str:
        """The element as a user wrote it, for messages: ``<shape type="obj" id="a">``."""
        shown = "".join(f' {k}="{self.attrs[k]}"' for k in
                        ("type", "name", "id", "value", "filename") if k in self.attrs)
        return f"<{self.tag}{shown}>"

    def where(self) -> str:
        return f"{self.file}:{self.line}"


def printable(text: str) -> str:
    """``text`` with control characters and line breaks escaped (``\\n``), so that a message
    quoting the user's input stays on one line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


# A value in quotes: the quote is not part of a word (an apostrophe as in "Mitsuba's" is not).
_QUOTED = re.compile(r"""(?<!\w)(["'])((?:(?!\1).){%d,})\1(?!\w)""" % (MAX_QUOTED + 1))


def one_line(text: str) -> str:
    """``text`` made :func:`printable`, each quoted value longer than `MAX_QUOTED` characters
    cut to its start and an ellipsis."""
    return _QUOTED.sub(lambda m: f"{m[1]}{m[2][:MAX_QUOTED - 1]}…{m[1]}", printable(text))


def located(file, line, element, message) -> str:
    """``file:line: <element>: message`` on one line (without line or element when None)."""
    return str(SceneError.at(one_line(file), line, element and one_line(element),
                             one_line(message)))


class Context:
    """One scene load: builds errors that name ``file:line: <element>`` and collects warnings,
    which :meth:`flush_warnings` emits once per kind."""

    def __init__(self, path: str):
        self.path = path
        self.warnings = {}    # kind -> messages

    def error(self, node, message) -> SceneError:
        """``file:line: <element>: message`` (the scene file alone without a node)."""
        if node is None:
            return SceneError(located(self.path, None, None, message))
        return SceneError(located(node.file, node.line, node.describe(), message))

    def warn(self, node, message, kind=None):
        """Record a warning; those of one ``kind`` (default: the message) are summarised."""
        self.warnings.setdefault(kind or message, []).append(
            located(node.file, node.line, node.describe(), message))

    def flush_warnings(self):
        """One warning per kind: the message itself, or for a repeated kind its count and the
        first `SHOWN_WARNINGS` occurrences."""
        for kind, messages in self.warnings.items():
            if len(messages) > 1:
                rest = len(messages) - SHOWN_WARNINGS
                shown = "; ".join(messages[:SHOWN_WARNINGS]) + (f"; and {rest} more" if rest > 0
                                                                else "")
                messages = [f"{kind}, {len(messages)} times: {shown}"]
            warnings.warn(messages[0], stacklevel=3)
        self.warnings = {}


def parse(path: str, depth=0) -> Node:
    """The element tree of the XML file ``path``, whose root lies ``depth`` elements deep in
    the scene; malformed XML names the parser's line."""
    def error(message, line=None, node=None):
        return SceneError(located(path, node.line if node else line,
                                  node and node.describe(), message))
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise error(f"cannot read the scene file: {e.strerror or e}") from None
    parser = expat.ParserCreate()
    stack = [Node("#document", {}, 0, file=path)]

    def start(tag, attrs):
        node = Node(tag, dict(attrs), parser.CurrentLineNumber, file=path)
        if len(stack) + depth > MAX_DEPTH:
            raise error(f"elements nested more than {MAX_DEPTH} deep", node=node)
        stack[-1].children.append(node)
        stack.append(node)

    def end(_tag):
        stack.pop()

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    try:
        parser.Parse(data, True)
    except expat.ExpatError as e:
        raise error(f"malformed XML: {expat.ErrorString(e.code)} (column {e.offset + 1})",
                    line=e.lineno) from None
    except (LookupError, ValueError) as e:     # the encoding the XML declaration names
        raise error(f"unsupported XML encoding: {e}", line=parser.CurrentLineNumber) from None
    return stack[0].children[0]


def file_version(root: Node, ctx) -> tuple:
    """``(major, minor, patch)`` of the root's ``version``: "3.0.0", "3" or "3.1" (missing
    parts are 0), major 0 to 3."""
    version = root.attrs.get("version")
    if version is None:
        raise ctx.error(root, "missing version attribute (expected version=\"3.x.y\")")
    match = _VERSION.fullmatch(version)
    # a part of more than 9 digits is out of range (and too long for int() to be cheap)
    if not match or any(len(part or "") > 9 for part in match.groups()) or int(match[1]) > 3:
        raise ctx.error(root, f"unsupported scene version \"{version}\" (expected a Mitsuba "
                              "version from 0.x.y to 3.x.y)")
    return tuple(int(part or 0) for part in match.groups())


# --- typed values -------------------------------------------------------------------------

def parse_float(text: str, node: Node, ctx: Context, what="value") -> float:
    """A decimal number that float32 can hold (the renderer's precision): NaN, Inf and
    magnitudes beyond ±3.4e38 are rejected, as are spellings Mitsuba's parser refuses."""
    if not _FLOAT.fullmatch(text):
        if text.strip().lower().lstrip("+-") in ("nan", "inf", "infinity"):
            raise ctx.error(node, f"{what} must be finite, got \"{text}\"")
        raise ctx.error(node, f"could not parse floating point {what} \"{text}\"")
    value = float(text)
    if not abs(value) <= FLOAT32_MAX:
        raise ctx.error(node, f"{what} \"{text}\" is beyond float32's range (±3.4e38)")
    return value


def parse_floats(text: str, node: Node, ctx: Context, what="value") -> list:
    """Numbers separated by commas and/or whitespace, e.g. ``"0.1, 0.2 0.3"``."""
    parts = [p for p in re.split(r"[,\s]+", text.strip()) if p]
    return [parse_float(p, node, ctx, what) for p in parts]


def _attrs(node, ctx, required=(), optional=()):
    allowed = {"name", *required, *optional}
    for k in node.attrs:
        if k not in allowed:
            raise ctx.error(node, f"unexpected attribute \"{k}\"")
    for k in required:
        if k not in node.attrs:
            raise ctx.error(node, f"missing attribute \"{k}\"")


def parse_vector3(node: Node, ctx: Context, *, default=0.0, value_attr="value") -> tuple:
    """Three floats from ``value="x, y, z"`` or from ``x``/``y``/``z`` attributes."""
    if value_attr in node.attrs:
        if any(k in node.attrs for k in "xyz"):
            raise ctx.error(node, f"give either \"{value_attr}\" or x/y/z, not both")
        v = parse_floats(node.attrs[value_attr], node, ctx, value_attr)
        if len(v) != 3:
            raise ctx.error(node, f"\"{value_attr}\" needs 3 numbers, got {len(v)}")
        return tuple(v)
    return tuple(parse_float(node.attrs[k], node, ctx, k) if k in node.attrs else default
                 for k in "xyz")


def _check_attributes(op, allowed, ctx):
    for k in op.attrs:
        if k not in allowed:
            hint = (" (Mitsuba 3 takes the rotation axis as value=\"x, y, z\" or x/y/z)"
                    if op.tag == "rotate" and k == "axis" else "")
            raise ctx.error(op, f"unexpected attribute \"{k}\"{hint}")


def _translate(op, ctx):
    _check_attributes(op, {"value", "x", "y", "z"}, ctx)
    return transform.translate(parse_vector3(op, ctx))


def _scale(op, ctx):
    _check_attributes(op, {"value", "x", "y", "z"}, ctx)
    if "value" in op.attrs and len(parse_floats(op.attrs["value"], op, ctx)) == 1:
        s = parse_float(op.attrs["value"], op, ctx)
        return transform.scale((s, s, s))
    return transform.scale(parse_vector3(op, ctx, default=1.0))


def _rotate(op, ctx):
    _check_attributes(op, {"value", "x", "y", "z", "angle"}, ctx)
    if "angle" not in op.attrs:
        raise ctx.error(op, "missing attribute \"angle\" (degrees)")
    axis = parse_vector3(op, ctx)
    if not any(axis):
        raise ctx.error(op, "the rotation axis is zero")
    if abs(np.linalg.norm(axis) - 1) > 1e-4:
        ctx.warn(op, f"rotation axis {axis} is not unit length; like Mitsuba 3 it is "
                     "used as given, which also scales (and Mitsuba 3 then turns "
                     "normals as if it did not, jaxppg by the true inverse transpose)",
                 kind="rotation axes that are not unit length")
    return transform.rotate(axis, parse_float(op.attrs["angle"], op, ctx, "angle"))


def _matrix(op, ctx):
    _check_attributes(op, {"value"}, ctx)
    if "value" not in op.attrs:
        raise ctx.error(op, "missing attribute \"value\"")
    v = parse_floats(op.attrs["value"], op, ctx)
    if len(v) == 16:
        return np.array(v).reshape(4, 4)
    if len(v) == 9:
        step = transform.identity()
        step[:3, :3] = np.array(v).reshape(3, 3)
        return step
    raise ctx.error(op, f"a matrix needs 16 (or 9) numbers, got {len(v)}")


def _lookat(op, ctx):
    _check_attributes(op, {"origin", "target", "up"}, ctx)
    for k in ("origin", "target"):
        if k not in op.attrs:
            raise ctx.error(op, f"missing attribute \"{k}\"")
    vec = {k: parse_vector3(op, ctx, value_attr=k) for k in ("origin", "target", "up") if k in op.attrs}
    try:
        return transform.look_at(vec["origin"], vec["target"], vec.get("up"))
    except ValueError as e:
        raise ctx.error(op, str(e)) from None


TRANSFORM_OPERATIONS = {"translate": _translate, "rotate": _rotate, "scale": _scale, "matrix": _matrix,
                        "lookat": _lookat}


def parse_transform(node, ctx):
    """The matrix of a ``<transform>`` element: its operations composed in document order
    (``translate``, ``rotate``, ``scale``, ``matrix`` row-major, ``lookat``)."""
    m = transform.identity()
    for op in node.children:
        if op.children:
            raise ctx.error(op, "a transform operation has no children")
        if op.tag not in TRANSFORM_OPERATIONS:
            raise ctx.error(op, f"unknown transform operation <{op.tag}> (expected translate, "
                                "rotate, scale, matrix or lookat)")
        m = TRANSFORM_OPERATIONS[op.tag](op, ctx) @ m
    if not np.all(np.abs(m) <= FLOAT32_MAX):
        raise ctx.error(node, "the composed matrix is not finite in float32 (an entry is NaN, "
                              "Inf or beyond ±3.4e38)")
    return m


def property_value(node: Node, ctx: Context):
    """The Python value of a property element.

    ``integer`` → int, ``float`` → float, ``boolean`` → bool, ``string`` → str,
    ``rgb`` → (r, g, b) (one number means grey), ``spectrum`` → float (one value) or
    `spectra.SampledSpectrum` (wavelength:value pairs or a file, see :func:`spectrum_value`),
    ``point``/``vector`` → (x, y, z), ``transform`` → float64 [4, 4] matrix.
    """
    tag = node.tag
    if tag == "spectrum":
        return spectrum_value(node, ctx)
    if tag == "transform":
        _attrs(node, ctx)
        return parse_transform(node, ctx)
    if tag in ("point", "vector"):
        _attrs(node, ctx, optional=("value", "x", "y", "z"))
        return parse_vector3(node, ctx)
    _attrs(node, ctx, required=("value",))
    text = node.attrs["value"]
    if node.children:
        raise ctx.error(node, "a property element has no children")
    if tag == "integer":
        if not _INTEGER.fullmatch(text):
            raise ctx.error(node, f"could not parse integer value \"{text}\"")
        digits = text.strip().lstrip("+-").lstrip("0")
        if len(digits) > 19 or not INT64_RANGE[0] <= int(text) < INT64_RANGE[1]:
            raise ctx.error(node, f"integer value \"{text}\" is beyond the 64-bit range")
        return int(text)
    if tag == "float":
        return parse_float(text, node, ctx)
    if tag == "boolean":
        low = text.strip().lower()
        if low not in ("true", "false"):
            raise ctx.error(node, f"could not parse boolean value \"{text}\" "
                                  "(must be \"true\" or \"false\")")
        return low == "true"
    if tag == "string":
        return text
    if tag == "rgb":
        v = parse_floats(text, node, ctx)
        if len(v) == 1:
            v = v * 3
        if len(v) != 3:
            raise ctx.error(node, f"an rgb value needs 1 or 3 numbers, got {len(v)}")
        return tuple(v)
    raise ctx.error(node, f"unknown property tag <{tag}>")


def spectrum_value(node: Node, ctx: Context):
    """A ``<spectrum>``, given as Mitsuba 3 takes it by exactly one of ``value`` and
    ``filename``: one number (a float), wavelength:value pairs separated by commas or spaces,
    or a spectrum file (`spectra.read_spd`) found beside the file of the element or in the
    working directory; pairs and files give a `spectra.SampledSpectrum`."""
    _attrs(node, ctx, optional=("value", "filename"))
    if node.children:
        raise ctx.error(node, "a property element has no children")
    text, filename = node.attrs.get("value", ""), node.attrs.get("filename", "")
    if bool(text) == bool(filename):
        raise ctx.error(node, "a <spectrum> needs either a \"value\" or a \"filename\" "
                              "attribute (not both)")
    if filename:
        resolver = FileResolver([os.path.dirname(node.file), os.getcwd()])
        path = resolver.resolve(filename)
        if not os.path.isfile(path):
            raise ctx.error(node, f"spectrum file \"{filename}\" not found (searched "
                                  f"{resolver.describe()})")
        try:
            wavelengths, values = spectra.read_spd(path)
        except OSError as e:
            raise ctx.error(node, f"cannot read spectrum file \"{filename}\": "
                                  f"{e.strerror or e}") from None
        except ValueError as e:
            raise ctx.error(node, f"spectrum file \"{filename}\", {e}") from None
    else:
        tokens = [t for t in re.split(r"[,\s]+", text.strip()) if t]
        if len(tokens) == 1 and ":" not in tokens[0]:
            return parse_float(tokens[0], node, ctx)
        wavelengths, values = [], []
        for token in tokens:
            pair = [part for part in token.split(":") if part]
            if len(pair) != 2:
                raise ctx.error(node, f"invalid spectrum entry \"{token}\" (expected one value "
                                      "or wavelength:value pairs)")
            wavelengths.append(pair[0])
            values.append(pair[1])
    try:
        return spectra.SampledSpectrum(
            [parse_float(w, node, ctx, "wavelength") for w in wavelengths],
            [parse_float(v, node, ctx) for v in values],
            unbounded=node.attrs.get("name") in spectra.UNBOUNDED_PARAMETERS)
    except ValueError as e:
        raise ctx.error(node, str(e)) from None


class Properties:
    """The property children of a plugin element, read by name and type.

    Each getter marks its parameter as used; :meth:`check_unused` rejects the rest, so that a
    misspelled or unsupported parameter is an error instead of being silently ignored.
    """

    _TYPES = {"int": (int,), "float": (int, float), "bool": (bool,), "str": (str,),
              "spectrum": (int, float, tuple), "vector": (tuple,)}

    def __init__(self, node: Node, ctx: Context):
        self.node, self.ctx = node, ctx
        self.values = {}
        for child in node.children:
            if child.tag not in PROPERTY_TAGS:
                continue
            name = child.attrs.get("name")
            if not name:
                raise ctx.error(child, "missing attribute \"name\"")
            if name in self.values:
                raise ctx.error(child, f"parameter '{name}' is given twice")
            self.values[name] = (property_value(child, ctx), child)
        self.used = set()

    def __contains__(self, name):
        return name in self.values

    def get(self, name, kind, default=None):
        """The value of ``name`` checked to be of ``kind`` (int/float/bool/str/spectrum, or
        vector: a ``<point>`` or ``<vector>``); an int must fit 32 bits."""
        if name not in self.values:
            return default
        self.used.add(name)
        value, child = self.values[name]
        types = self._TYPES[kind]
        if (isinstance(value, bool) and bool not in types or not isinstance(value, types)
                or kind == "vector" and child.tag not in ("point", "vector")):
            raise self.ctx.error(child, f"parameter '{name}' has the wrong type "
                                        f"(expected {kind}, got <{child.tag}>)")
        if kind == "int" and not INT32_RANGE[0] <= value < INT32_RANGE[1]:
            raise self.ctx.error(child, f"parameter '{name}' is beyond the 32-bit range "
                                        "(Mitsuba 3 reads it as int or uint32)")
        return float(value) if kind == "float" else value

    def transform(self, name):
        """The 4×4 matrix of ``<transform name=...>``, identity when absent."""
        if name not in self.values:
            return transform.identity()
        self.used.add(name)
        value, child = self.values[name]
        if child.tag != "transform":
            raise self.ctx.error(child, f"parameter '{name}' must be a <transform>")
        return value

    def line_of(self, name):
        """The element that gave parameter ``name`` (for messages), or the plugin element."""
        return self.values[name][1] if name in self.values else self.node

    def raw(self):
        """All values by name, marking them used (for plugins kept as raw parameters)."""
        self.used.update(self.values)
        return {k: v for k, (v, _) in self.values.items()}

    def check_unused(self):
        for name, (_, child) in self.values.items():
            if name not in self.used:
                raise self.ctx.error(child, f"unsupported parameter '{name}' for "
                                            f"{self.node.describe()}")
