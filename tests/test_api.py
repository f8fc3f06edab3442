"""The public API (fsjax/__init__.py) and the README's Python example, run as pasted."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np

import fsjax
from fsjax import train
from fsjax.config import ModelConfig, TrainConfig
from fsjax.data.batches import prepare
from fsjax.data.spec import load_dataset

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


def test_readme_example_runs_as_pasted(tmp_path):
    code = readme_example()
    assert len(code.strip().splitlines()) <= 12, "the README promises a ~10-line example"
    # the checkpoint the example names, made as the README's training command makes one
    folder = re.search(r'load_predictor\("([^"]+)"\)', code).group(1)
    data = load_dataset("synthetic:?n=8&width=96&height=72", "train")
    images, labels = prepare(data, 32)
    config = TrainConfig(epochs=1, samples_per_epoch=8, batch_size=4, augment=False)
    train.fit(ModelConfig(size=32), config, images, labels, tmp_path / folder, progress=False)
    script = tmp_path / "example.py"
    script.write_text(code)
    run = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    printed = run.stdout.split()
    assert len(printed) >= 3, run.stdout
    free_share = float(printed[0])
    assert 0.0 <= free_share <= 1.0


def test_load_predictor_equals_the_evaluation_path(tmp_path):
    data = load_dataset("synthetic:?n=8&width=96&height=72", "train")
    images, labels = prepare(data, 32)
    config = TrainConfig(epochs=1, samples_per_epoch=8, batch_size=4, augment=False)
    result = train.fit(ModelConfig(size=32), config, images, labels, tmp_path / "run",
                       progress=False)
    predict = fsjax.load_predictor(tmp_path / "run")
    maps = np.asarray(predict(data.frames[:4]))
    assert maps.shape == (4, 72, 96) and maps.dtype == np.uint8
    from fsjax.evaluate import make_predict_fn
    variables = {"params": result.state.params, "batch_stats": result.state.batch_stats}
    expected = make_predict_fn(fsjax.FreespaceNet(ModelConfig(size=32)))(variables, data.frames[:4])
    np.testing.assert_array_equal(maps, np.asarray(expected))
