"""A scene document: the main file with its ``<include>``\\ s spliced in, its ``$name``
parameters substituted, ``<path>`` folders added to the file resolver and files older than
version 2.0.0 upgraded, all in one walk in document order, as Mitsuba 3's parser does.

- ``<default name value>`` (a child of a file's ``<scene>``) defines ``$name`` unless the
  caller set it; defaults are scene-wide, so one declared in an included file serves the
  elements that follow it in any file. A ``$name`` used before any definition, or an
  override that no ``<default>`` declares and no attribute uses, is an error.
- ``<include filename>`` is looked up first in the including file's folder, then in the
  folders of the file resolver; a ``<scene>`` file's children take its place, another root
  element (a ``<bsdf>``, say) takes it itself. Including a file that is being read (a cycle)
  or nesting includes more than `MAX_INCLUDE_DEPTH` deep is an error.
- ``<path value>`` (a child of a file's ``<scene>``) puts a folder, relative to that file's
  folder or found by the resolver, first in the resolver of that file. As in Mitsuba 3 the
  main file's resolver (its folder, then the working directory, after any ``<path>``) finds
  mesh files, for included files too; an included file's ``<path>`` serves its own includes.
"""
import os
import re
from dataclasses import dataclass

from . import upgrade
from .resolver import FileResolver
from .xml import Node, file_version, parse

_NAME = r"[A-Za-z_][A-Za-z0-9_]*"
_PARAM = re.compile(rf"\$({_NAME})")
MAX_INCLUDE_DEPTH = 15     # Mitsuba 3's limit


@dataclass
class _File:
    path: str
    root: Node
    resolver: FileResolver
    upgrade: bool


def read_document(path: str, overrides: dict, ctx) -> tuple:
    """``(root <scene> Node, resolver for mesh files)`` of the scene file ``path``;
    ``overrides`` (the caller's keyword arguments) win over ``<default>`` values."""
    reader = _Reader(overrides, ctx)
    resolver = FileResolver([os.path.dirname(path), os.getcwd()])
    root = reader.read(path, resolver, depth=0)
    unknown = sorted(set(overrides) - reader.known)
    if unknown:
        names = ", ".join(f'"{name}"' for name in unknown)
        raise ctx.error(None, f"unknown scene parameter(s) {names}: neither the file nor a "
                              "file it includes declares a <default> of that name or uses "
                              "such a $name")
    return root, resolver


def _format_parameter(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


class _Reader:
    def __init__(self, overrides, ctx):
        self.ctx = ctx
        self.params = {k: _format_parameter(v) for k, v in overrides.items()}
        self.known = set()
        self.reading = []      # (real path, path) of the files being read, outermost first

    def read(self, path, resolver, depth) -> Node:
        """The walked tree of the file ``path``, whose root lies ``depth`` elements deep."""
        root = parse(path, depth)
        if not self.reading and root.tag != "scene":
            raise self.ctx.error(root, "the root element must be <scene>")
        version = file_version(root, self.ctx)
        self.reading.append((os.path.realpath(path), path))
        file = _File(path, root, resolver, version < upgrade.UPGRADE_BEFORE)
        self._visit(root, file, None, depth)
        self.reading.pop()
        return root

    def _replace(self, node, text):
        def one(match):
            name = match.group(1)
            if name not in self.params:
                raise self.ctx.error(node, f"undefined parameter ${name} (declare it with "
                                           f"<default name=\"{name}\" value=\"...\"/>)")
            self.known.add(name)
            return self.params[name]
        return _PARAM.sub(one, text)

    def _visit(self, node, file, parent, depth) -> list:
        """The nodes that take ``node``'s place in its parent, walked."""
        node.attrs = {k: self._replace(node, v) for k, v in node.attrs.items()}
        top_level = parent is file.root and parent.tag == "scene"
        if node.tag == "include":
            return self._include(node, file, depth)
        if node.tag == "path":
            self._path(node, file, top_level)
            return []
        if node.tag == "default":
            self._default(node, top_level)
        node.children = [n for child in node.children
                         for n in self._visit(child, file, node, depth + 1)]
        if file.upgrade:
            upgrade.upgrade_parameters(node)
        return [node]

    def _default(self, node, top_level):
        if not top_level:
            raise self.ctx.error(node, "<default> must be a child of <scene>")
        if set(node.attrs) != {"name", "value"}:
            raise self.ctx.error(node, "<default> takes exactly the attributes name and value")
        name = node.attrs["name"]
        if not re.fullmatch(_NAME, name):
            raise self.ctx.error(node, f"invalid parameter name \"{name}\"")
        self.params.setdefault(name, node.attrs["value"])
        self.known.add(name)

    def _check(self, node, required, optional=()):
        for k in node.attrs:
            if k not in (required, *optional):
                raise self.ctx.error(node, f"unexpected attribute \"{k}\"")
        if required not in node.attrs:
            raise self.ctx.error(node, f"missing attribute \"{required}\"")
        if node.children:
            raise self.ctx.error(node, f"<{node.tag}> has no children")

    def _find(self, node, file, name, what, exists):
        """``name`` looked up in ``file``'s folder, then by its resolver; the resolver used
        for the lookup is returned with it."""
        resolver = file.resolver.with_first(os.path.dirname(file.path))
        path = resolver.resolve(name)
        if not exists(path):
            raise self.ctx.error(node, f"{what} \"{name}\" not found (looked in "
                                       f"{resolver.describe()})")
        return path, resolver

    def _include(self, node, file, depth) -> list:
        self._check(node, "filename", ("name",))
        path, resolver = self._find(node, file, node.attrs["filename"], "included file",
                                    os.path.isfile)
        chain = " → ".join([shown for _, shown in self.reading] + [path])
        if any(seen == os.path.realpath(path) for seen, _ in self.reading):
            raise self.ctx.error(node, f"including \"{path}\" forms a cycle: {chain}")
        if len(self.reading) >= MAX_INCLUDE_DEPTH:
            raise self.ctx.error(node, f"includes nested more than {MAX_INCLUDE_DEPTH} deep: "
                                       f"{chain}")
        root = self.read(path, resolver, depth)
        if root.tag == "scene":
            return root.children
        del root.attrs["version"]
        if "name" in node.attrs:
            root.attrs["name"] = node.attrs["name"]
        return [root]

    def _path(self, node, file, top_level):
        self._check(node, "value")
        if not top_level:
            raise self.ctx.error(node, "<path> must be a child of <scene>")
        folder, _ = self._find(node, file, node.attrs["value"], "folder", os.path.isdir)
        file.resolver.prepend(folder)
