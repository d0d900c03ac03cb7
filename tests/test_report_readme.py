"""``copilot experiment report --readme``: the README's experiment section generated from the results,
on hand-made results files with known answers."""

from __future__ import annotations

from pathlib import Path

import pytest

from copilot.cli import main
from copilot.errors import ConfigError
from sim.report import build_report, load_results
from sim.report_readme import BEGIN, END, format_markdown, update_readme, verdict
from tests.test_report import write_run

README = f"# Project\n\nIntro.\n\n## Results\n\n{BEGIN}\nold text\n{END}\n\n## Next\n\nKept.\n"


def _report(tmp_path: Path) -> dict:
    # can: copilot ahead on every seed by 20 points (a clear win); square: one seed each way.
    write_run(tmp_path, "can", 0, {"base_warmup": 40.0, "base_full": 50.0, "copilot": 70.0}, collection=(500.0, 200.0))
    write_run(tmp_path, "can", 1, {"base_warmup": 60.0, "base_full": 60.0, "copilot": 80.0}, collection=(520.0, 180.0))
    write_run(tmp_path, "square", 0, {"base_warmup": 40.0, "base_full": 60.0, "copilot": 80.0}, collection=(700.0, 350.0))
    write_run(tmp_path, "square", 1, {"base_warmup": 40.0, "base_full": 80.0, "copilot": 60.0}, collection=(700.0, 350.0))
    return build_report(load_results(tmp_path))


def test_the_markdown_carries_the_reports_figures(tmp_path: Path) -> None:
    rep = _report(tmp_path / "r")
    md = format_markdown(rep, "docs/report.png")
    rows = {
        line.split(" | ")[0].lstrip("| "): line
        for line in md.splitlines()
        if line.startswith("| can") or line.startswith("| square")
    }
    can = rep["tasks"]["can"]
    assert "| base(20) | base(40) | copilot |" in md
    assert f"{can['copilot']['mean']:.1f} [{can['copilot']['ci_lo']:.1f}, {can['copilot']['ci_hi']:.1f}]" in md
    assert can["copilot"]["mean"] == 75.0 and can["base_full"]["mean"] == 55.0
    assert "| can | 0, 1 |" in md and "+20.0 [" in md
    assert "| can | 510.0 | 190.0 | 0.37 |" in md  # mean over seeds and their ratio
    assert "| square | 700.0 | 350.0 | 0.50 |" in md
    assert len(rows) == 2
    assert "![Success per policy and task, and operator time per task](docs/report.png)" in md


def test_the_verdict_follows_the_paired_interval(tmp_path: Path) -> None:
    rep = _report(tmp_path / "r")
    can, square = rep["tasks"]["can"], rep["tasks"]["square"]
    assert can["copilot_minus_base_full"]["ci_lo"] > 0
    assert verdict(can, "base(40)").startswith("copilot beats base(40) (+20.0 points")
    assert square["copilot_minus_base_full"]["ci_lo"] < 0 < square["copilot_minus_base_full"]["ci_hi"]
    assert verdict(square, "base(40)").startswith("no clear difference: copilot is level with base(40) (+0.0 points")
    lost = dict(square, copilot_minus_base_full={"mean": -10.0, "ci_lo": -18.0, "ci_hi": -2.0})
    assert verdict(lost, "base(40)").startswith("copilot loses to base(40) (-10.0 points")
    behind = dict(square, copilot_minus_base_full={"mean": -1.0, "ci_lo": -24.0, "ci_hi": 25.0})
    assert verdict(behind, "base(40)").startswith("no clear difference: copilot is behind base(40) (-1.0 points")
    ahead = dict(square, copilot_minus_base_full={"mean": 3.0, "ci_lo": -4.0, "ci_hi": 9.0})
    assert verdict(ahead, "base(40)").startswith("no clear difference: copilot is ahead of base(40) (+3.0 points")


def test_a_task_no_policy_learns_gets_no_verdict_on_copilot(tmp_path: Path) -> None:
    for seed in (0, 1):
        write_run(tmp_path, "cubes", seed, {"base_warmup": 0.0, "base_full": 0.0, "copilot": 0.0}, collection=(1600.0, 3300.0))
    rep = build_report(load_results(tmp_path))
    cubes = rep["tasks"]["cubes"]
    assert verdict(cubes, "base(40)") == (
        "no policy completes the task in any rollout (2 seeds), so it says nothing about copilot against base(40)"
    )
    md = format_markdown(rep)
    assert "| cubes | 0, 1 | 0.0 [0.0, 0.0] | 0.0 [0.0, 0.0] | 0.0 [0.0, 0.0] | +0.0 [+0.0, +0.0] |" in md
    assert "zero-width bootstrap interval" in md  # the table's [0.0, 0.0] is explained
    assert "zero-width" not in format_markdown(_report(tmp_path / "r"))


def test_the_readme_section_is_replaced_and_the_rest_kept(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _report(tmp_path / "results")
    readme = tmp_path / "README.md"
    readme.write_text(README)
    assert main(["experiment", "report", str(tmp_path / "results"), "--readme", str(readme)]) == 0
    text = readme.read_text()
    head, rest = text.split(BEGIN)
    section, tail = rest.split(END)
    assert head == "# Project\n\nIntro.\n\n## Results\n\n" and tail == "\n\n## Next\n\nKept.\n"
    assert "old text" not in section and "| can | 0, 1 |" in section and "**square**: no clear difference" in section
    assert "wrote" in capsys.readouterr().err
    assert main(["experiment", "report", str(tmp_path / "results"), "--readme", str(readme)]) == 0
    assert readme.read_text() == text  # the same results give the same section


def test_the_figure_is_linked_relative_to_the_readme(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    _report(tmp_path / "results")
    readme = tmp_path / "README.md"
    readme.write_text(README)
    png = tmp_path / "docs" / "report.png"
    assert main(["experiment", "report", str(tmp_path / "results"), "--png", str(png), "--readme", str(readme)]) == 0
    assert png.exists() and "](docs/report.png)" in readme.read_text()


@pytest.mark.parametrize(
    "text",
    ["no markers here\n", f"{BEGIN}\n{BEGIN}\n{END}\n", f"{END}\nx\n{BEGIN}\n"],
    ids=["none", "twice", "reversed"],
)
def test_a_readme_without_its_markers_is_a_clear_error_and_left_alone(tmp_path: Path, text: str) -> None:
    readme = tmp_path / "README.md"
    readme.write_text(text)
    with pytest.raises(ConfigError, match="experiment-report:begin"):
        update_readme(readme, "new\n")
    assert readme.read_text() == text
    with pytest.raises(ConfigError, match="--readme"):
        update_readme(tmp_path / "missing.md", "new\n")


def test_the_readmes_experiment_section_is_what_the_committed_results_give() -> None:
    # The README's figures come from results/ and nowhere else: a results file committed without
    # `copilot experiment report results/ --png docs/report.png --readme README.md` fails here.
    repo = Path(__file__).resolve().parents[1]
    text = (repo / "README.md").read_text(encoding="utf-8")
    section = text.split(BEGIN, 1)[1].split(END, 1)[0]
    stamp, _, body = section.lstrip("\n").partition("\n")
    assert stamp.startswith("<!-- generated by")
    assert body == format_markdown(build_report(load_results(repo / "results")), "docs/report.png")
    assert (repo / "docs" / "report.png").is_file()
