"""bench/report.py: the commands it prints, the page it assembles, and docs/benchmarks.md as its output."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench import report

ROOT = Path(__file__).resolve().parents[1]


def test_the_command_is_the_script_and_its_arguments_without_markdown():
    argv = ["--configs", "cpf-rgr, 2 workers", "mlp", "--markdown", "/tmp/x.md", "--updates", "4"]
    assert report.command("/any/where/bench/loop_speed.py", argv) == (
        "python bench/loop_speed.py --configs 'cpf-rgr, 2 workers' mlp --updates 4")
    assert report.command("bench/env_throughput.py", ["--markdown=/tmp/x.md"]) == "python bench/env_throughput.py"


def test_the_page_names_the_machine_once_then_every_section_in_order():
    sections = [report.section(f"Bench {i}", f"bench/b{i}.py", ["--quick"], f"What {i} measures.", "| a |\n|---|")
                for i in range(2)]
    text = report.page("Some CPU, 2 logical cores", sections, 12.0)
    assert text.startswith("# Benchmarks\n")
    assert text.count("Some CPU, 2 logical cores") == 1
    assert text.index("**Machine:**") < text.index("## Bench 0") < text.index("## Bench 1")
    assert "`python bench/b1.py --quick`\n\nWhat 1 measures.\n\n| a |" in text


def test_a_partial_run_replaces_its_sections_and_keeps_the_others():
    sections = [report.section(f"Bench {i}", f"bench/b{i}.py", [], f"What {i} measures.", f"| old {i} |")
                for i in range(3)]
    page = report.page("Some CPU", sections, 12.0)
    rerun = report.section("Bench 1", "bench/b1.py", ["--fast"], "What 1 measures.", "| new 1 |")
    text = report.merged(page, [rerun], "Some CPU")
    assert "| old 0 |" in text and "| new 1 |" in text and "| old 1 |" not in text and "| old 2 |" in text
    assert text.index("## Bench 0") < text.index("## Bench 1") < text.index("## Bench 2")
    assert text.count("## Bench 1") == 1 and text.startswith(page[: page.index("## Bench 0")])
    with pytest.raises(ValueError, match="another machine"):
        report.merged(page, [rerun], "Another CPU")


def test_every_benchmark_has_a_script_and_a_smoke_run():
    assert set(report.QUICK) == set(report.BENCHMARKS)
    for name in report.BENCHMARKS:
        assert (ROOT / "bench" / f"{name}.py").is_file()


def test_docs_benchmarks_is_the_output_of_make_bench():
    """The committed page holds one section per benchmark, under the command that make bench runs."""
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    assert text.startswith("# Benchmarks\n") and text.count("**Machine:**") == 1
    for name, options in report.BENCHMARKS.items():
        assert f"`{report.command(f'{name}.py', options)}`" in text, name
    assert text.count("\n## ") == len(report.BENCHMARKS)


@pytest.mark.slow
def test_a_quick_report_writes_the_page(tmp_path):
    out = tmp_path / "benchmarks.md"
    assert report.main(["--quick", "--only", "env_throughput", "--out", str(out)]) == 0
    text = out.read_text()
    assert "## Environment throughput" in text and "`python bench/env_throughput.py --quick`" in text
    assert "| native | predator-prey 5v2 | 128 |" in text and "vs mpe2" in text
