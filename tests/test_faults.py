"""Training faults: no fault loses more than the work since the last checkpoint, and each
ends with exit status 2 and one message (or, for kill -9, a clean ``--resume``).

The real trainings run ``fsjax train`` (the small size-32 network of tests/helpers.py, batch 2,
4 steps, a checkpoint every step), several at once, sharing the test run's persistent JAX
compilation cache so that only the first one compiles; those that are killed, or run beside
the others, in subprocesses, the NaN run, the last resume and the reference in the test's own
process (one trace of the train step between them):

* a run killed with SIGKILL from outside once step 1 is saved (during training; the others
  start after it, its compiled programs in the cache), resumed with
  ``FSJAX_TEST_KILL_IN_SAVE=3`` so that it kills itself while checkpoint 3 is being written
  (every item written, the step not yet committed), then resumed to the end: its final
  parameters, batch statistics and optimizer state must equal the reference's;
* a run whose loss becomes NaN (``--lr 1e30``);
* where the test runs as root and ``unshare`` works: runs on tiny tmpfs mounts in a private
  mount namespace, a full one (fails before training) and one that fills up after the first
  checkpoint;
* an uninterrupted reference run, last.
"""

import contextlib
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from fsjax import checkpoint, runlock
from fsjax.cli import main
from helpers import SMALL_FLAGS
from test_train import write_folder_dataset

REPO = Path(__file__).resolve().parents[1]
STEPS = 4
FLAGS = [*SMALL_FLAGS, "--epochs", "1", "--samples-per-epoch", str(2 * STEPS),
         "--batch-size", "2", "--checkpoint-every", "1", "--eval-every", "0", "--seed", "3"]
TIMEOUT_S = 900


def write_dataset(root: Path, n=6, height=48, width=64) -> Path:
    """A folder dataset: dark textured frames with a bright free floor below a random row."""
    write_folder_dataset(root, n=n, height=height, width=width)
    return root


def environment(**extra) -> dict:
    env = dict(os.environ, FSJAX_CACHE="off", PYTHONUNBUFFERED="1")  # XLA cache: conftest's
    env.pop(checkpoint.KILL_IN_SAVE_ENV, None)
    env.update(extra)
    return env


def train_args(data: Path, out: Path, *extra) -> list[str]:
    return ["train", "--data", f"folder:{data}", "--out", str(out), *FLAGS, *extra]


def train_command(data: Path, out: Path, *extra) -> list[str]:
    return [sys.executable, "-m", "fsjax.cli", *train_args(data, out, *extra)]


def train_here(args: list[str], log: Path) -> int:
    """``fsjax train`` in this process, what it prints kept in ``log``: the runs that need no
    process of their own (no kill) share one trace of the train step instead of paying a
    process start-up each."""
    with pytest.MonkeyPatch.context() as patch, open(log, "w") as file, \
            contextlib.redirect_stdout(file), contextlib.redirect_stderr(file):
        patch.setenv("FSJAX_CACHE", "off")  # as the subprocesses: conftest's XLA cache
        return main(args)


class Run:
    """A ``fsjax train`` subprocess, its stderr kept in a file."""

    def __init__(self, command, log: Path, **env):
        self.log = log
        self._file = open(log, "w")
        self.process = subprocess.Popen(command, cwd=REPO, env=environment(**env),
                                        stdout=self._file, stderr=subprocess.STDOUT)

    def wait(self) -> int:
        try:
            return self.process.wait(timeout=TIMEOUT_S)
        finally:
            self._file.close()

    @property
    def output(self) -> str:
        return self.log.read_text()


def error_lines(text: str) -> list[str]:
    # tqdm redraws with \r: the error may share a line with the last progress bar
    return [line[line.index("fsjax: error:"):] for line in text.replace("\r", "\n").splitlines()
            if "fsjax: error:" in line]


def steps(out: Path) -> list[str]:
    folder = out / checkpoint.LAST
    return sorted(p.name for p in folder.iterdir()) if folder.is_dir() else []


