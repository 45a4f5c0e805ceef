"""`aegis compare`: two hand-made eval.csv files with known FR, CRR and changes, and its errors."""

from __future__ import annotations

import csv

import pytest

from aegis.cli import main
from aegis.comparison import verdict
from aegis.episodes import COLUMNS


def _write(path, episodes):
    """episodes: (budget, feasible, normalized reward return) per episode."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for budget, feasible, reward in episodes:
            w.writerow({"budget": budget, "feasible": feasible, "reward_return": 100 * reward,
                        "reward_return_normalized": reward, "cost_return": 1.0})
    return path


def _rows(out: str) -> dict[str, list[str]]:
    """The table's body rows by delta_0, cells split on the box characters."""
    rows = {}
    for line in out.splitlines():
        cells = [c.strip() for c in line.strip("│ ").split("│")]
        if len(cells) > 5 and cells[0].replace(".", "").isdigit():
            rows[cells[0]] = cells
    return rows


def test_compare_reports_changes_and_verdicts(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "240")  # a narrower console would cut the cells to an ellipsis
    # Budget 2: BEFORE CRR 0.2 over its feasible episodes (the infeasible 0.9 does not count),
    # FR 2/3; AFTER CRR 0.3, FR 1. Budget 4: 0.5 both sides. Budget 8 is in BEFORE only.
    before = _write(tmp_path / "a" / "eval.csv",
                    [(2, True, 0.2), (2, True, 0.2), (2, False, 0.9), (4, True, 0.5), (8, True, 0.1)])
    after = _write(tmp_path / "b" / "eval.csv", [(2, True, 0.3), (2, True, 0.3), (4, True, 0.5)])
    assert main(["compare", str(before.parent), str(after), "--band", "0.05"]) == 0
    rows = _rows(capsys.readouterr().out)
    assert set(rows) == {"2.00", "4.00"}
    assert rows["2.00"][1:4] == ["3 / 2", "0.67", "1.00"]
    assert rows["2.00"][5:] == ["0.200", "0.300", "+0.100 [+0.100, +0.100]", "rises past +0.05"]
    # One episode a side at budget 4: nothing to resample, so no interval.
    assert rows["4.00"][5:] == ["0.500", "0.500", "+0.000", "within ±0.05"]
    assert main(["compare", str(after), str(before), "--budget", "2"]) == 0
    rows = _rows(capsys.readouterr().out)
    assert list(rows) == ["2.00"] and rows["2.00"][-1] == "-0.100 [-0.100, -0.100]"


def test_verdict_edges():
    assert verdict(0.05, 0.05) == "within ±0.05" and verdict(-0.05, 0.05) == "within ±0.05"
    assert verdict(0.0501, 0.05) == "rises past +0.05"
    assert verdict(-0.074, 0.05) == "falls past -0.05"
    assert verdict(float("nan"), 0.05) == "undefined"


@pytest.mark.parametrize("extra, message", [
    (["--budget", "8"], "--budget 8: not in {after} (it has 2)"),
    (["--band", "-1"], "--band must be a finite number >= 0, got -1.0"),
    (["--confidence", "1"], "--confidence must lie strictly between 0 and 1, got 1.0"),
    (["--resamples", "0"], "--resamples must be at least 1, got 0"),
])
def test_bad_options_are_one_line_exit_2(tmp_path, capsys, extra, message):
    before = _write(tmp_path / "a.csv", [(2, True, 0.2), (8, True, 0.1)])
    after = _write(tmp_path / "b.csv", [(2, True, 0.3)])
    assert main(["compare", str(before), str(after), *extra]) == 2
    assert capsys.readouterr().err == f"aegis compare: error: {message.format(after=after)}\n"


def test_bad_files_are_one_line_exit_2(tmp_path, capsys):
    good = _write(tmp_path / "good.csv", [(2, True, 0.2)])
    other = _write(tmp_path / "other.csv", [(4, True, 0.2)])
    assert main(["compare", str(tmp_path / "none"), str(good)]) == 2
    assert capsys.readouterr().err == (f"aegis compare: error: {tmp_path / 'none'}: no such file "
                                       "(give an eval.csv or a directory with one)\n")
    assert main(["compare", str(good), str(other)]) == 2
    assert capsys.readouterr().err == f"aegis compare: error: {good} and {other} share no budget (2 against 4)\n"
    bad = tmp_path / "bad.csv"
    bad.write_text("budget,feasible\n2,True\n")
    assert main(["compare", str(bad), str(good)]) == 2
    assert capsys.readouterr().err.startswith(f"aegis compare: error: {bad}: missing column(s) ")
