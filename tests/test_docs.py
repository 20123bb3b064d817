"""The docs hold to the code: every quoted ``mpc-pinn`` command parses, every link resolves."""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import shlex
from pathlib import Path

import pytest

from mpc_pinn.cli import build_parser
from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.registry import CONTROLLERS, check_overrides

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]

FENCE = re.compile(r"^```.*?$(.*?)^```", re.S | re.M)
INLINE = re.compile(r"(?<!`)`((?:[^`\n]|\n(?!\s*\n))+)`(?!`)")  # may wrap, not span paragraphs
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def commands(text: str) -> list[str]:
    """Every ``mpc-pinn ...`` command line quoted in Markdown ``text``, shell-joined.

    Fenced blocks are read line by line (a trailing backslash continues a line, ``#`` starts a
    comment); inline code spans are read whole. A line's ``pip install ... &&`` and other
    commands joined by ``&&``, ``;`` or ``|`` are left out; a leading ``time`` is dropped.
    """
    found: list[str] = []
    for block in FENCE.findall(text):
        found += _from_shell(block.replace("\\\n", " "))
    for span in INLINE.findall(FENCE.sub("", text)):
        found += _from_shell(span.replace("\n", " "))
    return found


def _from_shell(text: str) -> list[str]:
    out = []
    for line in text.splitlines():
        if "mpc-pinn" not in line:
            continue
        lexer = shlex.shlex(line, posix=True, punctuation_chars=";&|")
        lexer.whitespace_split = True
        lexer.commenters = "#"
        try:
            tokens = list(lexer)
        except ValueError:  # an unbalanced quote: not a shell line
            continue
        segment: list[str] = []
        for token in [*tokens, ";"]:
            if token in (";", "&&", "|", "||", "&"):
                if segment and segment[0] == "time":
                    segment = segment[1:]
                if segment and segment[0] == "mpc-pinn":
                    out.append(shlex.join(segment))
                segment = []
            else:
                segment.append(token)
    return out


def parse(command: str) -> None:
    """Parse ``command`` as ``mpc-pinn`` would; check its ``--set`` keys name real settings.

    Raises:
        ValueError: The parser refused it (its message), or a ``--set`` key is no setting.
    """
    argv = shlex.split(command)[1:]
    if not argv:  # the bare program name, as prose names it
        return
    if any(a.startswith("[") for a in argv):  # a positional would swallow "[--flag"
        raise ValueError("a synopsis with [optional] parts, not a command that runs")
    if len(argv) == 1 and not argv[0].startswith("-"):  # prose naming one: `mpc-pinn report`
        if argv[0] not in _subcommands():
            raise ValueError(f"no command {argv[0]!r}")
        return
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            args = build_parser().parse_args(argv)
    except SystemExit as exit_:
        if exit_.code == 0:  # --help
            return
        raise ValueError((err.getvalue().strip().splitlines() or ["refused"])[-1]) from exit_
    for text in getattr(args, "set", None) or []:
        key = text.partition("=")[0].strip()
        try:
            check_overrides({key: None}, CONTROLLERS, "--set")
        except ConfigError as bad:
            raise ValueError(str(bad)[:200]) from bad


def _subcommands() -> set[str]:
    parser = build_parser()
    (sub,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return set(sub.choices)


def _quoted() -> list[tuple[str, str]]:
    return [
        (str(path.relative_to(ROOT)), cmd) for path in DOCS for cmd in commands(path.read_text())
    ]


def test_the_docs_quote_commands() -> None:
    # The collector sees what the docs quote: the quick start, and a command in every page kind.
    found = {doc for doc, _ in _quoted()}
    assert "README.md" in found and any(d.startswith("docs/results/") for d in found)
    quick = [c for d, c in _quoted() if d == "README.md"]
    assert "mpc-pinn compare" in quick


@pytest.mark.parametrize(("doc", "command"), _quoted())
def test_every_quoted_command_parses(doc: str, command: str) -> None:
    try:
        parse(command)
    except ValueError as err:
        pytest.fail(f"{doc}: `{command}`: {err}")


def test_the_check_fails_on_a_flag_or_key_that_does_not_exist() -> None:
    text = (
        "Run `mpc-pinn fly square_wind --controler dob` or\n\n```bash\n"
        "pip install -e . && mpc-pinn sweep square_wind \\\n  --seeds 1-3 --set mpc.horizn=30\n"
        "mpc-pinn report runs/x  # a comment --not-a-flag\n```\n"
    )
    found = commands(text)
    assert found == [
        "mpc-pinn sweep square_wind --seeds 1-3 --set mpc.horizn=30",
        "mpc-pinn report runs/x",
        "mpc-pinn fly square_wind --controler dob",
    ]
    with pytest.raises(ValueError, match="horizn"):
        parse(found[0])
    parse(found[1])
    with pytest.raises(ValueError, match="controler"):
        parse(found[2])


def _anchors(path: Path) -> set[str]:
    """GitHub's anchors of a Markdown file's headings (lower case, punctuation dropped)."""
    out = set()
    for line in FENCE.sub("", path.read_text()).splitlines():
        if line.startswith("#"):
            title = line.lstrip("#").strip().lower()
            out.add(re.sub(r"[^\w\- ]", "", title).replace(" ", "-"))
    return out


def test_every_relative_link_points_to_a_file_and_heading_that_exist() -> None:
    broken = []
    for path in DOCS:
        for target in LINK.findall(FENCE.sub("", path.read_text())):
            if re.match(r"[a-z]+:", target):  # https:, mailto:
                continue
            file, _, anchor = target.partition("#")
            dest = (path.parent / file).resolve() if file else path
            if not dest.exists():
                broken.append(f"{path.relative_to(ROOT)}: {target}")
            elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
                broken.append(f"{path.relative_to(ROOT)}: {target} (no such heading)")
    assert not broken, broken


def test_results_quoted_in_the_readme_are_the_generated_pages() -> None:
    # Between <!-- results: PAGE --> and <!-- /results -->, every line is one of PAGE's lines,
    # so the README's headline cannot drift from the page the command remakes.
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"<!-- results: (\S+) -->\n(.*?)<!-- /results -->", text, re.S)
    assert blocks
    for page, quoted in blocks:
        lines = set((ROOT / page).read_text().splitlines())
        stray = [ln for ln in quoted.splitlines() if ln.strip() and ln not in lines]
        assert not stray, (page, stray)


def test_no_command_sets_what_is_now_the_default() -> None:
    # Flights are deterministic by default: the old flags for it are noise, except in the
    # history pages, which quote the commands as they were run.
    stale = ("mpc.osqp.time_limit_s=0", "learner.latency_steps=1")
    history = ("docs/results/history.md", "docs/previous_learner.md")
    quoted = [(d, c) for d, c in _quoted() if d not in history]
    assert not [(d, c) for d, c in quoted if any(s in c for s in stale)]


def test_the_readme_stays_a_five_minute_read() -> None:
    # Results and reference belong in docs/; the README keeps what a newcomer needs first.
    assert len((ROOT / "README.md").read_text().splitlines()) <= 300
