"""fsjax.info and `fsjax info`: parameters, FLOPs and the per-stage table."""

import json

from fsjax import cli, info, stages
from fsjax.config import ModelConfig
from helpers import SMALL, SMALL_FLAGS


def test_layer_rows_add_up_to_the_reported_flops():
    for config in (ModelConfig(), SMALL):
        row = info.report([config], layers=True)["models"][0]
        assert 2 * sum(r["macs"] for r in row["layers"]) == row["flops_per_frame"]
        assert abs(sum(r["macs_share"] for r in row["layers"]) - 1) < 1e-9


def test_info_layers_prints_the_table(capsys):
    assert cli.main(["info", "--layers", "--size", "64"]) == 0
    out = capsys.readouterr().out
    assert "multiply-adds" in out and "ms" not in out.split("multiply-adds")[1].splitlines()[0]
    for stage in stages.stages(ModelConfig(size=64)):
        assert f"  {stage.name} " in out
    total = next(line for line in out.splitlines() if line.strip().startswith("total"))
    flops = info.report([ModelConfig(size=64)])["models"][0]["flops_per_frame"]
    assert f"{flops // 2:,d}" in total


def test_info_layers_time_json(capsys):
    assert cli.main(["info", "--time", "--repeats", "2", "--json"] + SMALL_FLAGS) == 0
    row = json.loads(capsys.readouterr().out)["models"][0]
    assert [r["stage"] for r in row["layers"]] == [s.name for s in stages.stages(SMALL)]
    assert all(r["ms"] > 0 for r in row["layers"]) and row["network_ms"] > 0
    assert abs(sum(r["ms_share"] for r in row["layers"]) - 1) < 1e-9
    assert row["max_abs_diff"] <= 1e-5
