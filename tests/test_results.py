"""docs/results.md sections: a script rewrites its own section and nothing else."""

import datetime
import re

import pytest

from worldmodel import results


def test_rewriting_one_section_leaves_the_other_and_the_text_around_them_untouched(tmp_path):
    path = tmp_path / "docs" / "results.md"
    results.write_section("speed", results.table(["what", "figure"], [["step", "80 ms"]]), path, command="bench a")
    results.write_section("floor", "nmse 0.045 at horizon 20", path, command="python floor.py R", cpu="CPU X",
                          date="2026-01-02")
    path.write_text(path.read_text() + "\nA note a person wrote by hand.\n")
    before = path.read_text()
    floor = before[before.index("<!-- results:floor -->"):before.index("<!-- /results:floor -->")]

    results.write_section("speed", results.table(["what", "figure"], [["step", "70 ms"]]), path, command="bench b")
    after = path.read_text()

    assert "70 ms" in after and "80 ms" not in after and "bench b" in after and "bench a" not in after
    assert after[after.index("<!-- results:floor -->"):after.index("<!-- /results:floor -->")] == floor
    assert after.startswith(results.HEADER) and after.endswith("\nA note a person wrote by hand.\n")
    assert after.index("<!-- results:speed -->") < after.index("<!-- results:floor -->")  # stays where it was
    assert after.count("<!-- results:speed -->") == after.count("<!-- /results:speed -->") == 1
    # every section opens with its CPU / date / command line
    today = datetime.date.today().isoformat()
    speed = after[after.index("<!-- results:speed -->"):after.index("<!-- /results:speed -->")].splitlines()
    assert re.fullmatch(rf"_Measured on .+ \(\d+ CPUs\), {today}, by `bench b`\._", speed[1]), speed[1]
    assert results.cpu_model() in speed[1] and results.cpu_model().strip()
    assert "_Measured on CPU X (" in floor and ", 2026-01-02, by `python floor.py R`._" in floor
    assert not list(path.parent.glob("*.tmp-*"))  # the temporary file of the atomic write is gone


def test_a_section_whose_markers_are_damaged_is_refused_and_the_file_kept(tmp_path):
    path = tmp_path / "results.md"
    path.write_text("<!-- /results:speed -->\n<!-- results:speed -->\n")
    with pytest.raises(ValueError, match="speed"):
        results.write_section("speed", "x", path, command="c")
    assert path.read_text() == "<!-- /results:speed -->\n<!-- results:speed -->\n"
    with pytest.raises(ValueError, match="section names"):
        results.write_section("Speed figures", "x", path, command="c")


def test_the_results_flag_is_off_unless_given(tmp_path):
    import argparse

    ap = argparse.ArgumentParser()
    results.add_flag(ap)
    assert ap.parse_args([]).results is None
    assert ap.parse_args(["--results"]).results == results.RESULTS
    assert ap.parse_args(["--results", str(tmp_path / "r.md")]).results == tmp_path / "r.md"


def test_the_command_line_names_the_script_as_typed(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "benchmarks").mkdir()
    assert results.command_line([str(tmp_path / "benchmarks" / "b.py"), "--runs", "2 3"]) == \
        "python benchmarks/b.py --runs '2 3'"
    assert results.command_line(["worldmodel", "bench"]) == "worldmodel bench"


def test_an_example_writes_its_section_only_when_asked(tmp_path):
    """examples/parameter_reference.py on a tiny campaign: without --results the results file is not touched;
    with it, the printed table lands in its section."""
    import subprocess
    import sys
    from pathlib import Path

    from worldmodel.cli import main

    out = tmp_path / "fd"
    common = ["--steps", "100", "--policy", "pi", "--quiet"]
    assert main(["simulate", "cstr", "--runs", "2", "--seed", "0", "--out", str(out / "normal"), *common]) == 0
    assert main(["simulate", "cstr", "--runs", "1", "--seed", "1", "--fault", "fouling:0.05@2", "--out",
                 str(out / "faults"), *common]) == 0
    script = [sys.executable, str(Path(__file__).resolve().parents[1] / "examples" / "parameter_reference.py"),
              str(out), "--persist", "1"]
    file = tmp_path / "results.md"
    res = subprocess.run(script, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and not file.exists(), res.stderr[-2000:]
    res = subprocess.run(script + ["--results", str(file)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    text = file.read_text()
    section = text[text.index("<!-- results:parameter-reference -->"):]
    assert "parameter_reference.py" in section.splitlines()[1] and "fouling" in section
    assert "<!-- /results:parameter-reference -->" in section
