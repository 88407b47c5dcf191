"""Griffe extension for the docs site: the docstrings' Sphinx roles become links.

The package's docstrings cross-reference with reST roles (``:func:`warm_phase```,
``:class:`~aniso_cpd_jax.noise.Isotropic```), which read well in ``help()`` and in editors.
mkdocstrings renders Markdown, where such a role would show literally.  This extension, loaded
by mkdocstrings (``extensions:`` in mkdocs.yml), rewrites each role into an autorefs reference to
the object's full path, resolved from the docstring's own scope (its class, its module, the
package); a target that the site does not render stays plain code, without a warning.
"""

from __future__ import annotations

import re

import griffe

ROLE = re.compile(r":(?:py:)?(func|class|meth|mod|attr|data|exc|obj|const):`([~.]*)([\w.]+)(\(\))?`")
PACKAGE = "aniso_cpd_jax"


def _exists(pkg, path: str) -> bool:
    if path == pkg.path:
        return True
    if not path.startswith(pkg.path + "."):
        return False
    try:
        pkg[path[len(pkg.path) + 1:]]
    except (KeyError, griffe.AliasResolutionError, griffe.CyclicAliasError):
        return False
    return True


def _resolve(pkg, obj, name: str) -> str:
    scopes = []
    o = obj
    while o is not None:
        scopes.append(o.path)
        o = o.parent
    for scope in [*scopes, PACKAGE]:
        cand = name if name.startswith(PACKAGE + ".") or name == PACKAGE else f"{scope}.{name}"
        if _exists(pkg, cand):
            return cand
    return name


class SphinxRoles(griffe.Extension):
    def on_package(self, *, pkg, loader, **kwargs) -> None:
        def visit(obj):
            if obj.is_alias:
                return
            doc = obj.docstring
            if doc is not None:
                def link(m):
                    tilde, name, call = m.group(2), m.group(3), m.group(4) or ""
                    title = (name.rsplit(".", 1)[-1] if "~" in tilde else name) + call
                    target = _resolve(pkg, obj, name)
                    return (f'<autoref identifier="{target}" optional><code>{title}</code>'
                            f"</autoref>")

                doc.value = ROLE.sub(link, doc.value)
            for member in obj.members.values():
                visit(member)

        visit(pkg)
