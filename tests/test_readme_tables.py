"""The README's generated blocks agree with the committed results in experiments/results/
(experiments/readme_tables.py), and follow them when they change."""

from __future__ import annotations

import json
import shutil

import pytest

from experiments import readme_tables as tables


def test_readme_agrees_with_the_committed_results():
    assert tables.diff() == "", "run `python experiments/readme_tables.py` to rewrite README.md"


def test_every_block_states_its_machine():
    text = tables.README.read_text()
    for m in tables.MARKERS.finditer(text):
        source = tables.BLOCKS[m["name"]][0]
        last = m["body"].strip().split("\n\n")[-1]
        assert last.startswith("Measured on: "), m["name"]
        assert f"experiments/results/{source}.json" in last, m["name"]
        hardware = json.loads((tables.RESULTS / f"{source}.json").read_text()).get("hardware")
        if hardware:
            assert hardware["cpu_model"] in last and f"{hardware['cpu_count']} cores" in last
            assert all(flag in last for flag in hardware["simd"]), m["name"]


@pytest.fixture
def results(tmp_path):
    """A copy of the committed results and README, to change."""
    (tmp_path / "results").mkdir()
    for path in tables.RESULTS.glob("*.json"):
        shutil.copy(path, tmp_path / "results")
    shutil.copy(tables.README, tmp_path / "README.md")
    return tmp_path


def _edit(path, change):
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def test_a_changed_figure_changes_the_readme(results, capsys):
    readme, out = results / "README.md", results / "results"
    assert tables.main(["--check", "--readme", str(readme), "--results", str(out)]) == 0

    def slower(d):
        d["results"]["diffshade default fit"]["seconds"] = 0.0123

    committed = json.loads((out / "bench_fit.json").read_text())["results"]
    default, plain = committed["diffshade default fit"], committed["diffshade plain solve"]
    _edit(out / "bench_fit.json", slower)
    capsys.readouterr()
    assert tables.main(["--check", "--readme", str(readme), "--results", str(out)]) == 1
    shown = capsys.readouterr().out
    row = "| `ds.fit` default (separable, lean Gauss-Newton) | {} ms, {} steps | 1.0x |"
    was = f"{default['seconds'] * 1e3:.1f}"
    assert "\n+" + row.format("12.3", default["steps"]) in shown
    assert "\n-" + row.format(was, default["steps"]) in shown
    # The other rows' ratios are to the default fit: they follow it.
    ratio = f"{plain['seconds'] / 0.0123:.1f}x"
    new_plain = f"+| plain bounded LM over all 7 | {plain['seconds'] * 1e3:.1f} ms, "
    assert new_plain + f"{plain['steps']} steps | {ratio} |" in shown
    assert readme.read_text() == tables.README.read_text(), "--check writes nothing"

    assert tables.main(["--readme", str(readme), "--results", str(out)]) == 0
    assert "| 12.3 ms, 5 steps |" in readme.read_text()
    assert tables.diff(readme, out) == ""


def test_the_aims_verdict_reads_the_first_fit_against_the_minimal_lm(results):
    """The README's verdict on the issue's aims: the first fit in a fresh process counts
    as met only within 2x the minimal LM's trace and compile, from the same file."""
    readme, out = results / "README.md", results / "results"
    fresh = json.loads((out / "bench_fit.json").read_text())["first"]
    lm = fresh["minimal LM"]["compile_seconds"]
    assert fresh["first ds.fit"]["wall_seconds"] > 2 * lm  # as committed: not met

    def within(factor):
        def edit(d):
            d["first"]["first ds.fit"]["wall_seconds"] = factor * lm

        return edit

    for factor, met in ((1.9, True), (2.1, False)):
        _edit(out / "bench_fit.json", within(factor))
        assert tables.main(["--readme", str(readme), "--results", str(out)]) == 0
        text = " ".join(readme.read_text().split())
        only = "are met for a first fit within 2x the minimal LM only."
        assert (only in text) is met
        assert ("minimal LM's trace and compile) are not met." in text) is not met


def test_a_file_without_its_machine_says_so(results):
    out = results / "results"
    _edit(out / "bench_fit.json", lambda d: d.pop("hardware"))
    text = tables.generate(tables.README.read_text(), out)
    block = next(m["body"] for m in tables.MARKERS.finditer(text) if m["name"] == "bench_fit")
    commit = json.loads((out / "bench_fit.json").read_text())["versions"]["git"]
    assert f"Measured on: machine not recorded; JAX 0.10.2; commit {commit}" in block


def test_markers_are_checked(results):
    text, out = tables.README.read_text(), results / "results"
    with pytest.raises(ValueError, match="lacks the generated blocks bench_memory"):
        tables.generate(text.replace("generated: bench_memory", "generated: x"), out)
    with pytest.raises(ValueError, match="block 'x': not one of"):
        tables.generate(text + "<!-- begin generated: x -->\n<!-- end generated: x -->\n", out)
    with pytest.raises(ValueError, match="'bench_fit' has no end marker"):
        tables.generate(text.replace("<!-- end generated: bench_fit -->", ""), out)
