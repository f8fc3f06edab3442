"""Shared helpers of the experiment scripts: RESULTS.md sections and where a result came from.

A script's section of RESULTS.md sits between ``<!-- NAME:begin -->`` and ``<!-- NAME:end -->``
and is replaced as a whole when the script runs again; everything else in the file is kept.
:func:`provenance` says which command, commit, date and machine produced it.
"""

from __future__ import annotations

import datetime
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "RESULTS.md"
FIGURES = HERE / "figures"
SHARED = ROOT.parent / "shared"
CAMVID = SHARED / "data" / "camvid"
PRETRAINED = SHARED / "assets" / "mobilenet_v2_1.0_224_quant.tflite"
HEADER = "# fsjax experiment results\n"
# What --quick smoke runs train: a small network (width 0.25, one block per stage) that runs
# every code path of the paper's at a fraction of its compile time.
QUICK_MODEL_FLAGS = ["--width", "0.25", "--blocks-per-stage", "1"]


def markers(name: str) -> tuple[str, str]:
    """The begin and end markers of section ``name``."""
    return f"<!-- {name}:begin -->", f"<!-- {name}:end -->"


def replace_section(text: str, path: Path, begin: str, end: str) -> None:
    """Put ``text`` (which starts with ``begin`` and ends with ``end``) into ``path``,
    replacing an earlier section with those markers, or appending it."""
    path = Path(path)
    old = path.read_text() if path.exists() else HEADER
    if begin in old and end in old:
        head, rest = old.split(begin, 1)
        new = head + text + rest.split(end, 1)[1]
    else:
        new = old.rstrip("\n") + "\n\n" + text + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(new)


def write_section(path: Path, name: str, body: str) -> None:
    """Write ``body`` as section ``name`` of ``path`` (markers added here)."""
    begin, end = markers(name)
    replace_section("\n".join([begin, body.strip("\n"), end]), path, begin, end)


def command_line(script: str, argv) -> str:
    """``python experiments/SCRIPT ARGS`` as it was run (``argv`` None: sys.argv)."""
    args = sys.argv[1:] if argv is None else list(argv)
    return " ".join(["python", f"experiments/{script}", *(shlex.quote(str(a)) for a in args)])


def git_commit() -> str:
    """Short commit of the checkout, "+ local changes" when the tracked files differ from it."""
    def git(*args):
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=20)

    try:
        head = git("rev-parse", "--short", "HEAD")
        if head.returncode != 0:
            return "unknown (not a git checkout)"
        dirty = git("status", "--porcelain", "--untracked-files=no").stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown (git not available)"
    return head.stdout.strip() + (" + local changes" if dirty else "")


def machine() -> str:
    """CPU model, core count and JAX devices, in one line."""
    import jax

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    devices = ", ".join(sorted({f"{d.platform}:{d.device_kind}" for d in jax.devices()}))
    return f"{cpu}, {os.cpu_count()} cores; JAX {jax.__version__} on {devices}"


def provenance(script: str, argv) -> str:
    """A markdown paragraph: command, commit, UTC date, machine."""
    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return (f"Command: `{command_line(script, argv)}`  \n"
            f"Commit: `{git_commit()}`; run {date}; machine: {machine()}.")


def relative_link(target: Path, results: Path) -> str:
    """Path of ``target`` as a link written in ``results`` (relative to its folder)."""
    return Path(os.path.relpath(Path(target).resolve(), Path(results).resolve().parent)).as_posix()


def progress(total: int, description: str):
    """A tqdm bar on stderr (the scripts' progress display)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=description, file=sys.stderr, dynamic_ncols=True, leave=False)


def named_checkpoints(entries) -> list[tuple[str, str]]:
    """``--model NAME=CHECKPOINT`` entries -> ``[(name, checkpoint)]``; ValueError naming the
    first that is not of that form."""
    models = []
    for entry in entries:
        name, sep, path = entry.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--model {entry!r}: expected NAME=CHECKPOINT")
        models.append((name, path))
    return models
