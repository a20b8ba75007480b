"""The repository stands alone: what its docs and code cite is inside it (or the paper, cited by title)."""

import re
import subprocess

from conftest import ROOT

OUTSIDE = re.compile(r"\.\./shared|DESIGN\.md|op-rl-paper\.md")


def tracked_text_files():
    names = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    for name in names.splitlines():
        path = ROOT / name
        if path.suffix in {".py", ".md", ".toml", ".txt", ".cfg"} or path.name in {"Makefile", "run"}:
            yield path


def test_nothing_cites_a_file_outside_the_repository():
    hits = [
        f"{path.relative_to(ROOT)}:{n}: {line.strip()}"
        for path in tracked_text_files()
        if path.name != "test_docs.py"
        for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1)
        if OUTSIDE.search(line)
    ]
    assert not hits, "\n".join(hits)


def test_the_architecture_document_names_every_room_of_the_package():
    text = (ROOT / "ARCHITECTURE.md").read_text()
    rooms = {p.stem for p in (ROOT / "oprl_cli").glob("*.py") if p.stem != "__init__"}
    rooms |= {p.name for p in (ROOT / "oprl_cli").iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    rooms |= {p.stem for p in (ROOT / "oprl_cli" / "balance").glob("*.py") if p.stem != "__init__"}
    missing = sorted(r for r in rooms if not re.search(rf"\b{re.escape(r)}(\.py|/)", text))
    assert not missing, f"ARCHITECTURE.md does not say what these are: {missing}"


def imported_modules(path):
    """Every oprl_cli/envs module a file imports, at module level or inside functions."""
    import ast

    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
    return {m for m in found if m.split(".")[0] in ("oprl_cli", "envs")}


def test_imports_go_one_way_config_below_registry_below_experiments():
    """ARCHITECTURE.md, Rooms: config.py knows no env construction; experiments.py sits above both."""
    pkg = ROOT / "oprl_cli"
    config, registry = imported_modules(pkg / "config.py"), imported_modules(pkg / "registry.py")
    assert not config & {"oprl_cli.registry", "oprl_cli.experiments"}, config
    assert "oprl_cli.experiments" not in registry, registry
    assert {"oprl_cli.config", "oprl_cli.registry"} <= imported_modules(pkg / "experiments.py")


def test_schemes_and_learners_read_env_info_not_the_registry():
    """ARCHITECTURE.md, Rooms: balance/ and learners/ read `env_info.py` (EnvInfo, features); the registry
    sits above them (it reads balance/rules.py's RULES and learners/networks.py), so no import of it
    from below, not even inside a function, except `oprl clauses`' probe (balance/probe.py builds an env)."""
    pkg = ROOT / "oprl_cli"
    for path in sorted([*(pkg / "balance").glob("*.py"), *(pkg / "learners").glob("*.py"), pkg / "env_info.py"]):
        if path.name == "probe.py":
            continue
        assert "oprl_cli.registry" not in imported_modules(path), path.name
    assert {"oprl_cli.balance.rules", "oprl_cli.env_info"} <= imported_modules(pkg / "registry.py")
    for section in ("bench_envs.py", "bench_population.py", "bench_base.py"):  # bench.py sits above them
        assert "oprl_cli.bench" not in imported_modules(pkg / section), section


# The user docs: README.md (five minutes), docs/ (one topic a page), results/README.md (the index of
# result sets). Generated numbers are included between markers, never copied by hand.
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINKED = [*DOCS, ROOT / "results" / "README.md", ROOT / "ARCHITECTURE.md"]
INCLUDE = re.compile(r"^<!-- include: (?P<path>\S+) -->\n(?P<body>.*?)^<!-- end include -->$", re.M | re.S)
URL = re.compile(r"\b(?:https?|mailto):\S+")
DATE = re.compile(r"\b20\d\d-\d\d-\d\d\b")
HEX = re.compile(r"\b[0-9a-f]{7,40}\b")
ISSUE = re.compile(r"\bissues? #?\d+", re.I)
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
INLINE_CODE = re.compile(r"`([^`\n]+)`")


def split_code(text):
    """(prose, code blocks) of a markdown file: fenced blocks, and indented blocks (4 spaces or a tab,
    after a blank line; an indented line right after prose is that paragraph's continuation)."""
    prose, code, block = [], [], []
    fenced = indented = False
    previous_blank = True
    for line in text.splitlines():
        if line.startswith("```"):
            fenced = not fenced
            block.append(line)
        elif fenced:
            block.append(line)
        elif line.startswith(("    ", "\t")) and (indented or previous_blank):
            indented = True
            block.append(line)
        else:
            indented = False
            if block:
                code.append("\n".join(block))
                block = []
            prose.append(line)
        previous_blank = not line.strip()
    if block:
        code.append("\n".join(block))
    return "\n".join(prose), code


def without_code(text):
    """The prose of a markdown file: code blocks and URLs removed (inline code kept)."""
    return URL.sub(" ", split_code(text)[0])


def code_of(text):
    """Everything in a markdown file that is code: its code blocks and its inline code spans."""
    prose, blocks = split_code(text)
    return blocks + INLINE_CODE.findall(prose)


def commit_hashes(text):
    """Words that look like git commit hashes (7-40 hex digits with a digit and a letter), outside code and URLs."""
    return [word for word in HEX.findall(without_code(text)) if re.search(r"\d", word) and re.search(r"[a-f]", word)]


def test_the_hash_detector_finds_hashes_and_not_numbers():
    assert commit_hashes("measured at code 9db69f6, resumed at bb680de") == ["9db69f6", "bb680de"]
    assert not commit_hashes("doi:10.1109/TNNLS.2021.3080521, 400,000 env steps, 1000000, deadbeef, a2c")
    assert not commit_hashes("see https://example.org/commit/9db69f6 and\n\n    git show 9db69f6\n")


def includes(path):
    return list(INCLUDE.finditer(path.read_text()))


def test_every_included_block_is_the_named_file_exactly():
    """`<!-- include: results/X.md -->` ... `<!-- end include -->` holds X.md as it is (refresh the blocks
    after regenerating a table: `.venv/bin/python tests/test_docs.py`)."""
    stale = []
    for doc in DOCS:
        text = doc.read_text()
        found = includes(doc)
        markers = re.findall(r"^<!-- include:", text, re.M)
        assert len(markers) == len(found), f"{doc.name}: an include marker without its end marker"
        for match in found:
            source = ROOT / match["path"]
            assert source.is_file(), f"{doc.relative_to(ROOT)} includes {match['path']}, which does not exist"
            if match["body"] != source.read_text():
                stale.append(f"{doc.relative_to(ROOT)}: {match['path']}")
    assert not stale, f"included blocks differ from their files (run .venv/bin/python tests/test_docs.py): {stale}"


def test_the_readme_includes_one_generated_table():
    assert len(includes(ROOT / "README.md")) == 1


def test_the_readme_holds_no_dates_commit_hashes_or_issue_numbers():
    text = (ROOT / "README.md").read_text()
    assert not DATE.findall(text), DATE.findall(text)
    assert not commit_hashes(text), commit_hashes(text)
    assert not ISSUE.findall(without_code(text)), ISSUE.findall(without_code(text))


def test_every_relative_link_resolves():
    broken = []
    for doc in LINKED:
        for target in LINK.findall(without_code(doc.read_text())):
            if target.startswith(("http://", "https://", "mailto:", "#")):
                continue
            path = target.split("#", 1)[0]
            if not (doc.parent / path).exists():
                broken.append(f"{doc.relative_to(ROOT)}: {target}")
    assert not broken, broken


def test_every_command_and_make_target_the_readme_names_exists():
    from conftest import oprl

    code = re.sub(r"(^|\s)#.*$", "", "\n".join(code_of((ROOT / "README.md").read_text())), flags=re.M)  # comments
    commands = set(re.findall(r"(?<![\w/.-])oprl ([a-z][a-z-]*)", code))
    targets = set(re.findall(r"(?<![\w/.-])make ([a-z][\w-]*)", code))
    assert {"train", "compare", "table"} <= commands and {"run", "test"} <= targets, (commands, targets)
    missing = sorted(c for c in commands if oprl(c, "--help").returncode != 0)
    assert not missing, f"README.md names commands oprl does not have: {missing}"
    makefile = set(re.findall(r"^([A-Za-z][\w-]*)\s*:(?!=)", (ROOT / "Makefile").read_text(), re.M))
    assert not targets - makefile, f"README.md names targets the Makefile does not have: {sorted(targets - makefile)}"


def committed_results():
    names = subprocess.run(["git", "ls-files", "results"], cwd=ROOT, capture_output=True, text=True, check=True)
    return names.stdout.splitlines()


def committed_result_sets():
    return {name.split("/")[1] for name in committed_results() if name.count("/") >= 2}


def committed_readmes():
    return [ROOT / name for name in sorted(committed_results()) if name.endswith("/README.md")]


def test_the_results_index_names_every_result_set_and_quotes_its_command():
    """results/README.md links every committed result set and quotes each set's one-line `Regenerate:`
    command; it is no table set itself (tests/slow/test_committed_archives.py reads lines that begin so)."""
    index = (ROOT / "results" / "README.md").read_text()
    assert not re.search(r"^Regenerate:", index, re.M)
    linked = {target.split("/")[0] for target in LINK.findall(index)}
    assert committed_result_sets() <= linked, sorted(committed_result_sets() - linked)
    regenerate = re.compile(r"^Regenerate: `([^`]+)`", re.M)
    unquoted = [
        f"{readme.relative_to(ROOT)}: {command}"
        for readme in committed_readmes()  # not results/first-look/, which `make run` writes and git ignores
        for command in regenerate.findall(readme.read_text())
        if f"`{command}`" not in index
    ]
    assert not unquoted, unquoted


def sync_includes():
    """Rewrite every included block of README.md and docs/*.md from its file."""
    for doc in DOCS:
        text = doc.read_text()
        new = INCLUDE.sub(
            lambda m: f"<!-- include: {m['path']} -->\n{(ROOT / m['path']).read_text()}<!-- end include -->", text
        )
        if new != text:
            doc.write_text(new)
            print(f"updated {doc.relative_to(ROOT)}")


if __name__ == "__main__":
    sync_includes()
