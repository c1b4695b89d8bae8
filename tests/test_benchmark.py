"""The benchmark machinery on the CPU: the runner's rows (errors, speed-ups, rates), the results
store, the renderer, the provenance record and ``polarbev bench`` on a stand-in suite."""

from __future__ import annotations

import json
import subprocess
import time

import pytest
import torch

from polarbev import cli, sources
from polarbev.benchmark import provenance, registry, render, store
from polarbev.benchmark.registry import BenchCase, Context, Measured, Variant, latency_variant
from polarbev.benchmark.runner import run_case, run_suites
from polarbev.benchmark.timing import Timing
from polarbev.data import synthetic
from polarbev.model import PolarBEV

CPU = torch.device("cpu")


def sleeper(seconds: float):
    def make_call(context, shared):
        return lambda index: time.sleep(seconds)

    return make_call


def fixed(median_ms: float, **facts) -> Variant:
    return Variant(f"fixed {median_ms}", lambda context, shared: Measured(Timing(median_ms, median_ms, 1, "t"), facts))


def failing(context, shared=None):
    raise RuntimeError("out of memory\nsecond line")


def test_an_error_row_names_the_cause_a_first_line_introduces(context, run):
    def compiler_failure(context, shared):
        raise RuntimeError("backend='inductor' raised:\n\nRuntimeError: offset increment outside capture\nmore")

    case = BenchCase("fake", "compile", (Variant("compiled", compiler_failure),), "FPS", needs_cuda=False)
    (row,) = run_case(case, context, run)
    assert row["error"] == "RuntimeError: backend='inductor' raised: RuntimeError: offset increment outside capture"


def cases(quick: bool) -> list[BenchCase]:
    """A stand-in suite for ``polarbev bench`` (registered under the name "fake" by the tests)."""
    return [
        BenchCase(
            "fake",
            "sleep",
            (latency_variant("slow", sleeper(0.004)), latency_variant("fast", sleeper(0.001))),
            "calls/s",
            baselines=("slow",),
            headline="fast",
            needs_cuda=False,
        ),
        BenchCase("fake", "gpu only", (fixed(1.0),), "calls/s", quick=False),
    ]


@pytest.fixture
def context(tmp_path):
    return Context(CPU, True, tmp_path / "cache", 1)


@pytest.fixture
def run():
    return provenance.provenance(CPU, commit="abc123")


