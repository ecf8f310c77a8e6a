"""The README's commands still run and every link in the README and docs/ resolves.

A command block of the README is read line by line: a ``make`` line must name a target of the
Makefile, a ``python -m MODULE`` line must name a module whose ``--help`` exits 0 and lists every
flag the line uses, a ``prefect deployment run`` line must name a registered deployment. A line of
any other kind fails the test, so a new kind of command in the README comes with its check.
"""

from __future__ import annotations

import importlib
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
PAGES = [README, *sorted((REPO / "docs").glob("*.md"))]

#: runs each module's --help in one process (torch and Prefect imported once), prints JSON
HELP_DRIVER = """
import contextlib, io, json, runpy, sys
out = {}
for module in sys.argv[1:]:
    sys.argv = [module, "--help"]
    text = io.StringIO()
    code = 0
    with contextlib.redirect_stdout(text), contextlib.redirect_stderr(text):
        try:
            runpy.run_module(module, run_name="__main__", alter_sys=True)
        except SystemExit as stop:
            code = stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 1)
    out[module] = {"code": code, "help": text.getvalue()}
print(json.dumps(out))
"""


def command_lines(markdown: str) -> list[str]:
    """The commands of every bash block: comments and continuations resolved."""
    lines: list[str] = []
    for block in re.findall(r"```bash\n(.*?)```", markdown, flags=re.S):
        pending = ""
        for raw in block.splitlines():
            line = raw.split(" # ")[0].split("\t#")[0].rstrip()
            if line.strip().startswith("#") or not line.strip():
                continue
            if line.endswith("\\"):
                pending += line[:-1] + " "
                continue
            lines.append((pending + line).strip())
            pending = ""
    return lines


def classify(line: str) -> tuple[str, str, list[str]]:
    """(kind, name, flags) of one command line."""
    words = shlex.split(line)
    if words[0] == "make":
        return "make", words[1], []
    if words[0] == "export":
        return "export", words[1].split("=")[0], []
    flags = [w.split("=")[0] for w in words if w.startswith("--")]
    if words[0].endswith("python") and words[1] == "-m":
        return "module", words[2], flags
    if words[0].endswith("prefect") and words[1:3] == ["deployment", "run"]:
        return "deployment", words[3], flags
    raise AssertionError(f"the README's command {line!r} is of a kind this test does not check")


def test_readme_command_kinds_are_known() -> None:
    kinds = {classify(line)[0] for line in command_lines(README.read_text())}
    assert {"make", "module", "deployment"} <= kinds


def test_readme_make_targets_exist() -> None:
    makefile = (REPO / "Makefile").read_text()
    targets = set(re.findall(r"^([A-Za-z][\w-]*):", makefile, flags=re.M))
    named = [name for kind, name, _ in map(classify, command_lines(README.read_text())) if kind == "make"]
    assert named and set(named) <= targets, sorted(set(named) - targets)
    prose = set(re.findall(r"`make ([\w-]+)", README.read_text()))
    assert prose <= targets, sorted(prose - targets)


def test_readme_deployments_exist() -> None:
    from deployments.register import deployment_specs

    registered = set()
    for spec in deployment_specs():
        path, _, attr = spec["entrypoint"].partition(":")
        flow = getattr(importlib.import_module(path.removesuffix(".py").replace("/", ".")), attr)
        registered.add(f"{flow.name}/{spec['name']}")
    named = [name for kind, name, _ in map(classify, command_lines(README.read_text())) if kind == "deployment"]
    assert named and set(named) <= registered, sorted(set(named) - registered)


def test_readme_modules_answer_help_with_their_flags() -> None:
    commands = [c for c in map(classify, command_lines(README.read_text())) if c[0] == "module"]
    modules = sorted({name for _, name, _ in commands})
    run = subprocess.run(
        [sys.executable, "-c", HELP_DRIVER, *modules], cwd=REPO, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stderr[-2000:]
    helps = json.loads(run.stdout.strip().splitlines()[-1])
    for module in modules:
        assert helps[module]["code"] == 0, f"{module} --help: {helps[module]['help'][-500:]}"
    for _, module, flags in commands:
        missing = [f for f in flags if f not in helps[module]["help"]]
        assert not missing, f"{module} has no {missing}"


def slug(heading: str) -> str:
    """The anchor a Markdown heading gets (GitHub's rule)."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    return {slug(h) for h in re.findall(r"^#+ (.+)$", text, flags=re.M)}


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_links_resolve(page: Path) -> None:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+://", target):
            continue
        path, _, anchor = target.partition("#")
        where = (page.parent / path).resolve() if path else page
        unanchored = bool(anchor) and where.suffix == ".md" and where.exists() and anchor not in anchors(where)
        if not where.exists() or unanchored:
            broken.append(target)
    assert not broken, f"{page.name}: {broken}"


def test_slug_follows_headings() -> None:
    assert slug("The grid: flow `cabi`, deployments, dashboard") == "the-grid-flow-cabi-deployments-dashboard"
    assert slug("Authentication") == "authentication"


def test_readme_stays_a_front_door() -> None:
    assert len(README.read_text().splitlines()) <= 150
