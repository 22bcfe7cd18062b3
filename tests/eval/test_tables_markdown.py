"""benchmarks/tables.py renders what ran, marks what did not, and averages only complete rows."""

import importlib.util
from pathlib import Path

spec = importlib.util.spec_from_file_location("tables",
                                              Path(__file__).parents[2] / "benchmarks" / "tables.py")
tables = importlib.util.module_from_spec(spec)
spec.loader.exec_module(tables)


def _row(table, method, task, mean, mse):
    return {"table": table, "method": method, "task": task, "mean": mean, "std": 0.0, "heldout_mse": mse}


def test_markdown_cells_means_and_missing_runs():
    rows = [_row("1", "InCoM", "pick", 0.5, 0.1), _row("1", "InCoM", "close", 0.25, 0.3),
            _row("1", "DP", "pick", 0.0, 0.2), _row("3", "w/o DARM (Q-Former)", "close", 0.75, None)]
    md = tables.markdown(rows, {"1": ["pick", "close"], "3": ["close"], "4": ["close"]}, "<!-- header -->")
    lines = md.splitlines()
    incom = next(line for line in lines if line.startswith("| InCoM |"))
    assert incom == "| InCoM | 50 ± 0 · 0.100 | 25 ± 0 · 0.300 | 37.5 | 0.200 |"
    dp = next(line for line in lines if line.startswith("| DP |"))
    assert "not run" in dp and dp.endswith("| - | - |")  # incomplete rows get no mean
    darm = next(line for line in lines if line.startswith("| w/o DARM"))
    assert darm == "| w/o DARM (Q-Former) | 75 ± 0 | 75.0 | - |"
    ref = next(line for line in lines if line.startswith("| InCoM (full"))  # Table 3: the full model first
    assert ref == "| InCoM (full, from Table 1) | 25 ± 0 · 0.300 | 25.0 | 0.300 |"
    assert lines.index(ref) < lines.index(darm)
    assert "Table 4" not in md  # no rows, no table
    end = tables.markdown([{**rows[0], "mean_at_end": 0.25}], {"1": ["pick"]}, "")
    assert "| InCoM | 50 ± 0 (end 25) · 0.100 | 50.0 | 0.100 |" in end  # both MS-HAB metrics when measured
