"""The README's Python snippet runs as written (a user's first contact with the library)."""

import pathlib
import re

import numpy as np

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_blocks_run(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README.md has no python block"
    for code in blocks:
        namespace: dict = {}
        exec(compile(code, str(README), "exec"), namespace)
    # the snippet's own results are physical, not just "it ran"
    np.testing.assert_allclose(np.asarray(namespace["q_back"]), np.asarray(namespace["q"]),
                               atol=1e-12)
    assert not bool(namespace["traj"].diverged)
    assert 0 < float(capsys.readouterr().out.split()[-1]) < 0.02   # rad, the paper's scale
