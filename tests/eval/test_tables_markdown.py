"""benchmarks/tables.py renders what ran (successes pooled over training seeds, with the binomial ±), marks
what did not, and averages only complete rows."""

import pytest
from benchmark_script import load

tables = load("tables")


def _cell(successes, at_end=None, failures=None, resumed=False, seconds_of=None, closest=()):
    """The fields of a cell JSON that tables.md reads (20 episodes, 10 training minutes); ``seconds_of``
    absent as in the cells written before runs recorded their own training seconds; ``closest``: the
    episodes' closest gripper-target distances (m) where any are given."""
    train = {"seconds": 600.0, "resumed": resumed}
    train |= {} if seconds_of is None else {"seconds_of": seconds_of}
    return {"success_once": {"successes": successes, "episodes": 20},
            "success_at_end": None if at_end is None else {"successes": at_end, "episodes": 20},
            "train": train, "failures": failures or {},
            "episodes": [{"outcome": {"closest_tcp_obj_dist": d}} for d in closest]}


def _line(lines, start):
    return next(line for line in lines if line.startswith(start))


def test_binomial_sd_in_successes():
    assert tables.binomial_sd(10, 20) == pytest.approx(2.236, abs=1e-3)  # the legend's example
    assert tables.binomial_sd(0, 20) == 0.0


def test_markdown_pools_seeds_marks_missing_and_averages_complete_rows():
    found = {("InCoM", "pick", 1): _cell(10, 8, {"no_grasp": 6, "dropped": 4}, closest=(0.1, 0.3)),
             ("InCoM", "pick", 2): _cell(10, 9, {"no_grasp": 5}, closest=(0.2, None)),
             ("InCoM", "close", 1): _cell(5), ("InCoM", "close", 2): _cell(5, resumed=True),
             ("DP", "pick", 1): _cell(0, resumed=True, seconds_of="run"),
             ("w/o DARM (Q-Former)", "close", 1): _cell(15), ("w/o DARM (Q-Former)", "close", 2): _cell(15)}
    md = tables.markdown(found, {"1": ["pick", "close"], "3": ["close"]}, [1, 2], "<!-- header -->")
    lines = md.splitlines()
    assert lines[0] == "<!-- header -->" and "binomial standard deviation in successes" in md
    incom = _line(lines, "| InCoM |")  # 20/40: ±√(40·0.5·0.5) = 3.2 successes
    assert incom == "| InCoM | 20/40 ±3.2 (50.0 %) · end 17/40 | 10/40 ±2.7 (25.0 %) | 37.5 |"
    assert _line(lines, "| DP |") == "| DP | 0/20 ±0.0 (0.0 %) · 1 of 2 seeds | not run | - |"
    floor = _line(lines, "| MLP (floor) |")
    assert floor == "| MLP (floor) | not run | not run | - |"
    assert lines.index(floor) < lines.index(_line(lines, "| ACT |")) < lines.index(incom)  # the floor first
    pick = "| InCoM | pick | 2 of 2 | 10.0 | median 20.0 cm (min 10.0) | `no_grasp` 11, `dropped` 4 |"
    assert _line(lines, "| InCoM | pick |") == pick  # the median over both seeds' episodes
    assert _line(lines, "| InCoM | close |") == "| InCoM | close | 2 of 2 | 10.0 * | - | none |"  # * resumed
    assert _line(lines, "| DP | pick |") == "| DP | pick | 1 of 2 | 10.0 | - | none |"  # its run's own time
    ref = _line(lines, "| InCoM (full")  # Table 3: the full model's Table 1 cells first
    assert ref == "| InCoM (full, from Table 1) | 10/40 ±2.7 (25.0 %) | 25.0 |"
    darm = _line(lines, "| w/o DARM")
    assert darm == "| w/o DARM (Q-Former) | 30/40 ±2.7 (75.0 %) | 75.0 |"
    assert lines.index(ref) < lines.index(darm)
    assert "Table 4" not in md  # not asked for


def test_markdown_without_cells_says_so():
    md = tables.markdown({}, {"1": ["pick"]}, [1, 2], "<!-- header -->")
    assert "No cell has been run yet" in md and "| method |" not in md
