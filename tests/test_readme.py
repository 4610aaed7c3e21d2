"""The README's code blocks run as a reader would run them, so the front page cannot drift from the code.

What runs, and how:

- Fenced blocks labelled ``python`` (or ``py``) and ``bash`` (or ``sh``, ``shell``) run; any other block (no
  language, ``toml``, ``text``) is text. A bash or python block is a promise that it runs as written.
- Blocks are grouped by the section they stand in: the lines under a heading (any level, ``#`` to ``######``) up
  to the next heading. Each section with a runnable block is one test, in its own temporary folder holding a copy
  of the checkout (tracked and untracked files git does not ignore; no ``.git``), because the README's commands
  are written for the repository root (``scenes/pinned2.json``). What a block writes stays in that copy.
- Python: a section's python blocks are one program, concatenated in README order, so a later block may use
  names an earlier block of the same section defined, never names from another section. The program runs once,
  with this interpreter and the copy as its working folder (``python -``: the folder is on ``sys.path`` as it is
  for a reader at the repository root), at the place of the section's last python block: a bash block between
  two python blocks runs before the program. The program keeps its README line numbers, so a traceback names the
  README line. Names the program reads but never binds fail the test before anything runs.
- Bash: each block runs verbatim through ``bash -e``, in the section's folder, with this interpreter's ``bin``
  folder first on ``PATH`` (``python``, ``pip`` and ``warpcloth`` are this environment's).
- Set-up lines. ``pip install <this repository>`` (``.``, ``".[extra]"``) does not run: the environment running
  this test is that install (CI's ``.ci/run`` creates it with ``pip install ".[test]"``). The test checks instead
  that warpcloth and the requirements of the named extras are installed here, then runs the rest of the line after
  ``&&``. A line that runs ``pytest`` does not run either (it is this suite: it would recurse); it must stand
  verbatim in ``.ci/run``, which is what runs it. Any other ``pip install`` fails the test: it will not change the
  environment it runs in.
- Overrides. An HTML comment on the line above a fence, ``<!-- readme-test: env NAME=VALUE [NAME=VALUE ...] -->``,
  sets those environment variables for that block (for a python block, for the section's program). Each NAME must
  be named in the README's text outside these comments: a cheaper run must go through an interface the README
  documents, not through a switch only the test knows.

A failure names the README line and the first line of the block it stands in.
"""

from __future__ import annotations

import ast
import builtins
import importlib.metadata
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"
CI_SCRIPT = REPO / ".ci" / "run"
TIMEOUT_S = 1800  # against a hung block only; a cold Warp cache compiles for minutes on two cores

LANGUAGES = {"python": "python", "py": "python", "bash": "bash", "sh": "bash", "shell": "bash"}
FENCE = re.compile(r"^(?P<indent> {0,3})(?P<fence>`{3,}|~{3,})\s*(?P<info>[^`\s]*)")
HEADING = re.compile(r"^ {0,3}#{1,6}\s+(?P<title>.*?)\s*#*\s*$")
DIRECTIVE = re.compile(r"^\s*<!--\s*readme-test:(?P<body>.*?)-->\s*$")
SETUP = re.compile(
    r"^\s*(?:python3? -m )?pip install (?:-e )?"
    r"(?P<target>\.|\.\[(?P<x1>[\w,-]+)\]|\"\.\[(?P<x2>[\w,-]+)\]\"|'\.\[(?P<x3>[\w,-]+)\]')"
    r"\s*(?:&&\s*(?P<rest>.*?))?\s*$"
)
PYTEST = re.compile(r"^\s*(?:python3? -m )?pytest\b")
IGNORED = {".git", ".venv", "venv", "__pycache__", "build", "dist", ".pytest_cache", ".ruff_cache",
           ".ipynb_checkpoints"}


@dataclass
class Block:
    language: str
    line: int  # README line of the block's first line of code (1-based)
    code: list[str]
    directive: str | None  # the body of a ``readme-test:`` comment above the fence

    @property
    def first_line(self) -> str:
        return next((text.strip() for text in self.code if text.strip()), "")

    def where(self) -> str:
        return f"README.md line {self.line} ({self.first_line!r})"


@dataclass
class Section:
    title: str
    line: int
    blocks: list[Block] = field(default_factory=list)


def parse_readme(text: str) -> list[Section]:
    """The README's sections with their runnable blocks, in order."""
    lines = text.splitlines()
    sections = [Section("(before the first heading)", 1)]
    i = 0
    while i < len(lines):
        fence = FENCE.match(lines[i])
        if fence:
            marker, indent = fence["fence"], len(fence["indent"])
            close = re.compile(rf"^ {{0,3}}{re.escape(marker[0])}{{{len(marker)},}}\s*$")
            end = next((j for j in range(i + 1, len(lines)) if close.match(lines[j])), len(lines))
            language = LANGUAGES.get(fence["info"].lower())
            if language:
                code = [text[indent:] if text[:indent].isspace() else text.lstrip() for text in lines[i + 1 : end]]
                above = DIRECTIVE.match(lines[i - 1]) if i > 0 else None
                sections[-1].blocks.append(Block(language, i + 2, code, above["body"].strip() if above else None))
            i = end + 1
            continue
        heading = HEADING.match(lines[i])
        if heading:
            sections.append(Section(heading["title"], i + 1))
        i += 1
    return [s for s in sections if s.blocks]


