"""The README's results table is what tools/readme_table.py writes from docs/results.json."""

from __future__ import annotations

import importlib.util
import json
import shlex
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tool():
    spec = importlib.util.spec_from_file_location("readme_table", REPO / "tools" / "readme_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_readme_table_is_generated_from_results(tool):
    results = json.loads((REPO / "docs" / "results.json").read_text(encoding="utf-8"))
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    assert tool.replace_table(readme, tool.render(results)) == readme
    assert tool.main(["--check"]) == 0
    # One table row per results row, and the caption names the machine.
    block = readme[readme.index(tool.START) : readme.index(tool.END)]
    assert sum(line.startswith("| ") for line in block.splitlines()) == len(results["rows"]) + 1
    machine = results["machine"]
    assert f"device `{machine['device']}`" in block and f"Warp {machine['warp']}" in block


@pytest.mark.parametrize(
    ("value", "fmt", "cell"),
    [
        (None, "{:.4f}", "–"),
        (0.00456, "{:.4f}", "0.0046"),
        (15904, "{:,}", "15,904"),
        ({"at_least": 9.62}, "{:.3g}x", "≥9.62x"),
        ("CesiumMan", None, "CesiumMan"),
    ],
)
def test_cells(tool, value, fmt, cell):
    assert tool.format_value(value, fmt) == cell


def test_check_fails_on_a_stale_table_and_rewrite_mends_it(tool, tmp_path):
    results = {
        "machine": {"host": "2-core CPU host", "device": "cpu", "warp": "1.20.1", "date": "2026-12-25"},
        "caption": "Test.",
        "columns": [{"key": "scene", "header": "scene", "align": "left"}, {"key": "x", "header": "x"}],
        "rows": [{"id": "a", "scene": "a", "x": 1}, {"id": "b", "scene": "b"}],
    }
    (tmp_path / "results.json").write_text(json.dumps(results), encoding="utf-8")
    readme = tmp_path / "README.md"
    readme.write_text(f"# t\n{tool.START}\nold\n{tool.END}\nend\n", encoding="utf-8")
    paths = ["--results", str(tmp_path / "results.json"), "--readme", str(readme)]
    assert tool.main([*paths, "--check"]) == 1
    assert tool.main(paths) == 0
    assert tool.main([*paths, "--check"]) == 0
    text = readme.read_text(encoding="utf-8")
    assert "| a | 1 |\n| b | – |\n" in text and text.endswith(f"{tool.END}\nend\n") and "old" not in text


def test_update_from_failures_takes_the_default_rows(tool):
    results = {"rows": [{"id": "demo", "scene": "demo", "mae_worst": 1.0, "speedup_warp": 9.0}]}
    failures = [
        {"scene": "demo", "method": "sum", "mae_worst": 0.05},
        {
            "scene": "demo",
            "method": "default",
            "vertices": 5133,
            "mae_worst": 0.004,
            "loop_seconds_per_frame": 0.19,
            "temporal_truth_rms": 0.0019,
            "noise_temporal_rms": 0.0029,
        },
        {"scene": "other", "method": "default", "mae_worst": 0.1},
    ]
    assert tool.update_from_failures(results, failures, "default") == ["demo"]
    [row] = results["rows"]
    assert row["mae_worst"] == 0.004 and row["vertices"] == 5133 and row["seconds_per_frame"] == 0.19
    assert row["speedup_warp"] == 9.0  # columns a failures run does not measure are kept
    assert row["temporal_ratio"] == pytest.approx(0.0019 / 0.0029, rel=1e-12)
    # A run without a second reference (--no-second-reference) leaves the ratio as it was.
    failures[1].update(temporal_truth_rms=float("nan"), noise_temporal_rms=float("nan"), mae_worst=0.005)
    assert tool.update_from_failures(results, failures, "default") == ["demo"]
    assert row["mae_worst"] == 0.005 and row["temporal_ratio"] == pytest.approx(0.0019 / 0.0029, rel=1e-12)


def _bash_commands() -> list[str]:
    """Every command of the README's bash blocks, split at ``&&``, comments dropped."""
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    blocks = [block.split("\n", 1)[1] for block in readme.split("```")[1::2] if block.startswith("bash\n")]
    return [part.strip() for block in blocks for line in block.splitlines() for part in line.split("&&")]


def test_readme_cli_lines_parse():
    # Every warp-ao line the README shows names a subcommand and flags the CLI has (parsed, not run).
    from warp_ao.cli import build_parser

    lines = [shlex.split(c, comments=True) for c in _bash_commands() if "warp-ao" in c.split(" ", 1)[0]]
    assert len(lines) >= 15
    for tokens in lines:
        if "--help" not in tokens:
            build_parser().parse_args(tokens[1:])


def test_ci_runs_the_readme_test_command():
    commands = _bash_commands()
    tests = [c for c in commands if "pytest" in c]
    assert len(tests) == 1
    install = commands[commands.index(tests[0]) - 1]
    assert f"{install} && {tests[0]}" in (REPO / ".ci" / "run").read_text(encoding="utf-8")


def test_readme_names_the_public_api():
    import warp_ao

    readme = (REPO / "README.md").read_text(encoding="utf-8")
    listed = readme.split("`warp_ao.__all__`:", 1)[1].split(")", 1)[0]
    assert sorted(name.strip(" `\n") for name in listed.split(",")) == sorted(set(warp_ao.__all__) - {"__version__"})
