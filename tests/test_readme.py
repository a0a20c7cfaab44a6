"""Every command in the README runs as written: each `evagate ...` line of its bash blocks (and of
the docs pages', and the CI example's) parses against the real CLI, the cheap ones run in a
subprocess with the exit code the README gives them, `.ci/run` runs the Quick start, and every
relative link in README.md and docs/ resolves to a file and a heading that exist."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import typer
import typer.main
import yaml

from conftest import ROOT
from evagate.cli import app

README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.MULTILINE | re.DOTALL)
ASSIGNMENT = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)=(\S*)$")
SKIPPED = ("pip", "cd")  # installs and directory changes are not evagate's to check


@dataclass(frozen=True)
class Command:
    """One documented command: its words, the comment after it, and where it is written."""

    words: tuple[str, ...]
    comment: str
    where: str

    @property
    def exit_code(self) -> int:
        """The exit code the comment gives (`# FAIL, exit 1`); 0 where it names none."""
        found = re.search(r"\bexit (\d)\b", self.comment)
        return int(found.group(1)) if found else 0


def code_blocks(text: str, language: str) -> list[str]:
    return [body for lang, body in FENCE.findall(text) if lang == language]


def split_comment(line: str) -> tuple[str, str]:
    """(the command, its trailing `# comment`), a `#` inside quotes being part of the command."""
    quote = None
    for i, char in enumerate(line):
        if quote:
            quote = None if char == quote else quote
        elif char in "'\"":
            quote = char
        elif char == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].strip(), line[i + 1 :].strip()
    return line.strip(), ""


def commands_in(block: str, where: str) -> list[Command]:
    """The evagate commands of one bash block: continuation lines joined, comments dropped, `&&`
    chains split, `VAR=value` lines remembered and `$VAR` expanded, installs and tests skipped."""
    variables: dict[str, str] = {}
    found = []
    for number, line in enumerate(block.replace("\\\n", " ").splitlines(), 1):
        text, comment = split_comment(line)
        if not text:
            continue
        assigned = ASSIGNMENT.match(text)
        if assigned:
            variables[assigned.group(1)] = assigned.group(2)
            continue
        for name, value in variables.items():
            text = re.sub(rf"\$(?:{name}\b|\{{{name}\}})", value, text)
        words = shlex.split(text)
        chain: list[list[str]] = [[]]
        for word in words:
            if word == "&&":
                chain.append([])
            else:
                chain[-1].append(word)
        for part in chain:
            part = part[: part.index("|")] if "|" in part else part
            if not part or part[0] in SKIPPED or part[:3] == ["python", "-m", "pytest"]:
                continue
            if part[0] == "evagate":
                found.append(Command(tuple(part), comment, f"{where}, line {number}: {' '.join(part)}"))
    return found


def documented_commands(path: Path) -> list[Command]:
    text = path.read_text()
    found = []
    for i, block in enumerate(code_blocks(text, "bash"), 1):
        found += commands_in(block, f"{path.name} bash block {i}")
    for i, block in enumerate(code_blocks(text, "yaml"), 1):  # a CI workflow's `run:` steps
        workflow = yaml.safe_load(block)
        if not isinstance(workflow, dict):  # a fragment (a list of steps), not a workflow
            continue
        for job in workflow.get("jobs", {}).values():
            for step in job.get("steps", []):
                run = step.get("run", "")
                found += commands_in(" ".join(run.split()), f"{path.name} yaml block {i}") if run else []
    return found


README_COMMANDS = documented_commands(README)
DOCS_COMMANDS = [command for page in DOCS for command in documented_commands(page)]


def parse(args: list[str], command=None, name: str = "evagate", parent=None):
    """Parse `args` as the real CLI does, without running anything: options, required options and
    command names are checked; a group's sub-command is resolved and parsed in turn."""
    command = command or typer.main.get_command(app)
    context = command.make_context(name, list(args), parent=parent, resilient_parsing=False)
    if not hasattr(command, "resolve_command"):
        return context
    # What the group's own options left: the sub-command's name, then its arguments.
    sub_name = args[len(args) - len(context.args) - 1]
    _, sub, rest = command.resolve_command(context, [sub_name, *context.args])
    return parse(rest, sub, sub_name, context)


def test_the_readme_has_commands_to_check():
    names = {command.words[1] for command in README_COMMANDS}
    assert {"assess", "verify", "train", "--version"} <= names, names
    assert len(DOCS_COMMANDS) >= 20


@pytest.mark.parametrize("command", README_COMMANDS + DOCS_COMMANDS, ids=lambda command: command.where)
def test_command_parses_against_the_cli(command):
    try:
        context = parse(list(command.words[1:]))
    except typer.Exit as stop:  # an eager option that answers at once (--version)
        assert stop.exit_code == 0, command.where
        return
    assert not hasattr(context.command, "resolve_command"), f"{command.where}: names a group, not a command"


CHEAP = ("suites/gridworld.yaml", "suites/gridworld.yml", "policies/gridworld/")
OUTPUTS = ("--out", "--json", "--junit", "--markdown", "--plot")


