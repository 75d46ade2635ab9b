"""The README and docs/design.md say what the code does: the module tables list every module in its layer, the
README shows at most 10 commands, and .ci/run runs the README's test command verbatim."""
import os
import re

from test_layers import LAYER, LAYERS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _read(*path: str) -> str:
    return open(os.path.join(ROOT, *path)).read()


def _commands(markdown: str) -> list[str]:
    """The shell commands of a markdown page: the indented code lines that start with a program."""
    return [line.strip() for line in markdown.splitlines()
            if re.match(r"^    (python|pip|CUDA_VISIBLE_DEVICES|JAX_|tar|bash) ", line)]


def _table_layers(markdown: str) -> dict[str, str]:
    """module -> layer, from the rows of a markdown table whose first cell is a layer name."""
    names = {name for name, _ in LAYERS}
    out = {}
    for row in markdown.splitlines():
        cells = [c.strip() for c in row.strip().strip("|").split("|")]
        if len(cells) >= 2 and cells[0] in names:
            for module in re.findall(r"`(\w+)\.py`", cells[1]):
                out[module] = cells[0]
    return out


def test_the_readme_shows_at_most_ten_commands():
    commands = _commands(_read("README.md"))
    assert 2 <= len(commands) <= 10, commands


def test_ci_runs_the_readme_test_command():
    tests = [c for c in _commands(_read("README.md")) if "pytest" in c]
    assert len(tests) == 1
    ci = [line.strip() for line in _read(".ci", "run").splitlines() if line.strip() and not line.startswith("#")]
    assert ci[-1] == tests[0]


def test_module_tables_match_the_layers():
    layers = {m: LAYERS[i][0] for m, i in LAYER.items() if m != "__main__"}
    assert _table_layers(_read("README.md")) == layers
    assert _table_layers(_read("docs", "design.md")) == layers
