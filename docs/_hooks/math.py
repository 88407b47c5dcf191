"""MkDocs hook: the pages' formulas pre-rendered to MathML, so the site needs no script and no
network to show them (browsers render MathML natively).

pymdownx.arithmatex (generic mode) wraps every \\( ... \\) and \\[ ... \\] of the pages in a
``span`` / ``div`` of class ``arithmatex``; this hook replaces each by latex2mathml's MathML.  A
formula latex2mathml cannot convert fails the build, naming the page.
"""

from __future__ import annotations

import html
import re

from latex2mathml.converter import convert

SPAN = re.compile(r'<(span|div) class="arithmatex">\s*\\([(\[])(.+?)\\[)\]]\s*</\1>', re.S)


def on_page_content(content, page, config, files):
    def render(m):
        opener, tex = m.group(2), html.unescape(m.group(3))
        display = "block" if opener == "[" else "inline"
        try:
            return convert(tex, display=display)
        except Exception as e:  # noqa: BLE001
            raise ValueError(f"{page.file.src_path}: cannot render the formula {tex!r}: {e}") from e

    return SPAN.sub(render, content)
