"""A griffe extension for the API pages: the Sphinx roles the docstrings use for cross-references
(``:func:`track_source```, ``:class:`~o3dtrack.vision.camera.Camera```) become links to the
object's entry in the reference, or its name in code where the reference has no entry; a
paragraph that ends in ``::`` before a literal block ends in ``:``. Markdown has no roles, and
would show them as written. A constant documented by ``#:`` comments above it gets them as its
docstring, as Sphinx reads them; a parameter entry that names several parameters is written once
per name.

mkdocs.yml loads it (``extensions`` of the python handler); the build runs from the repository
root.
"""

from __future__ import annotations

import re

import griffe

ROLE = re.compile(r":(?:py:)?(?:func|class|meth|mod|data|attr|obj|exc|const):`(?P<target>[^`]+)`")
LITERAL = re.compile(r"(?<=\S)::$", flags=re.M)


def _scopes(obj):
    """The objects whose members a short name in ``obj``'s docstring may be: the object, then
    its parents up to its module."""
    while obj is not None:
        yield obj
        obj = obj.parent


def _path_of(name, obj):
    """The full dotted path a role's target names, seen from ``obj``'s docstring."""
    if name.startswith("."):  # relative to the package the docstring is in
        module = obj if obj.is_module else obj.module
        package = module if module.is_init_module else module.parent
        return f"{package.path}{name}"
    head, _, rest = name.partition(".")
    for scope in _scopes(obj):
        member = scope.members.get(head) if hasattr(scope, "members") else None
        if member is not None:
            base = member.target_path if member.is_alias else member.path
            return f"{base}.{rest}" if rest else base
    return name


def _link(match, obj):
    target = match["target"].strip()
    shown_short = target.startswith("~")
    target = target.lstrip("~")
    if "<" in target:  # "title <target>"
        title, _, target = target.partition("<")
        shown, target = title.strip(), target.rstrip(">").strip()
    else:
        shown = target.rsplit(".", 1)[-1] if shown_short else target.lstrip(".")
    path = _path_of(target, obj)
    return f'<autoref identifier="{path}" optional><code>{shown}</code></autoref>'


SECTION = re.compile(r"^(?P<title>[A-Z][A-Za-z ]*)\n-{3,}$", flags=re.M)
SHARED = re.compile(r"^(?P<names>\w+(?:\s*,\s*\w+)+)(?P<rest>\s*:.*)?$")


def _one_name_a_line(text):
    """A numpydoc Parameters section's ``a, b : type`` entries written once per name. griffe
    gives every name of such an entry the first one's default, which the page would show."""
    out, section, entry = [], None, None

    def flush():
        if entry is not None:
            names, rest, body = entry
            out.extend(line for name in names for line in (f"{name}{rest}", *body))

    lines = text.split("\n")
    for k, line in enumerate(lines):
        if k + 1 < len(lines) and SECTION.match(f"{line}\n{lines[k + 1]}"):
            section = line.strip()
        if entry is not None and line.startswith((" ", "\t")):
            entry[2].append(line)
            continue
        flush()
        entry = None
        match = SHARED.match(line) if section in ("Parameters", "Other Parameters") else None
        if match is not None:
            entry = ([n.strip() for n in match["names"].split(",")], match["rest"] or "", [])
        else:
            out.append(line)
    flush()
    return "\n".join(out)


def _comment_docstring(obj):
    """The ``#:`` comment lines above an attribute (Sphinx's form of an attribute's docstring,
    which the code uses for its constants), as one text, or None."""
    lines = obj.lines_collection[obj.filepath] if obj.filepath in obj.lines_collection else None
    if not lines or not obj.lineno:
        return None
    found, k = [], obj.lineno - 2
    while k >= 0 and lines[k].strip().startswith("#:"):
        found.insert(0, lines[k].strip()[2:].strip())
        k -= 1
    return " ".join(found) or None


class SphinxRoles(griffe.Extension):
    """Rewrite the roles and literal-block markers of every docstring, and give an attribute
    documented by ``#:`` comments their text as its docstring (see the module)."""

    def on_object(self, *, obj, **kwargs):
        if obj.is_alias:
            return
        if obj.docstring is None and obj.is_attribute:
            text = _comment_docstring(obj)
            if text is not None:
                obj.docstring = griffe.Docstring(text, lineno=obj.lineno, parent=obj)
        if obj.docstring is None:
            return
        text = obj.docstring.value
        if obj.is_function or obj.is_class:
            text = _one_name_a_line(text)
        text = ROLE.sub(lambda m: _link(m, obj), text)
        obj.docstring.value = LITERAL.sub(":", text)
