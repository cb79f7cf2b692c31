"""The layers of docs/architecture.md: each imports only the layers below it (module level or
inside functions alike), so there is no import circle between them."""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
LAYERS = ["ups3s_jax", "tuning", "experiments", "ups3s"]       # bottom to top


def _imports(path: pathlib.Path):
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module.split(".")[0]


@pytest.mark.parametrize("layer", LAYERS)
def test_a_layer_imports_only_the_layers_below(layer):
    above = set(LAYERS[LAYERS.index(layer) + 1:])
    files = sorted((ROOT / layer).rglob("*.py"))
    assert files
    bad = [f"{f.relative_to(ROOT)}:{line} imports {name}" for f in files
           for line, name in _imports(f) if name in above]
    assert not bad, bad


def test_below_the_command_line_errors_are_exceptions_not_exits():
    # SystemExit only as a script's ``raise SystemExit(main())``; errors are ValueError / OSError
    bad = [f"{f.relative_to(ROOT)}:{i}" for layer in ("ups3s_jax", "tuning", "experiments")
           for f in (ROOT / layer).rglob("*.py")
           for i, line in enumerate(f.read_text().splitlines(), 1)
           if "SystemExit" in line and "SystemExit(main())" not in line]
    assert not bad, bad
