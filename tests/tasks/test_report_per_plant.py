"""The report's table speaks of its plant: the paper's column only for the paper's
reactor (whose table stays exactly as published before), and one line wherever a figure
would surprise (a constant learner; gains measured against each m's own baseline)."""

from __future__ import annotations

from tasks.report import comparison_markdown, comparison_notes

#: The reactor's table header as every published report has it.
REACTOR_HEADER = (
    "| m | samples | ideal gain | learned gain | recovered (paper reading) [95 % CI] | paper | "
    "ratio of means [95 % CI] | median per scenario | test acc. by scenario / by sample | beats J* |"
)


def _row(m: int, gain_learned: float, accuracy: float) -> dict:
    return {
        "m": m,
        "samples": 4 * m,
        "gain_ideal": 0.2,
        "gain_learned": gain_learned,
        "recovered_advantage": gain_learned / 0.2,
        "ci": (0.0, 0.5),
        "ratio_of_means": gain_learned / 0.2,
        "ratio_ci": (0.0, 0.5),
        "median_per_scenario": 0.1,
        "test_accuracy": accuracy,
        "test_accuracy_by_sample": accuracy,
        "beats": 0,
    }


ROWS = [_row(5, 0.0, 1.0), _row(10, 0.05, 0.9)]


def test_the_reactor_table_is_unchanged():
    lines = comparison_markdown(ROWS, paper=True).splitlines()
    assert lines[0] == REACTOR_HEADER
    assert lines[1] == "|---:|---:|---:|---:|---|---:|---:|---:|---|---:|"
    assert lines[2].startswith("| 5 | 20 | 20.0% | 0.0% | 0.0% [0.0%, 50.0%] |  | 0.0% [0.0%, 50.0%] |")
    assert lines[3].startswith("| 10 | 40 | 20.0% | 5.0% | 25.0% [0.0%, 50.0%] | 12% | 25.0% [0.0%, 50.0%] |")


def test_another_plant_has_no_empty_paper_column():
    lines = comparison_markdown(ROWS, paper=False).splitlines()
    assert "paper |" not in lines[0]
    cells = {line.count("|") for line in lines}
    assert cells == {lines[0].count("|")}, "every line has the header's columns"
    assert lines[3].startswith("| 10 | 40 | 20.0% | 5.0% | 25.0% [0.0%, 50.0%] | 25.0% [0.0%, 50.0%] |")


def test_a_constant_learner_and_the_moving_baseline_are_explained():
    notes = comparison_notes(ROWS)
    assert "against that m's own nominal controller" in notes[0]
    assert len(notes) == 2 and notes[1].startswith("m = 5: 100 % test accuracy with a 0.0 % gain")
