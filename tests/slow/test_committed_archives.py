"""Every committed archive rebuilds its committed tables byte for byte (the slow tier): `oprl table
--archive` on each results/**/runs*.json.gz, compared with the tables committed beside it."""

import re

import pytest
from conftest import ROOT, oprl

COMMITTED = sorted(ROOT.glob("results/**/runs*.json.gz"))


def test_a_committed_archive_exists():
    assert COMMITTED, "no committed archive under results/: `oprl export` the store behind a committed table"


@pytest.mark.parametrize("archive", COMMITTED, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_committed_archive_rebuilds_its_committed_tables_byte_for_byte(archive, tmp_path):
    rel = archive.relative_to(ROOT)
    committed_out = rel.parent.parent  # tables sit beside their archive: <out>/<env folder>/
    # the seeds a `--seeds N` sweep ran, as the committed README's Regenerate line names them
    seeds = re.search(
        r"^Regenerate: `oprl table [^`]*?--seeds (\d+)", (ROOT / rel.parent / "README.md").read_text(), re.M
    )
    flags = ["--seeds", seeds.group(1)] if seeds else []
    result = oprl("table", "--archive", str(rel), *flags, "--out", str(tmp_path))
    assert result.returncode == 0, result.output
    written = sorted((tmp_path / rel.parent.name).glob("*.md"))
    assert {p.name for p in written} >= {"README.md"} and len(written) >= 2
    for path in written:
        committed = ROOT / rel.parent / path.name
        assert committed.exists(), f"{committed} is not committed"
        text = path.read_text().replace(f"--out {tmp_path} ", f"--out {committed_out} ")
        assert text == committed.read_text(), (
            f"{committed} differs from what its archive rebuilds; regenerate it: "
            f"oprl table --archive {rel} {' '.join(flags)} --out {committed_out}"
        )