def wait_for(path: Path, process: subprocess.Popen, timeout=TIMEOUT_S):
    """Until ``path`` exists; the process ending first fails."""
    start = time.monotonic()
    while not path.exists():
        assert process.poll() is None, f"the run ended (rc {process.returncode}) before {path}"
        assert time.monotonic() - start < timeout, f"no {path} after {timeout} s"
        time.sleep(0.02)


def full_state(out: Path, step: int) -> dict:
    """Every array of checkpoint ``step`` (params, batch_stats, opt_state, step)."""
    mngr = checkpoint.manager(out / checkpoint.LAST, keep=1, read_only=True)
    restored = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
    return jax.tree_util.tree_map(np.asarray, restored["state"])


FULL_DISK_SCRIPT = """
set -u
for name in full small; do mkdir -p "$ROOT/$name"; done
mount -t tmpfs -o size=64k tmpfs "$ROOT/full" || {{ echo MOUNT_FAILED; exit 0; }}
dd if=/dev/zero of="$ROOT/full/filler" bs=4k >/dev/null 2>&1
{full_command} > "$ROOT/full.log" 2>&1; echo $? > "$ROOT/full.rc"
mount -t tmpfs -o size=5m tmpfs "$ROOT/small"
{small_command} > "$ROOT/small.log" 2>&1; echo $? > "$ROOT/small.rc"
cp -r "$ROOT/small/run" "$ROOT/small-copy"
"""