def slug(title: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", title.lower()).strip("-") or "section"


SECTIONS = parse_readme(README.read_text(encoding="utf-8"))


def test_readme_has_runnable_blocks():
    # Guards the parser: a README rewrite with blocks it no longer recognises would otherwise test nothing.
    assert SECTIONS, "README.md has no ```python or ```bash block"


@pytest.mark.parametrize("section", SECTIONS, ids=[f"{slug(s.title)}-line{s.line}" for s in SECTIONS])
def test_readme_section(section: Section, tmp_path: Path):
    readme = README.read_text(encoding="utf-8")
    total_lines = len(readme.splitlines())
    workdir = copy_checkout(tmp_path / "repo")
    python_blocks = [b for b in section.blocks if b.language == "python"]
    for block in section.blocks:
        env = block_environment(block, readme)
        if block.language == "bash":
            run_bash(block, workdir, tmp_path, total_lines, env)
        elif block is python_blocks[-1]:
            for other in python_blocks[:-1]:
                env.update(block_environment(other, readme))
            run_python(section, python_blocks, workdir, total_lines, env)


def copy_checkout(dest: Path) -> Path:
    """A copy of the checkout as a reader has it: git's tracked and untracked-but-not-ignored files."""
    try:
        listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                                capture_output=True, check=True).stdout.decode().split("\0")
        paths = [REPO / p for p in listed if p]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: everything but VCS and build outputs
        paths = [p for p in REPO.rglob("*") if p.is_file() and not any(
            part in IGNORED or part.endswith(".egg-info") for part in p.relative_to(REPO).parts)]
    for source in paths:
        if source.is_file():  # a tracked file deleted in the working tree is listed but absent
            target = dest / source.relative_to(REPO)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
    return dest


def block_environment(block: Block, readme: str) -> dict[str, str]:
    """The environment variables the block's ``readme-test`` comment sets, each checked to be documented."""
    if block.directive is None:
        return {}
    words = block.directive.split()
    if not words or words[0] != "env":
        pytest.fail(f"{block.where()}: unknown readme-test comment {block.directive!r}", pytrace=False)
    prose = "\n".join(line for line in readme.splitlines() if not DIRECTIVE.match(line))
    overrides = {}
    for word in words[1:]:
        name, sep, value = word.partition("=")
        if not (sep and name):
            pytest.fail(f"{block.where()}: readme-test env takes NAME=VALUE, got {word!r}", pytrace=False)
        if not re.search(rf"\b{re.escape(name)}\b", prose):
            pytest.fail(f"{block.where()}: the override {name} is not documented in the README; only a documented "
                        "interface may make a block cheaper", pytrace=False)
        overrides[name] = value
    return overrides


def padded(blocks: list[Block], total_lines: int, first: str = "") -> str:
    """The blocks' code at their README line numbers, blank lines elsewhere, so errors name README lines."""
    lines = [""] * total_lines
    lines[0] = first
    for block in blocks:
        lines[block.line - 1 : block.line - 1 + len(block.code)] = block.code
    return "\n".join(lines) + "\n"


def run_python(section: Section, blocks: list[Block], workdir: Path, total_lines: int, env: dict[str, str]):
    source = padded(blocks, total_lines)

    def at(line: int) -> str:
        block = next((b for b in reversed(blocks) if b.line <= line), blocks[0])
        return f"README.md line {line}, in the block from line {block.line} ({block.first_line!r})"

    try:
        tree = ast.parse(source)
    except SyntaxError as error:
        pytest.fail(f"{at(error.lineno or blocks[0].line)}: {error.msg}", pytrace=False)
    unbound = unbound_names(tree)
    if unbound:
        names = ", ".join(f"{name} (line {line})" for name, line in unbound.items())
        pytest.fail(f"{at(min(unbound.values()))}: section {section.title!r} uses names it never defines: {names}. "
                    "A section's python blocks must run on their own.", pytrace=False)
    proc = subprocess.run([sys.executable, "-"], input=source, cwd=workdir, env=environment(env), text=True,
                          capture_output=True, timeout=TIMEOUT_S, check=False)
    if proc.returncode != 0:
        lines = [int(n) for n in re.findall(r'File "<stdin>", line (\d+)', proc.stderr)]
        starts = ", ".join(str(b.line) for b in blocks)
        where = at(lines[-1]) if lines else f"section {section.title!r}, python blocks from README.md lines {starts}"
        pytest.fail(f"{where}: python exited with {proc.returncode}\n{tail(proc)}", pytrace=False)


