"""What the study page tells a participant before the first query and behind its help button.

A researcher writes the text in Markdown (``torchpref study create --instructions FILE`` copies
it into the study folder as ``instructions.md``); without one, each task has a default that
says what the clips show and what "better" asks. Consent text belongs in the same file.

The page shows it as HTML made here from a small, safe subset of Markdown: headings (``#``),
paragraphs, bullet lists (``-`` or ``*``), numbered lists (``1.``), ``**bold**``, ``*italic*``
and ```code```. Everything else is shown as text: HTML in the file is escaped, never run.
"""

from __future__ import annotations

import html
import re
from pathlib import Path

FILENAME = "instructions.md"  # in the study folder

_COMMON = """
Each question shows two short clips side by side (one above the other on a phone). Watch both,
then choose the one you think is **better**, using the buttons or the keys shown on them.
There are no right or wrong answers: we want your own judgement. **Replay** (key R) plays
both clips again from the start. Your answers are saved as you go, so you can close the page
and come back to the same link later.
"""

DEFAULTS = {
    "driver": """
# How to answer

You are choosing how **the orange car** should drive. It is seen from above on a three-lane
road, and the camera follows it; the **white car** is another driver (the picture widens when
the two cars are far apart, so both stay in view). Both cars leave a trail.

Choose the clip where the orange car drives the way you would prefer a car to drive: think of
safety, staying on the road, keeping a lane, the distance to the white car and a sensible speed.

The numbers at the top are the time step `t` (ten steps a second) and the orange car's
speed `v`.
""",
    "lds": """
# How to answer

Each clip shows a path of a moving point. Choose the clip whose path you prefer.
""",
}
# one line under the clips: what the drawing shows (the instructions say it at length)
LEGENDS = {
    "driver": "Orange: the car you judge (the camera follows it). White: the other car. "
    "t: time step (ten a second). v: the orange car's speed.",
}
_GENERIC = """
# How to answer

Each clip shows one attempt at the same task. Choose the attempt you think is done better.
"""


def default_instructions(task: str) -> str:
    """The default Markdown of a study of ``task``: what the clips show, then how to answer.

    >>> "orange car" in default_instructions("driver")
    True
    """
    return (DEFAULTS.get(task, _GENERIC).strip() + "\n\n" + _COMMON.strip() + "\n").replace("\r", "")


def read_instructions(directory: str | Path, task: str) -> str:
    """The study's Markdown: ``instructions.md`` in its folder, else the task's default."""
    path = Path(directory) / FILENAME
    if path.is_file():
        return path.read_text(encoding="utf-8")
    return default_instructions(task)


def _inline(text: str) -> str:
    """Escaped text with ``code``, **bold** and *italic* marked up."""
    parts = re.split(r"(`[^`]+`)", text)
    out = []
    for part in parts:
        if len(part) > 1 and part.startswith("`") and part.endswith("`"):
            out.append(f"<code>{html.escape(part[1:-1])}</code>")
            continue
        part = html.escape(part)
        part = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", part)
        part = re.sub(r"(?<![\w*])\*(?!\s)(.+?)(?<!\s)\*(?![\w*])", r"<em>\1</em>", part)
        out.append(part)
    return "".join(out)


_BULLET = re.compile(r"^[-*]\s+")
_NUMBER = re.compile(r"^\d+[.)]\s+")


def _item(marker: re.Pattern, line: str) -> str:
    return "<li>" + _inline(marker.sub("", line, count=1)) + "</li>"


def render_markdown(text: str) -> str:
    r"""HTML of the safe Markdown subset this module describes; any HTML in ``text`` is escaped.

    >>> render_markdown("# Hi\n\nA **bold** <b>tag</b>.\n\n- one\n- two")
    '<h2>Hi</h2>\n<p>A <strong>bold</strong> &lt;b&gt;tag&lt;/b&gt;.</p>\n<ul><li>one</li><li>two</li></ul>'
    """
    blocks = re.split(r"\n\s*\n", text.replace("\r\n", "\n").strip())
    out = []
    for block in blocks:
        lines = [line.strip() for line in block.splitlines() if line.strip()]
        if not lines:
            continue
        heading = re.match(r"^(#{1,3})\s+(.*)$", lines[0])
        if heading and len(lines) == 1:
            level = len(heading.group(1)) + 1  # the page's own title is the h1
            out.append(f"<h{level}>{_inline(heading.group(2))}</h{level}>")
        elif all(_BULLET.match(line) for line in lines):
            out.append("<ul>" + "".join(_item(_BULLET, line) for line in lines) + "</ul>")
        elif all(_NUMBER.match(line) for line in lines):
            out.append("<ol>" + "".join(_item(_NUMBER, line) for line in lines) + "</ol>")
        else:
            out.append(f"<p>{_inline(' '.join(lines))}</p>")
    return "\n".join(out)