@pytest.mark.parametrize("suite", list(registry.SUITES))
def test_every_suite_builds_its_cases_without_a_model_a_dataset_or_cuda(suite, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("building the cases must not build a model, write a dataset or touch CUDA")

    monkeypatch.setattr(PolarBEV, "__init__", refuse)
    monkeypatch.setattr(torch.cuda, "_lazy_init", refuse)
    monkeypatch.setattr(torch.cuda, "is_available", refuse)
    monkeypatch.setattr(synthetic, "write_synthetic_dataset", refuse)
    full, quick = registry.suite_cases(suite, quick=False), registry.suite_cases(suite, quick=True)
    names = [case.name for case in full]
    assert quick and len(set(names)) == len(names), names
    assert len(quick) <= len(full)  # the quick cases, or the suite's smaller choice of them
    assert all(case.suite == suite and case.items >= 1 for case in quick)
    assert all(case.suite == suite and case.items >= 1 for case in full)


def test_the_runner_gives_rates_speedups_and_error_rows(context, run):
    case = BenchCase(
        "fake",
        "mixed",
        (fixed(8.0), fixed(2.0, iou=0.5), Variant("broken", failing)),
        "FPS",
        items=4,
        baselines=("fixed 8.0",),
        headline="fixed 2.0",
        needs_cuda=False,
    )
    rows = run_case(case, context, run)
    assert [row["variant"] for row in rows] == ["fixed 8.0", "fixed 2.0", "broken"]
    baseline, headline, broken = rows
    assert baseline["baseline"] and not baseline["headline"] and baseline["speedups"] == {"fixed 8.0": 1.0}
    assert headline["headline"] and headline["rate"] == pytest.approx(4 / 2e-3)
    assert headline["speedups"] == {"fixed 8.0": pytest.approx(4.0)} and headline["facts"] == {"iou": 0.5}
    assert broken["error"] == "RuntimeError: out of memory" and broken["rate"] is None and broken["speedups"] == {}
    assert all(row["run"] is run for row in rows)


def test_a_failing_setup_gives_every_variant_an_error_row(context, run):
    case = BenchCase("fake", "setup", (fixed(1.0), fixed(2.0)), "FPS", needs_cuda=False, setup=failing)
    rows = run_case(case, context, run)
    assert [row["error"] for row in rows] == ["RuntimeError: out of memory"] * 2


def test_measured_latency_orders_the_variants(context, run, monkeypatch):
    monkeypatch.setitem(registry.SUITES, "fake", __name__)
    recorded: list[list[dict]] = []
    lines: list[str] = []
    rows = run_suites(["fake"], context, run, recorded.append, lines.append)
    assert [row["variant"] for row in rows] == ["slow", "fast"]  # the CUDA-only case is quick=False
    assert recorded == [rows]
    slow, fast = rows
    assert slow["median_ms"] >= 4.0 and fast["median_ms"] >= 1.0 and slow["median_ms"] > fast["median_ms"]
    assert fast["speedups"]["slow"] > 1 and fast["calls"] >= 10 and fast["method"] == "latency"
    assert len(lines) == 2 and "fast" in lines[1]


def test_cuda_cases_are_skipped_on_the_cpu(context, run, monkeypatch):
    monkeypatch.setitem(registry.SUITES, "fake", __name__)
    lines: list[str] = []
    rows = run_suites(["fake"], Context(CPU, False, context.cache_root, 1), run, lambda rows: None, lines.append)
    assert [row["case"] for row in rows] == ["sleep", "sleep"]
    assert any("gpu only" in line and "skipped" in line for line in lines)


def stored_row(run_id: str, gpu: str | None, suite: str, variant: str, rate: float, headline: bool = True) -> dict:
    return {
        "suite": suite,
        "case": "224x480",
        "variant": variant,
        "unit": "FPS",
        "items": 1,
        "headline": headline,
        "baseline": not headline,
        "median_ms": 1e3 / rate,
        "mean_ms": 1e3 / rate,
        "calls": 10,
        "method": "latency",
        "rate": rate,
        "speedups": {"eager reference": 2.5},
        "facts": {"agreement": {"vehicle_iou": 0.995}, "peak_memory_mib": 12.0},
        "error": None,
        "run": {"run_id": run_id, "gpu": gpu, "commit": f"c{run_id}", "torch": "2.x", "date_utc": "2026-12-24 20:00"},
    }


def test_the_store_appends_and_refuses_a_corrupt_line(tmp_path):
    path = tmp_path / "results" / "store.jsonl"
    first, second = stored_row("1", "H100", "ops", "kernel", 10.0), stored_row("2", None, "ops", "kernel", 5.0)
    store.append_rows(path, [first])
    store.append_rows(path, [second])
    assert store.read_rows(path) == [first, second]
    path.write_text(path.read_text() + '{"suite": "ops"}\n')
    with pytest.raises(store.StoreError, match=r"store.jsonl:3: a results row needs the keys case"):
        store.read_rows(path)
    before = path.read_text()
    with pytest.raises(store.StoreError):
        store.append_rows(path, [first])
    assert path.read_text() == before


def test_the_newest_run_per_hardware_and_suite_is_shown():
    rows = [
        stored_row("1", "H100", "ops", "kernel", 10.0),
        stored_row("2", "H100", "ops", "kernel", 20.0),
        stored_row("2", "H100", "ops", "eager reference", 8.0, headline=False),
        stored_row("3", None, "ops", "kernel", 1.0),
        stored_row("4", "H200", "ops", "kernel", 30.0),
    ]
    runs = store.newest_runs(rows)
    assert list(runs) == [("H100", "ops"), ("CPU", "ops"), ("H200", "ops")]
    assert [row["rate"] for row in runs[("H100", "ops")]] == [20.0, 8.0]
    markdown = render.results_markdown(rows)
    assert "## H200" in markdown and "## H100" in markdown and "## CPU" in markdown
    assert "10.0 FPS" not in markdown and "20.0 FPS" in markdown and "commit c2" in markdown
    assert "agreement.vehicle_iou 0.995" in markdown and "x2.50 vs eager reference" in markdown
    # the README shows the headline rows of the GPU stored last
    assert [row["rate"] for row in render.readme_rows(rows)] == [30.0]


def test_the_readme_block_is_replaced_between_its_markers():
    readme = f"# title\n\n{render.README_BEGIN}\nold table\n{render.README_END}\n\nafter\n"
    rows = [stored_row("1", "H100", "end-to-end", "engine fp16, uint8 host frames", 512.0)]
    updated = render.with_readme_block(readme, render.readme_block(rows))
    assert updated.startswith("# title\n\n") and updated.endswith("\n\nafter\n") and "old table" not in updated
    assert "| end-to-end | 224x480 | engine fp16, uint8 host frames | 512.0 FPS | x2.50 vs eager reference |" in updated
    assert render.with_readme_block(updated, render.readme_block(rows)) == updated
    with pytest.raises(render.RenderError, match="the README needs the line"):
        render.with_readme_block("# no markers\n", render.readme_block(rows))


def test_the_provenance_names_the_commit_and_the_code(monkeypatch, tmp_path):
    monkeypatch.setenv("POLARBEV_COMMIT", "fromenv")
    assert provenance.code_commit("given") == "given"
    assert provenance.code_commit() == "fromenv"
    monkeypatch.delenv("POLARBEV_COMMIT")
    monkeypatch.setattr(provenance, "git_commit", lambda directory, sources: None)
    record = provenance.provenance(CPU)
    assert record["commit"] is None and record["gpu"] is None and record["torch"] == torch.__version__
    assert len(record["source_hash"]) == 12 and record["run_id"] != provenance.provenance(CPU)["run_id"]
    source = tmp_path / "pkg" / "module.py"
    source.parent.mkdir()
    source.write_text("x = 1\n")
    monkeypatch.setattr(sources, "package_sources", lambda: [source])
    before = sources.source_hash()
    source.write_text("x = 2\n")
    assert sources.source_hash() != before


def test_the_package_sources_include_the_kernels():
    names = {f"{path.parent.name}/{path.name}" for path in sources.package_sources()}
    assert "polarbev/__init__.py" in names and "kernels/__init__.py" in names


def test_bench_runs_stores_and_renders(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(registry.SUITES, "fake", __name__)
    store_path, results, readme = tmp_path / "store.jsonl", tmp_path / "RESULTS.md", tmp_path / "README.md"
    readme.write_text(f"intro\n{render.README_BEGIN}\n{render.README_END}\n")
    common = ["--store", str(store_path), "--results", str(results), "--readme", str(readme)]
    status = cli.main(["bench", "fake", "--device", "cpu", "--quick", "--commit", "feed", "--render", *common])
    assert status == 0
    rows = store.read_rows(store_path)
    assert [row["variant"] for row in rows] == ["slow", "fast"] and rows[0]["run"]["commit"] == "feed"
    assert "★ fast" in results.read_text() and "| fake | sleep | fast |" in readme.read_text()
    json.dumps(rows)  # JSON-ready
    assert cli.main(["bench", "fake", "--list"]) == 0
    assert "fake / sleep: slow, *fast" in capsys.readouterr().out
    assert cli.main(["bench", "--render", *common]) == 0  # rendering alone runs nothing
    assert len(store.read_rows(store_path)) == 2
    other = tmp_path / "gpu_store.jsonl"
    store.append_rows(other, [stored_row("9", "H100", "fake", "fast", 99.0)])
    assert cli.main(["bench", "--merge", str(other), "--render", *common]) == 0
    assert [row["rate"] for row in store.read_rows(store_path)][2:] == [99.0]
    assert "99.0 FPS" in readme.read_text()  # the GPU rows are the README's now
    other.write_text("not json\n")
    assert cli.main(["bench", "--merge", str(other), *common]) == cli.ERROR_STATUS
    assert "gpu_store.jsonl:1: not a JSON object" in capsys.readouterr().err
    assert len(store.read_rows(store_path)) == 3


def test_bench_refuses_an_unknown_suite(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["bench", "no-such-suite"])
    assert exit_info.value.code == 2
    assert "unknown suite 'no-such-suite'" in capsys.readouterr().err


def test_the_commit_is_dirty_only_when_the_package_sources_differ(tmp_path):
    def git(*args: str) -> None:
        subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=tmp_path, check=True)

    package, docs = tmp_path / "pkg", tmp_path / "README.md"
    package.mkdir()
    (package / "module.py").write_text("x = 1\n")
    docs.write_text("text\n")
    git("init", "-q")
    git("add", ".")
    git("commit", "-q", "-m", "first")
    clean = provenance.git_commit(package, [package])
    assert clean is not None and not clean.endswith("-dirty")
    docs.write_text("edited\n")
    assert provenance.git_commit(package, [package]) == clean
    (package / "module.py").write_text("x = 2\n")
    assert provenance.git_commit(package, [package]) == f"{clean}-dirty"
