"""The package's import graph: data flows one way (README "Architecture", docs/design.md "Modules").

Every module of mjx_declutter sits in one layer of LAYERS; it may import modules of its own layer or below,
never above, and the graph has no cycle. Package imports sit at module level, where this test sees them: an
import inside a function would hide a cycle rather than remove it. Third-party imports may be lazy.
"""
import ast
import os

import pytest

PACKAGE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "mjx_declutter")

# Low to high. The arrows the README forbids follow from the order: env never imports the learner or perception,
# the learner never imports perception, and no library module imports a command.
LAYERS = (
    ("base", ("config", "variants", "camera", "appearance", "scene", "cli", "sharding", "noisy", "networks")),
    ("env", ("raycount", "env")),
    ("rollout", ("rollout",)),
    ("learner", ("replay", "ddpg_her")),
    ("perception", ("contours", "depth_count", "counter", "hed_flax", "render", "perception")),
    ("gym", ("gym",)),
    ("runs", ("job", "checkpoint", "runner", "pretrained")),
    ("commands", ("train", "play", "__main__")),
)
LAYER = {m: i for i, (_, mods) in enumerate(LAYERS) for m in mods}


def _modules() -> dict[str, ast.Module]:
    return {f[:-3]: ast.parse(open(os.path.join(PACKAGE, f)).read(), f) for f in sorted(os.listdir(PACKAGE))
            if f.endswith(".py") and f != "__init__.py"}


def _package_imports(node: ast.AST) -> set[str]:
    """The mjx_declutter modules an import statement names (``from mjx_declutter import a, b``, ``import
    mjx_declutter.a``, ``from mjx_declutter.a import x``)."""
    out = set()
    if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
        if node.module == "mjx_declutter":
            out |= {a.name for a in node.names}
        elif node.module.startswith("mjx_declutter."):
            out.add(node.module.split(".")[1])
    elif isinstance(node, ast.Import):
        out |= {a.name.split(".")[1] for a in node.names if a.name.startswith("mjx_declutter.")}
    return out


def graph(modules: dict[str, ast.Module]) -> dict[str, set[str]]:
    return {name: set().union(*(_package_imports(n) for n in ast.walk(tree))) - {name}
            for name, tree in modules.items()}


def find_cycle(g: dict[str, set[str]]) -> list[str] | None:
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for n in sorted(g.get(m, ())):
            if state.get(n) == "open":
                return stack[stack.index(n):] + [n]
            if n not in state and (found := visit(n)):
                return found
        stack.pop()
        state[m] = "done"

    for m in sorted(g):
        if m not in state and (found := visit(m)):
            return found
    return None


def upward(g: dict[str, set[str]]) -> list[str]:
    """Each import from a lower layer into a higher one, as 'a (layer) -> b (layer)'."""
    name = lambda m: LAYERS[LAYER[m]][0]
    return [f"{a} ({name(a)}) -> {b} ({name(b)})" for a in sorted(g) for b in sorted(g[a]) if LAYER[b] > LAYER[a]]


def test_every_module_has_a_layer():
    assert sorted(set(_modules()) - set(LAYER)) == []
    assert sorted(set(LAYER) - set(_modules())) == []


def test_no_module_imports_a_higher_layer():
    assert upward(graph(_modules())) == []


def test_the_import_graph_has_no_cycle():
    assert find_cycle(graph(_modules())) is None


def test_package_imports_are_at_module_level():
    lazy = []
    for name, tree in _modules().items():
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lazy += [f"{name}.{fn.name}: {m}" for n in ast.walk(fn) for m in sorted(_package_imports(n))]
    assert lazy == []


@pytest.mark.parametrize("g, cycle, up", [
    ({"env": {"ddpg_her"}, "ddpg_her": set()}, None, ["env (env) -> ddpg_her (learner)"]),
    ({"ddpg_her": {"perception"}, "perception": {"ddpg_her"}}, ["ddpg_her", "perception", "ddpg_her"],
     ["ddpg_her (learner) -> perception (perception)"]),
    ({"checkpoint": {"train"}, "train": {"checkpoint"}}, ["checkpoint", "train", "checkpoint"],
     ["checkpoint (runs) -> train (commands)"]),
    ({"train": {"play", "env"}, "play": {"env"}, "env": set()}, None, []),
])
def test_the_checks_catch_what_they_are_for(g, cycle, up):
    """The checks above on made-up graphs: a forbidden arrow and a cycle are found, a clean graph passes."""
    assert find_cycle(g) == cycle
    assert upward(g) == up
