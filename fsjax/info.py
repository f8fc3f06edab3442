"""What ``fsjax info`` reports: each configuration's parameter count and FLOPs per frame."""

from __future__ import annotations

import platform
from typing import Sequence

import jax

from fsjax import __version__, model
from fsjax.config import ModelConfig, to_dict


def report(configs: Sequence[ModelConfig]) -> dict:
    """``{"fsjax", "jax", "devices", "models": [{"config", "parameters", "flops_per_frame"}]}``,
    counted from shapes (nothing is compiled)."""
    rows = [{"config": to_dict(config),
             "parameters": model.count_params(model.abstract_variables(config)["params"]),
             "flops_per_frame": model.count_flops(config)} for config in configs]
    return {"fsjax": __version__, "jax": jax.__version__,
            "devices": [str(d) for d in jax.devices()], "models": rows}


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
                  + (f"  blocks per stage {c['blocks_per_stage']}" if c.get("blocks_per_stage") else ""),
                  f"  parameters       {params:>14,d}  ({params / 1e6:.2f} M)",
                  f"  FLOPs per frame  {flops:>14,d}  ({flops / 1e9:.2f} G = "
                  f"{flops / 2e9:.2f} G multiply-adds)"]
    return lines
