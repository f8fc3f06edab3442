"""The public API (fsjax/__init__.py) and the README's Python example, run as pasted."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

import fsjax

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_example() -> str:
    """The ```python block after the README's <!-- api-example --> marker."""
    text = README.read_text()
    match = re.search(r"<!-- api-example -->\s*```python\n(.*?)```", text, re.S)
    assert match, "README.md has no ```python block after <!-- api-example -->"
    return match.group(1)


def test_every_public_name_resolves():
    for name in fsjax.__all__:
        assert getattr(fsjax, name) is not None, name
    assert fsjax.load_predictor.__module__ == "fsjax.api"


def test_readme_example_runs_as_pasted(tmp_path, tiny_run):
    code = readme_example()
    assert len(code.strip().splitlines()) <= 12, "the README promises a ~10-line example"
    # the checkpoint the example names, made as the README's training command makes one
    folder = re.search(r'load_predictor\("([^"]+)"\)', code).group(1)
    shutil.copytree(tiny_run.folder, tmp_path / folder)
    script = tmp_path / "example.py"
    script.write_text(code)
    run = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    printed = run.stdout.split()
    assert len(printed) >= 3, run.stdout
    free_share = float(printed[0])
    assert 0.0 <= free_share <= 1.0


def test_load_predictor_equals_the_evaluation_path(tiny_run):
    frames = tiny_run.data.frames[:4]
    predict = fsjax.load_predictor(tiny_run.folder)
    maps = np.asarray(predict(frames))
    assert maps.shape == (4, 72, 96) and maps.dtype == np.uint8
    from fsjax.evaluate import make_predict_fn
    expected = make_predict_fn(fsjax.FreespaceNet(tiny_run.config))(tiny_run.variables, frames)
    np.testing.assert_array_equal(maps, np.asarray(expected))
