"""The docs run as written: every python block executes (a notebook page's blocks in
order, in one namespace), and every command in a shell block is copy-pasteable (a
.venv/bin/ prefix, no `a | b` or [optional] notation) and is accepted by the command it
calls (train commands parse and validate; sweep and reproduce commands pass their
--dry-run)."""

from __future__ import annotations

import inspect
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [
    ROOT / "README.md",
    *sorted((ROOT / "docs").glob("*.md")),
    *sorted((ROOT / "docs" / "research").glob("*.md")),
]
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.M | re.S)
#: What a shell line in the docs may start with.
PREFIXES = (".venv/bin/", "bash ", "cd ", "export ", "git ", "nohup ", "python3 -m venv ")
#: Commands a doc may pipe into (anything else after " | " reads as "a or b").
PIPES = ("tail", "head", "grep", "less", "tee", "sort")
#: Pages whose python blocks build on one another, as a notebook's cells do: run in
#: order, in one namespace (each other page's blocks run on their own).
NOTEBOOKS = (ROOT / "docs" / "api.md",)


def blocks(kind: str, docs: list[Path] = DOCS) -> list[tuple[str, str]]:
    out = []
    for path in docs:
        for lang, body in FENCE.findall(path.read_text()):
            if lang == kind:
                out.append((f"{path.name}:{body.splitlines()[0][:40]}", body))
    return out


def shell_commands() -> list[tuple[str, str]]:
    cmds = []
    for name, body in blocks("bash"):
        joined = body.replace("\\\n", " ")
        for line in joined.splitlines():
            line = line.split("  #")[0].split(" # ")[0].strip()
            if line and not line.startswith("#"):
                cmds.append((name, line))
    return cmds


def test_docs_have_commands_and_python():
    assert len(shell_commands()) > 30 and len(blocks("python")) >= 2


@pytest.mark.parametrize(("where", "cmd"), shell_commands())
def test_shell_lines_are_copy_pasteable(where, cmd):
    assert cmd.startswith(PREFIXES), f"{where}: {cmd!r} lacks a .venv/bin/ (or bash) prefix"
    assert not re.search(r"\[--?\w", cmd), f"{where}: {cmd!r} has [optional] notation"
    for part in cmd.split(" | ")[1:]:
        assert part.split()[0] in PIPES, f"{where}: {cmd!r} reads as alternatives"


def _mira_commands():
    return [
        (w, shlex.split(c)[1:])
        for w, c in shell_commands()
        if c.startswith(".venv/bin/mira ") and "<" not in c
    ]


@pytest.mark.parametrize(("where", "argv"), _mira_commands())
def test_mira_commands_are_accepted(where, argv, tmp_path, monkeypatch, capsys):
    from mira_marl import cli
    from mira_marl.training.train_args import parse_train_args

    monkeypatch.chdir(tmp_path)
    cmd, rest = argv[0], argv[1:]
    if cmd == "train":
        if "--resume" in rest or "--config" in rest:
            pytest.skip("names a run or file of the reader's")
        parse_train_args(rest, quiet=True).validate()
        assert "deprecated" not in capsys.readouterr().err
    elif cmd in ("sweep", "reproduce") and "--resume" not in rest and ".toml" not in " ".join(rest):
        cli.main([cmd, *rest, "--dry-run"])
        out = capsys.readouterr()
        assert "trials (valid)" in out.out and "deprecated" not in out.err
    elif cmd in cli.COMMANDS:
        params = {p.replace("-", "_") for p in inspect.signature(cli.COMMANDS[cmd]).parameters}
        for token in rest:
            if token.startswith("--"):
                flag = token[2:].split("=")[0].replace("-", "_").removeprefix("no_")
                assert flag in params, f"{where}: mira {cmd} has no --{flag}"


@pytest.mark.parametrize(
    ("where", "code"), blocks("python", [p for p in DOCS if p not in NOTEBOOKS])
)
def test_python_blocks_run(where, code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # anything a block writes (runs/) lands here
    exec(compile(code, where, "exec"), {"__name__": "__doc__"})


@pytest.mark.parametrize("page", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_pages_run_in_order(page, tmp_path, monkeypatch):
    cells = blocks("python", [page])
    assert len(cells) >= 3, f"{page.name} has no notebook to run"
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "__doc__"}
    for where, code in cells:  # one namespace: a later cell reads an earlier one's names
        exec(compile(code, where, "exec"), namespace)
