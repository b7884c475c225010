"""The tables the commands print at the end of a run."""

from __future__ import annotations

from rich.table import Table

from flows.cli.session import console, say


def print_table(title: str, columns: tuple[str, ...], rows: list[list[str]], report: str | None = None) -> None:
    """A summary table, then where the report is."""
    table = Table(*columns, title=title)
    for row in rows:
        table.add_row(*row)
    console.print(table)
    if report is not None:
        say(f"report: {report}")


def percent_ci(value: float, interval, sep: str = " ") -> str:
    return f"{value:.1%}{sep}[{interval[0]:.1%}, {interval[1]:.1%}]"


def print_generate_summary(summary: dict) -> None:
    print_table(summary["store"], ("status", "scenarios"), [[name, str(n)] for name, n in summary["counts"].items()])
    times = summary["solve_time"]
    if times:
        say(
            f"solve time: median {times['q50']:.3g} s, p90 {times['q90']:.3g} s, "
            f"max {times['q100']:.3g} s, sum {times['sum']:.3g} s over {times['n']}"
        )
    say(
        f"{len(summary['chunks_solved'])} chunks solved in this run "
        f"({summary['scenarios_solved']} scenarios), wall {summary['wall_time']:.1f} s"
    )
    say(f"open it with: xarray.open_zarr({summary['store']!r})")


def print_reproduce_summary(summary: dict, config) -> None:
    # Short headers, the intervals on a line of their own: readable at 80 columns.
    columns = (
        "m",
        "samples",
        "ideal gain",
        "learned gain",
        "recovered\n(paper)\n[95 % CI]",
        "ratio of\nmeans\n[95 % CI]",
        "test acc.\n(by\nscenario)",
    )
    rows = [
        [
            str(row["m"]),
            str(row["samples"]),
            f"{row['gain_ideal']:.1%}",
            f"{row['gain_learned']:.1%}",
            percent_ci(row["recovered_advantage"], row["ci"], "\n"),
            percent_ci(row["ratio_of_means"], row["ratio_ci"], "\n"),
            "–" if row["test_accuracy"] != row["test_accuracy"] else f"{row['test_accuracy']:.1%}",
        ]
        for row in summary["rows"]
    ]
    title = f"Closed loop on the validation cloud, {config.model}, M = {config.with_plant_sizes().M}"
    print_table(title, columns, rows)
    from tasks.report import comparison_notes  # the run is over: its imports are loaded

    for note in comparison_notes(summary["rows"]):
        say(note)
    if summary.get("deployable"):
        say(deployable_line(summary["deployable"]))
    say(f"report: {summary['report']}")


def deployable_line(deployable: dict) -> str:
    """The deployable controller (what a user ships) in one line, beside the paper's table."""
    step = deployable["step_seconds"]
    return (
        f"deployable controller ({deployable['directory']}): gap to J* "
        f"{percent_ci(deployable['gap'], deployable['gap_ci'])} against the nominal replay's "
        f"{percent_ci(deployable['replay_gap'], deployable['replay_gap_ci'])} on {deployable['scenarios']} "
        f"scenarios; step median {step['median_s'] * 1e6:.0f} µs, p99 {step['p99_s'] * 1e6:.0f} µs"
    )


def print_aggregate_summary(summary: dict, config, stored_model: str) -> None:
    columns = (
        "round",
        "relabel solves",
        "mean J",
        "gap to J* [95 % CI]",
        "vs round 0",
        "advantage over the nominal replay [95 % CI]",
    )
    rows = [
        [
            str(row["round"]),
            str(row["relabel_solves"]),
            f"{row['mean_cost']:.4f}",
            percent_ci(row["gap"], row["gap_ci"]),
            f"{row['gap_vs_round0']:.2f}",
            percent_ci(row["advantage_over_replay"], row["advantage_ci"]),
        ]
        for row in summary["rounds"]
    ]
    title = f"Learned output feedback on the validation cloud, {stored_model}, M = {config.M}, m = {config.m}"
    print_table(title, columns, rows, summary["report"])


def print_certify_summary(summary: dict) -> None:
    columns = ("controller", "scenarios", "failures (bounds)", "certified", "smallest eps", "smallest gap", "mean gap")
    rows = [
        [
            c["controller"],
            str(c["n_scenarios"]),
            f"{c['failures']} ({c['bound_violations']})",
            "yes" if c["certified"] else "no",
            f"{c['risk_bound']:.4f}",
            "none" if c["smallest_certified_gap"] is None else f"{c['smallest_certified_gap']:.2%}",
            "–" if c["mean_gap"] is None else f"{c['mean_gap']:.2%}",
        ]
        for c in summary["controllers"]
    ]
    print_table(summary["statement"], columns, rows, summary["certificate"])
