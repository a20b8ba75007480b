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