def unbound_names(tree: ast.Module) -> dict[str, int]:
    """Names read somewhere in ``tree`` and bound nowhere in it (nor builtins), with the line of their first read.

    Coarse on purpose (no scopes, no order): it catches a snippet that uses what it never defines, and leaves a use
    before the definition to the run. A star import turns it off.
    """
    bound = set(dir(builtins)) | {"__file__", "__builtins__"}
    reads: dict[str, int] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and any(alias.name == "*" for alias in node.names):
            return {}
        if isinstance(node, ast.Name):
            if isinstance(node.ctx, ast.Load):
                reads[node.id] = min(reads.get(node.id, node.lineno), node.lineno)
            else:
                bound.add(node.id)
        elif isinstance(node, ast.alias):
            bound.add((node.asname or node.name).split(".")[0])
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            bound.add(node.name)
        elif isinstance(node, ast.arg):
            bound.add(node.arg)
        elif isinstance(node, (ast.ExceptHandler, ast.MatchAs, ast.MatchStar)) and node.name:
            bound.add(node.name)
        elif isinstance(node, ast.MatchMapping) and node.rest:
            bound.add(node.rest)
        elif isinstance(node, (ast.Global, ast.Nonlocal)):
            bound.update(node.names)
    return {name: line for name, line in sorted(reads.items(), key=lambda kv: kv[1]) if name not in bound}


def run_bash(block: Block, workdir: Path, tmp_path: Path, total_lines: int, env: dict[str, str]):
    ci_lines = {line.strip() for line in CI_SCRIPT.read_text().splitlines()} if CI_SCRIPT.is_file() else set()
    code = []
    for offset, line in enumerate(block.code):
        where = f"README.md line {block.line + offset} ({line.strip()!r}, block from line {block.line})"
        setup = SETUP.match(line)
        if setup:
            extras = next((x for x in (setup["x1"], setup["x2"], setup["x3"]) if x), "")
            missing = missing_requirements([x for x in extras.split(",") if x])
            if missing:
                pytest.fail(f"{where}: the install it stands for is not this environment: missing "
                            f"{', '.join(missing)}", pytrace=False)
            line = setup["rest"] or ""
        elif "pip install" in line:
            pytest.fail(f"{where}: installs something other than this repository; the test will not run pip",
                        pytrace=False)
        if PYTEST.match(line):
            if block.code[offset].strip() not in ci_lines:
                pytest.fail(f"{where}: runs pytest, which this test cannot run (it is this suite); the line must "
                            f"stand verbatim in {CI_SCRIPT.relative_to(REPO)}, which runs it", pytrace=False)
            line = ""
        code.append(line)
    if not any(line.strip() for line in code):
        return  # only set-up lines, checked above
    script = tmp_path / f"readme-line{block.line}.sh"
    trap = """trap 'echo "README.md line $LINENO: exit status $?" >&2' ERR"""
    script.write_text(padded([Block("bash", block.line, code, None)], total_lines, first=trap))
    proc = subprocess.run(["bash", "-e", str(script)], cwd=workdir, env=environment(env), text=True,
                          capture_output=True, timeout=TIMEOUT_S, check=False)
    if proc.returncode != 0:
        failed = re.findall(r"README\.md line (\d+): exit status", proc.stderr)
        line = f"README.md line {failed[-1]}" if failed else block.where()
        pytest.fail(f"{line}, in the block from line {block.line} ({block.first_line!r}): bash exited with "
                    f"{proc.returncode}\n{tail(proc)}", pytrace=False)


def missing_requirements(extras: list[str]) -> list[str]:
    """What of warpcloth and its base and ``extras`` requirements is not installed in this environment."""
    try:
        dist = importlib.metadata.distribution("warpcloth")
    except importlib.metadata.PackageNotFoundError:
        return ["warpcloth"]
    missing = [] if Path(sys.executable).with_name("warpcloth").exists() else ["the warpcloth console script"]
    for requirement in dist.requires or []:
        spec, _, marker = requirement.partition(";")
        extra = re.search(r"""extra\s*==\s*["']([\w-]+)["']""", marker)
        if (extra.group(1) not in extras) if extra else marker.strip():
            continue  # another extra's, or a marker this check does not evaluate
        name = re.match(r"[A-Za-z0-9._-]+", spec.strip()).group(0)
        try:
            importlib.metadata.distribution(name)
        except importlib.metadata.PackageNotFoundError:
            missing.append(name)
    return missing


def environment(overrides: dict[str, str]) -> dict[str, str]:
    env = dict(os.environ, **overrides)
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    return env


def tail(proc: subprocess.CompletedProcess, chars: int = 4000) -> str:
    return f"--- stdout ---\n{proc.stdout[-chars:]}\n--- stderr ---\n{proc.stderr[-chars:]}"
