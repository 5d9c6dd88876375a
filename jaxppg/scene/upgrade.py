"""Mitsuba 3's upgrade of scene files older than version 2.0.0 (Mitsuba 0.x syntax).

As in Mitsuba 3, only parameter names change: camelCase becomes snake_case (``maxDepth`` →
``max_depth``, ``intIOR`` → ``int_ior``, ``toWorld`` → ``to_world``) and a ``diffuse`` BSDF's
``diffuse_reflectance`` becomes ``reflectance``. Files of version 2.0.0 and later are read
as they are. Anything else of the old syntax stays an error where it is read.
"""

UPGRADE_BEFORE = (2, 0, 0)


def snake_case(name: str) -> str:
    """Mitsuba's camelCase rule: an upper-case ASCII letter after a lower-case one starts a
    new ``_word``, lower-cased together with the upper-case letters that follow it."""
    def lower(c):
        return "a" <= c <= "z"

    def upper(c):
        return "A" <= c <= "Z"

    out, i = [], 0
    while i < len(name):
        c = name[i]
        if i > 0 and lower(name[i - 1]) and upper(c):
            j = i + 1
            while j < len(name) and upper(name[j]):
                j += 1
            out.append("_" + name[i:j].lower())
            i = j
        else:
            out.append(c)
            i += 1
    return "".join(out)


def upgrade_parameters(node):
    """Rename the parameters ``node``'s children give it (their ``name`` attributes)."""
    for child in node.children:
        if "name" in child.attrs and child.tag != "default":
            name = snake_case(child.attrs["name"])
            if (node.tag, node.attrs.get("type"), name) == ("bsdf", "diffuse",
                                                            "diffuse_reflectance"):
                name = "reflectance"
            child.attrs["name"] = name