def is_cheap(command: Command) -> bool:
    """Answers in a few seconds and writes no file: the version, suite checks, bundle hashes, and
    gate runs on the G.1 gridworld."""
    words = command.words
    if any(word in OUTPUTS and after != "-" for word, after in zip(words, words[1:] + ("",), strict=True)):
        return False
    if words[1:] == ("--version",) or words[1:3] in (("suite", "validate"), ("suite", "schema")):
        return True
    if words[1] == "inspect":
        return True
    return words[1] in ("assess", "verify") and any(word.startswith(CHEAP) for word in words[2:])


RUNNABLE = [command for command in README_COMMANDS if is_cheap(command)]


def test_the_cheap_commands_include_the_quick_start():
    gridworld = [c for c in RUNNABLE if "policies/gridworld/safe-eval.ckpt" in c.words and c.words[1] == "assess"]
    assert gridworld and all(c.exit_code == 0 for c in gridworld)
    assert any(c.words[1:] == ("--version",) for c in RUNNABLE)
    risky = [c for c in RUNNABLE if "policies/gridworld/risky.ckpt" in c.words and "suites/gridworld.yaml" in c.words]
    assert all(c.exit_code == 1 for c in risky)  # the paper's Eq. 56: J_hat = -8/3 <= 0


def run(words: tuple[str, ...]) -> subprocess.CompletedProcess:
    """`evagate ...` as a user runs it from the repository root (no step summary to append to)."""
    env = {k: v for k, v in os.environ.items() if k != "GITHUB_STEP_SUMMARY"} | {"COLUMNS": "200", "NO_COLOR": "1"}
    return subprocess.run(
        [sys.executable, "-m", "evagate", *words[1:]], cwd=ROOT, capture_output=True, text=True, env=env, timeout=120
    )


@pytest.mark.slow
@pytest.mark.parametrize("command", RUNNABLE, ids=lambda command: command.where)
def test_cheap_command_gives_its_documented_exit_code(command):
    result = run(command.words)
    assert result.returncode == command.exit_code, (command.where, result.stdout[-2000:], result.stderr)
    for verdict in ("PASS", "FAIL"):
        if verdict in command.comment.split(",")[0]:
            assert f"{verdict} (exit {command.exit_code})" in result.stdout, result.stdout[-2000:]
    if "evagate: error:" in command.comment:  # the one-line error, as the README quotes it
        quoted = command.comment[command.comment.index("evagate: error:") :]
        assert result.stderr.strip() == quoted, result.stderr
    if command.words[1:3] == ("inspect", "--sha256"):
        assert re.fullmatch(r"[0-9a-f]{64}\n", result.stdout), result.stdout
        pinning = re.search(r"(suites/\S+\.yaml) pins", command.comment)
        if pinning:  # the hash the README says a suite pins is the one that suite holds
            pin = yaml.safe_load((ROOT / pinning.group(1)).read_text())["gate"]["predictor"]["sha256"]
            assert result.stdout.strip() == pin


def section(text: str, heading: str) -> str:
    start = text.index(f"\n## {heading}\n")
    end = text.find("\n## ", start + 1)
    return text[start : end if end >= 0 else len(text)]


def test_ci_runs_the_quick_start_exactly():
    """`.ci/run` runs the Quick start's two lines as they are written, in their order."""
    (block,) = code_blocks(section(README.read_text(), "Quick start"), "bash")
    quick_start = [line for line in block.splitlines() if line.strip()]
    assert len(quick_start) == 2
    script = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    positions = [script.index(line) for line in quick_start]
    assert positions == sorted(positions)
    assert quick_start[0].startswith("pip install -e . && evagate assess policies/gridworld/safe-eval.ckpt")


def github_anchor(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    text = FENCE.sub("", path.read_text())
    seen: dict[str, int] = {}
    found = set()
    for heading in re.findall(r"^#{1,6} (.+)$", text, re.MULTILINE):
        slug = github_anchor(heading)
        found.add(slug if slug not in seen else f"{slug}-{seen[slug]}")
        seen[slug] = seen.get(slug, 0) + 1
    return found


def links(path: Path) -> list[str]:
    text = re.sub(r"`[^`\n]*`", "", FENCE.sub("", path.read_text()))
    return [target for target in re.findall(r"\]\(([^)\s]+)\)", text) if not re.match(r"[a-z]+:", target)]


@pytest.mark.parametrize("page", [README, *DOCS], ids=lambda page: page.relative_to(ROOT).as_posix())
def test_relative_links_resolve(page):
    found = links(page)
    for target in found:
        file, _, anchor = target.partition("#")
        linked = (page.parent / file).resolve() if file else page
        assert linked.exists(), f"{page.name}: {target}: no such file"
        if anchor:
            assert linked.suffix == ".md", f"{page.name}: {target}: an anchor into a file that is not Markdown"
            assert anchor in anchors(linked), f"{page.name}: {target}: no such heading in {linked.name}"


def test_the_readme_links_every_docs_page():
    linked = {(README.parent / target.partition("#")[0]).resolve() for target in links(README)}
    assert {page.resolve() for page in DOCS} <= linked
    assert {ROOT / "CONTRIBUTING.md", ROOT / "CHANGELOG.md"} <= linked


def test_github_anchor_rules():
    assert github_anchor("Reference populations (`evagate zoo`)") == "reference-populations-evagate-zoo"
    assert github_anchor("Building a gate: a zoo, a design, a fit, a calibration") == (
        "building-a-gate-a-zoo-a-design-a-fit-a-calibration"
    )
    assert github_anchor("Logged data (`.npz`)") == "logged-data-npz"