def start_full_disk(root: Path, data: Path):
    """The tmpfs runs, in a private mount namespace (the mounts vanish with it)."""
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return None
    root.mkdir(parents=True)
    quote = lambda parts: " ".join(f"'{p}'" for p in parts)  # noqa: E731
    script = FULL_DISK_SCRIPT.format(
        full_command=quote(train_command(data, root / "full" / "run")),
        # The 5 MiB tmpfs holds one checkpoint of the default recipe's state and not two:
        # checkpoint.save asks for 3.8 MB free (2.65 MB of arrays, 5 %, 1 MiB of margin), and
        # the first checkpoint takes 2.4-2.5 MB of it. The same flags as the other runs, so
        # their compiled programs serve this run too.
        small_command=quote(train_command(data, root / "small" / "run")))
    return Run(["unshare", "-m", "sh", "-c", script], root / "unshare.log", ROOT=str(root))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Run every training subprocess (about three at a time); return their outcomes."""
    root = tmp_path_factory.mktemp("faults")
    data = write_dataset(root / "data")
    result = {"root": root, "data": data}

    # 1. SIGKILL from outside, during training, once checkpoint 1 exists. The others start
    # after that: its train step is then in the persistent compilation cache, so they load it
    # instead of all compiling it at once.
    out = root / "killed"
    first = Run(train_command(data, out), root / "killed-1.log")
    wait_for(out / checkpoint.LAST / "1", first.process)
    # meanwhile a second `fsjax train` on the folder in use is refused by the lock
    with contextlib.redirect_stderr(io.StringIO()) as err:
        result["second_rc"] = main(["train", "--data", f"folder:{data}", "--out", str(out),
                                    *FLAGS, "--resume"])
    result["second_err"], result["first_pid"] = err.getvalue(), first.process.pid
    first.process.send_signal(signal.SIGKILL)
    result["first_rc"], result["steps_after_kill"] = first.wait(), steps(out)

    # 2. resumed, and killed by itself in the middle of writing checkpoint 3
    second = Run(train_command(data, out, "--resume"), root / "killed-2.log",
                 **{checkpoint.KILL_IN_SAVE_ENV: "3"})
    full_disk = start_full_disk(root / "disk", data)
    # meanwhile, in this process: the run whose loss becomes NaN
    result["nan_rc"] = train_here(train_args(data, root / "nan", "--lr", "1e30"), root / "nan.log")
    result["kill_in_save_rc"] = second.wait()
    result["steps_after_kill_in_save"] = steps(out)
    result["loadable_after_kill_in_save"] = checkpoint.load_for_inference(out)[2]["step"]

    # 3. resumed to the end (in this process, as the NaN run: the same compiled step)
    result["resumed_rc"] = train_here(train_args(data, out, "--resume"), root / "killed-3.log")
    result["full_disk_rc"] = full_disk.wait() if full_disk else None
    # 4. the uninterrupted reference (in this process too)
    result["reference_rc"] = train_here(train_args(data, root / "reference"), root / "reference.log")
    result["logs"] = {run.log.name: run.output for run in (first, second)}
    result["logs"].update({name: (root / name).read_text()
                           for name in ("nan.log", "killed-3.log", "reference.log")})
    return result


def test_reference_run_completes(runs):
    assert runs["reference_rc"] == 0, runs["logs"]["reference.log"][-3000:]
    summary = json.loads(runs["logs"]["reference.log"].strip().splitlines()[-1])
    assert summary["steps"] == STEPS


def test_second_train_on_a_folder_in_use_is_refused(runs):
    assert runs["second_rc"] == 2
    out = runs["root"] / "killed"
    assert runs["second_err"].strip() == (
        f"fsjax: error: {out}: output folder is in use by another fsjax train "
        f"(pid {runs['first_pid']}); wait for it to end or choose another --out")


def test_kill_during_training_keeps_the_saved_checkpoints(runs):
    assert runs["first_rc"] == -signal.SIGKILL
    kept = [s for s in runs["steps_after_kill"] if s.isdigit()]
    assert "1" in kept and str(STEPS) not in kept, runs["steps_after_kill"]


def test_kill_during_a_checkpoint_write_leaves_the_previous_one_loadable(runs):
    assert runs["kill_in_save_rc"] == -signal.SIGKILL, runs["logs"]["killed-2.log"][-3000:]
    left = runs["steps_after_kill_in_save"]
    assert "3" not in left and "3.orbax-checkpoint-tmp" in left and "2" in left, left
    assert runs["loadable_after_kill_in_save"] == 2


def test_resume_after_both_kills_equals_the_uninterrupted_run(runs):
    assert runs["resumed_rc"] == 0, runs["logs"]["killed-3.log"][-3000:]
    assert runs["reference_rc"] == 0
    out, reference = runs["root"] / "killed", runs["root"] / "reference"
    assert "3.orbax-checkpoint-tmp" not in steps(out)  # the unfinished write was replaced
    resumed, whole = full_state(out, STEPS), full_state(reference, STEPS)
    assert int(resumed["step"]) == int(whole["step"]) == STEPS
    leaves_a, tree_a = jax.tree_util.tree_flatten(resumed)
    leaves_b, tree_b = jax.tree_util.tree_flatten(whole)
    assert tree_a == tree_b
    for a, b in zip(leaves_a, leaves_b):
        np.testing.assert_allclose(a, b, atol=1e-6, rtol=0)
    # and the run really trained: the parameters moved from their initial values
    earlier = full_state(reference, STEPS - 2)  # kept: --keep is 3
    assert max(np.abs(a - b).max() for a, b in zip(jax.tree_util.tree_leaves(whole["params"]),
                                                   jax.tree_util.tree_leaves(earlier["params"]))) > 1e-4


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(runs):
    assert runs["nan_rc"] == 2
    log = runs["logs"]["nan.log"]
    errors = error_lines(log)
    assert "Traceback" not in log and len(errors) == 1
    out = runs["root"] / "nan"
    assert re.match(r"fsjax: error: step \d+: the (loss|gradient) became (nan|inf|-inf); "
                    r"training stopped, ", errors[0]), errors
    assert errors[0].endswith(f"the last good checkpoint in {out / checkpoint.LAST} is kept")
    failed_step = int(errors[0].split("step ")[1].split(":")[0])
    kept = [int(s) for s in steps(out) if s.isdigit()]
    assert kept and max(kept) == failed_step - 1
    _, variables, meta = checkpoint.load_for_inference(out)
    assert meta["step"] == failed_step - 1
    assert all(np.isfinite(leaf).all() for leaf in jax.tree_util.tree_leaves(variables))


def full_disk(runs) -> Path:
    if runs["full_disk_rc"] is None:
        pytest.skip("needs root and unshare to mount a private tmpfs")
    root = runs["root"] / "disk"
    if "MOUNT_FAILED" in (root / "unshare.log").read_text():
        pytest.skip("cannot mount a tmpfs here")
    return root


def test_full_output_disk_fails_before_training(runs):
    root = full_disk(runs)
    log = (root / "full.log").read_text()
    assert (root / "full.rc").read_text().strip() == "2"
    assert error_lines(log) == [f"fsjax: error: {root / 'full' / 'run'}: output folder is not "
                                f"writable (No space left on device)"]
    assert "fsjax train:" not in log  # nothing was loaded or trained


def test_disk_filling_up_during_training_keeps_the_earlier_checkpoint(runs):
    root = full_disk(runs)
    log = (root / "small.log").read_text()
    assert (root / "small.rc").read_text().strip() == "2", log[-3000:]
    errors = error_lines(log)
    assert len(errors) == 1 and "Traceback" not in log
    assert errors[0].startswith(f"fsjax: error: {root / 'small' / 'run' / checkpoint.LAST}: "
                                f"not enough free space for checkpoint 2")
    copy = root / "small-copy"
    assert steps(copy) == ["1"]
    assert checkpoint.load_for_inference(copy)[2]["step"] == 1


# --------------------------------------------------------------------------- fast faults

def test_unwritable_output_folder_fails_before_training(tmp_path, capsys):
    data = write_dataset(tmp_path / "data")
    blocker = tmp_path / "file.txt"
    blocker.write_text("a file, not a folder")
    outs = [blocker / "run"]
    if os.geteuid() != 0:  # root ignores permissions
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        outs.append(locked / "run")
    for out in outs:
        rc = main(["train", "--data", f"folder:{data}", "--out", str(out), *FLAGS])
        err = capsys.readouterr().err
        assert rc == 2 and err.strip().splitlines() == [
            f"fsjax: error: {out}: output folder is not writable "
            f"({'Not a directory' if out.parent == blocker else 'Permission denied'})"]


def test_freezing_a_backbone_that_was_never_loaded_is_refused(tmp_path, capsys):
    data = write_dataset(tmp_path / "data")
    rc = main(["train", "--data", f"folder:{data}", "--out", str(tmp_path / "run"), *FLAGS,
               "--freeze-backbone"])
    err = capsys.readouterr().err
    assert rc == 2 and err.strip().splitlines() == [
        "fsjax: error: train config: field 'freeze_backbone' keeps the backbone as loaded: give "
        "pretrained (a TFLite file) or init (a checkpoint), else it would stay random"]
    assert not (tmp_path / "run" / "last").exists()


def test_the_lock_names_the_holder_and_dies_with_it(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    with runlock.hold(out):
        rc = main(["train", "--data", f"folder:{tmp_path / 'none'}", "--out", str(out), *FLAGS])
        assert rc == 2
        assert capsys.readouterr().err.strip() == (
            f"fsjax: error: {out}: output folder is in use by another fsjax train "
            f"(pid {os.getpid()}); wait for it to end or choose another --out")
    # a holder killed with SIGKILL leaves no stale lock: the kernel drops it
    holder = subprocess.Popen([sys.executable, "-c",
                               "import sys, time; from fsjax import runlock; "
                               f"lock = runlock.acquire({str(out)!r}); print('held', flush=True); "
                               "time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(Exception, match=f"pid {holder.pid}"):
        runlock.acquire(out)
    holder.kill()
    holder.wait()
    runlock.acquire(out).release()


def copy_run(runs, tmp_path) -> Path:
    if runs["reference_rc"] != 0:
        pytest.fail("the reference run failed")
    copy = tmp_path / "run"
    shutil.copytree(runs["root"] / "reference", copy)
    return copy


def resume(capsys, runs, out, *extra):
    rc = main(["train", "--data", f"folder:{runs['data']}", "--out", str(out), *FLAGS,
               "--resume", *extra])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, error_lines(err)


@pytest.mark.parametrize("flags, differences", [
    (("--size", "64"), ["model field 'size': checkpoint 32, requested 64"]),
    (("--no-aux", "--no-pyramid"), ["model field 'aux': checkpoint True, requested False",
                                    "model field 'pyramid': checkpoint True, requested False"]),
    (("--lr", "0.001", "--batch-size", "4"),
     ["train field 'batch_size': checkpoint 2, requested 4",
      "train field 'learning_rate': checkpoint 0.0006, requested 0.001"]),
])
def test_resume_with_another_configuration_names_the_fields(runs, tmp_path, capsys, flags,
                                                            differences):
    out = runs["root"] / "reference"
    if runs["reference_rc"] != 0:
        pytest.fail("the reference run failed")
    rc, errors = resume(capsys, runs, out, *flags)
    assert rc == 2 and len(errors) == 1
    assert errors[0].startswith(f"fsjax: error: {out / checkpoint.LAST / str(STEPS)}: cannot "
                                f"resume, the checkpoint was made with another configuration: ")
    listed = errors[0].split("configuration: ")[1].split("; resume with")[0].split("; ")
    assert listed == differences


def test_corrupt_checkpoint_meta_fails_naming_the_folder(runs, tmp_path, capsys):
    out = copy_run(runs, tmp_path)
    (out / checkpoint.LAST / str(STEPS) / "meta" / "metadata").write_text("{not json")
    rc, errors = resume(capsys, runs, out)
    assert rc == 2 and len(errors) == 1
    assert errors[0].startswith(f"fsjax: error: {out / checkpoint.LAST / str(STEPS)}: cannot "
                                f"read checkpoint (")
    assert errors[0].endswith("delete that step folder to fall back to an earlier one")
    rc = main(["eval", "--checkpoint", str(out), "--data", f"folder:{runs['data']}"])
    assert rc == 2 and error_lines(capsys.readouterr().err)[0].startswith(
        f"fsjax: error: {out / checkpoint.LAST / str(STEPS)}: cannot read checkpoint")


def test_corrupt_checkpoint_arrays_fail_naming_the_folder(runs, tmp_path, capsys):
    out = copy_run(runs, tmp_path)
    step = out / checkpoint.LAST / str(STEPS)
    data_files = [p for p in (step / "state").rglob("*") if p.is_file() and p.parent.name == "d"]
    assert data_files
    for path in data_files:  # keep the size, destroy the content
        path.write_bytes(b"\0" * path.stat().st_size)
    rc = main(["eval", "--checkpoint", str(out), "--data", f"folder:{runs['data']}"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    errors = error_lines(err)
    assert len(errors) == 1 and errors[0].startswith(f"fsjax: error: {step}: cannot read checkpoint")


def test_unfinished_step_folders_are_never_resumed_from(tmp_path):
    folder = tmp_path / checkpoint.LAST
    (folder / "1.orbax-checkpoint-tmp").mkdir(parents=True)
    assert checkpoint.latest_step(folder) is None
    (folder / "2").mkdir()
    (folder / "3.orbax-checkpoint-tmp").mkdir()
    assert checkpoint.latest_step(folder) == 2


def test_write_failures_are_recognised_as_io_problems():
    tensorstore = ValueError("RESOURCE_EXHAUSTED: Error writing \"x\" in OCDBT database: Failed "
                             "to write 2 bytes to file 12: No space left on device "
                             "[os_error_code='28']")
    assert checkpoint._io_problem(tensorstore) == os.strerror(28)
    wrapped = RuntimeError("save failed")
    wrapped.__cause__ = PermissionError(13, "Permission denied")
    assert checkpoint._io_problem(wrapped) == "Permission denied"
    assert checkpoint._io_problem(KeyError("a bug, not I/O")) is None
