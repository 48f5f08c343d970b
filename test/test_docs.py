"""The repository stands on its own: every document it cites is in it, and the README's
tables can be regenerated from the benchmarks' JSON (bench/report.py)."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TEXT = {".py", ".md", ".yaml", ".yml", ".txt", ".cfg", ".toml", ".sh", ".xml", ".cmake", ""}


def _repo_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout.split()
        files = [ROOT / f for f in out]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: walk the tree
        skip = {".git", ".venv", "build", "out", "__pycache__"}
        files = [p for p in ROOT.rglob("*") if not skip & set(p.relative_to(ROOT).parts)]
    return [f for f in files if f.is_file() and f.suffix in TEXT]


def test_no_file_cites_a_document_that_is_not_in_the_repository():
    design = ROOT / "docs" / "design.md"
    sections = {int(m) for m in re.findall(r"^## (\d+)\. ", design.read_text(), flags=re.M)}
    assert sections, "docs/design.md has numbered sections"
    outside = "DESIGN" + ".md"  # the team's brief is not part of the project (nor its folder)
    shared = "/" + "shared/"
    bad = []
    for f in _repo_files():
        text = f.read_text(errors="replace")
        rel = f.relative_to(ROOT)
        if outside in text or shared in text:
            bad.append(f"{rel}: cites {outside} or a shared folder")
        for m in re.finditer(r"docs/design\.md,? (?:section|sec\.) (\d+)", text):
            if int(m.group(1)) not in sections:
                bad.append(f"{rel}: cites docs/design.md section {m.group(1)}, which does not exist")
        for m in re.finditer(r"\b(docs/[\w.-]+\.(?:md|png))", text):
            if not (ROOT / m.group(1)).is_file():
                bad.append(f"{rel}: cites {m.group(1)}, not in the repository")
        if f.suffix == ".md":  # relative Markdown links and images
            for m in re.finditer(r"\]\(([^)#\s]+)\)", text):
                target = m.group(1)
                if "://" not in target and not (f.parent / target).exists():
                    bad.append(f"{rel}: links to {target}, not in the repository")
    assert not bad, "\n".join(bad)


@pytest.fixture(scope="module")
def report():
    spec = importlib.util.spec_from_file_location("bench_report", ROOT / "bench" / "report.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bench_report_regenerates_tables_and_shows_missing_figures(report, tmp_path):
    ef = [{"ef_eval_median_ms": 0.714, "static_median_ms": 8.84, "peak_load_pose": {"elements_in_contact": 952}},
          {"ef_eval_median_ms": 0.75}]  # the second run lacks static_median_ms
    sim = [{"ef_cpu_s": 2.28, "kriging_cpu_s": 0.017, "polyfourier_cpu_s": 0.013, "kriging_speedup": 134.2}]
    text = report.benchmarks_table(ef, [], sim, [])
    row = next(r for r in text.splitlines() if "ef_eval_median_ms" in r)
    assert "~952 elements" in row and "| 0.71 ms, 0.75 ms |" in row
    assert "| 8.8 ms, - |" in next(r for r in text.splitlines() if "static_median_ms" in r)
    speed = next(r for r in text.splitlines() if "kriging_speedup" in r)
    assert "| 134x / - |" in speed  # polyfourier_speedup missing: shown as '-', not invented
    assert "bench/ros.py" not in text and "bench/surrogate.py" not in text
    demo = {"runs": {"ef": {"vs_in_process": {"in_process_cpu_s": 2.26}},
                     "kriging": {"bag": "b/kriging", "vs_in_process": {"in_process_cpu_s": 0.016}}},
            "comparison": {"runs": [{"bag": "b/kriging", "rms": {"x_t": 6.85e-6, "y_t": 4.15e-7, "fx": 0.346,
                                                                  "fy": 0.219}, "max": {"fy": 0.98}}]}}
    rows = report.demo_table(demo).splitlines()
    assert rows[2].startswith("| EF (reference) | - | - |") and "| 2.26 | - |" in rows[2]
    assert rows[3] == "| Kriging | 6.85 | 0.415 | 0.346 | 0.219 | 0.980 | 0.016 | 141x |"
    # From files, as the README's commands run it; stdout with a log line before the JSON is read too.
    (tmp_path / "ef.json").write_text("[INFO] started\n" + __import__("json").dumps(ef[0]))
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "report.py"), "--ef", str(tmp_path / "ef.json")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "| 0.71 ms |" in out.stdout, out.stderr
    none = subprocess.run([sys.executable, str(ROOT / "bench" / "report.py")], capture_output=True, text=True,
                          timeout=60)
    assert none.returncode == 2 and "no JSON given" in none.stderr
