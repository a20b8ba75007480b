"""Every committed archive rebuilds its committed tables byte for byte (the slow tier): each committed table
set's README names the command that made it (`Regenerate: oprl table ... --archive A [--archive B]`); it is
run again and what it writes is compared with the files committed beside the README."""

import re
import shlex

import pytest
from conftest import ROOT, oprl

from oprl_cli.archive import archive_files

COMMITTED = sorted(ROOT.glob("results/**/runs*.json.gz"))
REGENERATE = re.compile(r"^Regenerate: `oprl table ([^`]*--archive [^`]*)`", re.M)
TABLE_SETS = sorted(p for p in ROOT.glob("results/**/README.md") if REGENERATE.search(p.read_text()))


def _args(readme):
    return shlex.split(REGENERATE.search(readme.read_text()).group(1))


def _archives(args):
    """The archive files a Regenerate command reads (`--archive FOLDER`: the *.json.gz archives in it)."""
    given = [ROOT / a for flag, a in zip(args, args[1:], strict=False) if flag == "--archive"]
    return {file for path in given for file in archive_files(path)}


def test_every_committed_archive_is_read_by_a_committed_table_set():
    assert COMMITTED, "no committed archive under results/: `oprl export` the store behind a committed table"
    read = set().union(*(_archives(_args(readme)) for readme in TABLE_SETS))
    assert set(COMMITTED) <= read, f"archives no committed table set reads: {sorted(set(COMMITTED) - read)}"


@pytest.mark.parametrize("readme", TABLE_SETS, ids=lambda p: str(p.parent.relative_to(ROOT)))
def test_every_committed_table_set_rebuilds_from_its_archives_byte_for_byte(readme, tmp_path):
    args = _args(readme)
    out = args.index("--out")
    committed_out = args[out + 1]
    args[out + 1] = str(tmp_path)
    result = oprl("table", *args)
    assert result.returncode == 0, result.output
    written = sorted((tmp_path / readme.parent.name).glob("*.md"))
    assert {p.name for p in written} >= {"README.md"} and len(written) >= 2
    for path in written:
        committed = readme.parent / path.name
        assert committed.exists(), f"{committed} is not committed"
        text = path.read_text().replace(f"--out {tmp_path} ", f"--out {committed_out} ")
        assert text == committed.read_text(), (
            f"{committed} differs from what its archives rebuild; regenerate it: oprl table {shlex.join(_args(readme))}"
        )
