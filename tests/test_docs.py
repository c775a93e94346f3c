"""The manual holds what the code does: every `vcrl` command it shows exists with the options and choices it
shows, every link and section it points to is there, every file of the repository it names exists."""

import re
import shlex
from pathlib import Path

import click
import pytest

from vcrl.cli import main

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCED = re.compile(r"```[a-z]*\n(.*?)```", re.S)


def _prose(page: Path) -> str:
    return FENCED.sub("", page.read_text())


def shown_commands(text: str) -> list[str]:
    """The `vcrl ...` command lines of fenced blocks (comments cut) and inline code spans."""
    found = []
    for block in FENCED.findall(text):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.strip()
            if re.match(r"(\.venv/bin/)?vcrl\s", line):
                found.append(line.split(" #")[0].strip())
    found += re.findall(r"`((?:\.venv/bin/)?vcrl [^`]+)`", FENCED.sub("", text))
    return found


def command_problems(line: str) -> list[str]:
    """What in one shown command the CLI does not have. Placeholders (`RUN`, `T1,T2,...`), optional parts in
    brackets and alternatives (`a|b`) are read as the manual means them: only literal choices are checked."""
    tokens = [t.strip("[]") for t in shlex.split(line.replace("\n", " "))][1:]
    tokens = [t for t in tokens if t and t != "..."]
    if not tokens or tokens[0].startswith("-") or tokens[0].isupper():  # `vcrl --version`, `vcrl COMMAND --help`
        return []
    command = main.commands.get(tokens[0])
    if command is None:
        return [f"no command {tokens[0]}"]
    options = {name: p for p in command.params for name in p.opts + p.secondary_opts}
    problems = []
    for i, token in enumerate(tokens[1:], 1):
        if not token.startswith("--") or token == "--help":
            continue
        name, _, value = token.partition("=")
        param = options.get(name)
        if param is None:
            problems.append(f"vcrl {tokens[0]} has no option {name}")
            continue
        if not value and not param.is_flag and i + 1 < len(tokens) and not tokens[i + 1].startswith("-"):
            value = tokens[i + 1]
        if isinstance(param.type, click.Choice) and value and not re.search(r"[A-Z]|\.\.\.", value):
            problems += [
                f"vcrl {tokens[0]} {name} has no choice {choice!r}"
                for choice in value.split("|")
                if choice not in param.type.choices
            ]
    return problems


def test_the_checks_of_a_shown_command_find_what_the_cli_lacks():
    assert command_problems("vcrl eval --run RUN --vision-final-only") == []
    assert command_problems("vcrl hyperfit [--run runs/main] [--obs numeric] [--seed 0] --regenerate") == []
    assert command_problems("vcrl eval --run RUN --final-only") == ["vcrl eval has no option --final-only"]
    assert command_problems("vcrl ppo --task reaching|grasping") == ["vcrl ppo --task has no choice 'grasping'"]
    assert command_problems("vcrl train --run RUN") == ["no command train"]
    assert shown_commands("run `vcrl eval --run DIR` or\n```bash\nvcrl report DIR  # the report\n```\n") == [
        "vcrl report DIR",
        "vcrl eval --run DIR",
    ]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_command_the_manual_shows_exists_with_its_options(page):
    problems = [f"`{line}`: {p}" for line in shown_commands(page.read_text()) for p in command_problems(line)]
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_option_the_manual_names_alone_exists(page):
    """An option in prose (`--vision-final-only`) is one of a vcrl command's or of a script's or benchmark's."""
    options = {"--help", "--version"} | {name for c in main.commands.values() for p in c.params for name in p.opts}
    options |= {name for c in main.commands.values() for p in c.params for name in p.secondary_opts}
    scripts = " ".join(p.read_text() for folder in ("scripts", "benchmarks") for p in (ROOT / folder).glob("*.*"))
    named = set(re.findall(r"`(--[\w-]+)[^`]*`", _prose(page)))
    unknown = sorted(name for name in named - options if not re.search(rf"['\"]{name}['\"\s]", scripts))
    assert not unknown, ", ".join(unknown)


def github_anchors(page: Path) -> set[str]:
    """The anchors GitHub gives a page's headings: lower case, punctuation but - and _ dropped, spaces as -,
    a repeated heading numbered."""
    seen, anchors = {}, set()
    for heading in re.findall(r"^#{1,6} (.+)$", _prose(page), re.M):
        text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading keeps its text
        anchor = re.sub(r"[^\w\- ]", "", text.strip().lower()).replace(" ", "-")
        n = seen.get(anchor, 0)
        seen[anchor] = n + 1
        anchors.add(anchor if n == 0 else f"{anchor}-{n}")
    return anchors


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_link_of_the_manual_reaches_its_file_and_section(page):
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", _prose(page)):
        if re.match(r"[a-z]+:", target):
            continue
        path, _, anchor = target.partition("#")
        dest = page.parent / path if path else page
        if not dest.exists():
            broken.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in github_anchors(dest):
            broken.append(f"{target}: no such section")
    assert not broken, "\n".join(broken)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_file_of_the_repository_the_manual_names_exists(page):
    named = re.findall(r"`((?:configs|scripts|benchmarks|docs|tests|vcrl|requirements)/[\w./-]+)`", _prose(page))
    placeholder = re.compile(r"[A-Z]{3,}|/[A-Z]\w*-v\d")  # TASK, NAME; gymnasium ids such as vcrl/Reaching-v0
    missing = [path for path in named if not placeholder.search(path) and not (ROOT / path).exists()]
    assert not missing, ", ".join(missing)


def test_a_heading_gets_the_anchor_github_gives_it(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("# Four tasks at the study's numbers (`configs/cl_rl_baselines.yaml`)\n## Speed\n## Speed\n")
    assert github_anchors(page) == {
        "four-tasks-at-the-studys-numbers-configscl_rl_baselinesyaml",
        "speed",
        "speed-1",
    }
