"""MkDocs hook: the site's home page (``index.md``) is the README, generated at build time.

Its links are rewritten for the site: ``docs/x.md`` becomes ``x.md``, and a link to a file
outside ``docs/`` (which the site does not hold) becomes the path in code formatting. The README
stays the one source, so the two cannot drift apart.
"""

from __future__ import annotations

import re
from pathlib import Path

from mkdocs.structure.files import File, Files

ROOT = Path(__file__).resolve().parents[2]
HOME_PAGE = "index.md"
LINK = re.compile(r"(!?)\[((?:[^\[\]]|\[[^\]]*\])*)\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```.*?^```", re.M | re.S)


def site_link(target: str, text: str, image: str) -> str:
    """A README link ``[text](target)`` as it reads on the site."""
    path, _, anchor = target.partition("#")
    if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target) or not path:
        return f"{image}[{text}]({target})"
    if path.startswith("docs/") and (ROOT / path).is_file():
        text = text.replace(path, path[len("docs/") :])
        return f"{image}[{text}]({path[len('docs/') :]}{'#' + anchor if anchor else ''})"
    # outside docs/: the site cannot link it; name the path instead
    return f"{text} (`{path}`)" if text.strip("`") != path else f"`{path}`"


def home_page() -> str:
    """The README as the site's home page."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    pieces, last = [], 0
    for m in FENCE.finditer(text):  # leave code blocks alone
        pieces += [rewrite_links(text[last : m.start()]), m.group(0)]
        last = m.end()
    return "".join([*pieces, rewrite_links(text[last:])])


def rewrite_links(prose: str) -> str:
    """Every link of the Markdown ``prose`` (no code blocks) as it reads on the site."""
    return LINK.sub(lambda k: site_link(k.group(3), k.group(2), k.group(1)), prose)


def on_files(files: Files, config) -> Files:
    """Add the generated home page to the site's files."""
    old = files.get_file_from_path(HOME_PAGE)
    if old is not None:
        files.remove(old)
    files.append(File.generated(config, HOME_PAGE, content=home_page()))
    return files
