"""What ``fsjax info`` reports: each configuration's parameter count and FLOPs per frame, and
with ``--layers`` each stage's multiply-adds (and, with ``--time``, its measured time)."""

from __future__ import annotations

import platform
from typing import Sequence

import jax

from fsjax import __version__, model, stages
from fsjax.config import ModelConfig, to_dict


def report(configs: Sequence[ModelConfig], layers: bool = False, repeats: int | None = None,
           seed: int = 0) -> dict:
    """``{"fsjax", "jax", "devices", "models": [{"config", "parameters", "flops_per_frame"}]}``,
    counted from shapes (nothing is compiled).

    ``layers``: each model also has ``"layers"``, one row per stage (:mod:`fsjax.stages`):
    ``{"stage", "macs", "macs_share", "layers": {module path: MACs}}``; with ``repeats`` each
    stage is also timed on random weights (``"ms"``, ``"ms_share"`` of the stages' sum) and the
    model gets ``"stages_ms"``, ``"network_ms"`` (the whole network jitted at once, timed in
    the same rounds) and ``"max_abs_diff"`` (chained stages vs network).
    """
    rows = []
    for config in configs:
        row = {"config": to_dict(config),
               "parameters": model.count_params(model.abstract_variables(config)["params"]),
               "flops_per_frame": model.count_flops(config)}
        if layers:
            row.update(_layers(config, repeats, seed))
        rows.append(row)
    return {"fsjax": __version__, "jax": jax.__version__,
            "devices": [str(d) for d in jax.devices()], "models": rows}


def _layers(config: ModelConfig, repeats: int | None, seed: int) -> dict:
    rows = stages.stage_macs(config)
    total = sum(r["macs"] for r in rows)
    for r in rows:
        r["macs_share"] = r["macs"] / total
    if repeats is None:
        return {"layers": rows}
    variables = model.init_variables(config, jax.random.PRNGKey(seed))
    timed = stages.time_stages(config, variables, repeats, seed)
    stages_s = sum(timed["seconds"].values())
    for r in rows:
        r["ms"] = 1e3 * timed["seconds"][r["stage"]]
        r["ms_share"] = timed["seconds"][r["stage"]] / stages_s
    return {"layers": rows, "repeats": repeats, "stages_ms": 1e3 * stages_s,
            "network_ms": 1e3 * timed["network_s"], "max_abs_diff": timed["max_abs_diff"]}


def format_layers(row: dict) -> list[str]:
    """One model's ``"layers"`` (:func:`report`) as a table."""
    timed = "stages_ms" in row
    name_width = max(len("stage"), *(len(r["stage"]) for r in row["layers"]))
    head = f"  {'stage':<{name_width}}  {'multiply-adds':>15}  {'share':>6}"
    lines = [head + (f"  {'ms':>9}  {'share':>6}" if timed else "")]
    for r in row["layers"]:
        line = f"  {r['stage']:<{name_width}}  {r['macs']:>15,d}  {100 * r['macs_share']:5.1f}%"
        lines.append(line + (f"  {r['ms']:9.3f}  {100 * r['ms_share']:5.1f}%" if timed else ""))
    total = sum(r["macs"] for r in row["layers"])
    lines.append(f"  {'total':<{name_width}}  {total:>15,d}  100.0%"
                 + (f"  {row['stages_ms']:9.3f}  100.0%" if timed else ""))
    if timed:
        lines.append(f"  {'whole network, one jit':<{name_width + 25}}  {row['network_ms']:9.3f}")
        lines.append(f"  each stage jitted alone on the previous one's output, batch 1, random weights; "
                     f"median of {row['repeats']} interleaved rounds")
    return lines


def format_report(result: dict) -> list[str]:
    """:func:`report` as the lines ``fsjax info`` prints."""
    lines = [f"fsjax {result['fsjax']}  jax {result['jax']}  python {platform.python_version()}",
             f"devices: {', '.join(result['devices'])}"]
    for row in result["models"]:
        c, params, flops = row["config"], row["parameters"], row["flops_per_frame"]
        lines += [f"\nFreespaceNet  size {c['size']}x{c['size']}  aux {'on' if c['aux'] else 'off'}  "
                  f"pyramid {'on' if c['pyramid'] else 'off'}  dtype {c['dtype']}  "
                  f"relu6 {'relu(x)-relu(x-6)' if c['relu6_as_relu'] else 'clip'}"
                  + (f"  width {c['width']:g}" if c.get("width", 1.0) != 1.0 else "")
                  + (f"  blocks per stage {c['blocks_per_stage']}" if c.get("blocks_per_stage") else "")
                  + (f"  decoder {c['decoder']}" if c.get("decoder", "paper") != "paper" else "")
                  + (f"  feature upsample {c['feature_upsample']}"
                     if c.get("feature_upsample", "transposed") != "transposed" else ""),
                  f"  parameters       {params:>14,d}  ({params / 1e6:.2f} M)",
                  f"  FLOPs per frame  {flops:>14,d}  ({flops / 1e9:.2f} G = "
                  f"{flops / 2e9:.2f} G multiply-adds)"]
        if "layers" in row:
            lines += [""] + format_layers(row)
    return lines
