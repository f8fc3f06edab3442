"""The command line as a whole: every command's help, --version, the global flags after the
command, old flag spellings, and help texts built from the code's own registries."""

import argparse
from importlib import metadata

import pytest

from fsjax import cli, frames
from fsjax.data import spec
from fsjax.errors import FsjaxError
from fsjax.peers import PEER_NAMES


def _commands() -> dict[str, argparse.ArgumentParser]:
    parser = cli.build_parser()
    (subparsers,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(subparsers.choices)


def _help(argv, capsys) -> str:
    """The help ``argv`` prints, with argparse's line wrapping undone."""
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    assert exit_.value.code == 0, argv
    return " ".join(capsys.readouterr().out.split())


def test_every_command_help_exits_0_and_lists_its_flags(capsys):
    commands = _commands()
    assert {"info", "train", "eval", "infer", "bench", "export", "eval-nav", "ros2",
            "demo"} <= set(commands)
    assert all(name in _help(["--help"], capsys) for name in commands)
    for name, parser in commands.items():
        text = _help([name, "--help"], capsys)
        flags = [flag for action in parser._actions if action.help != argparse.SUPPRESS
                 for flag in action.option_strings]
        assert "--debug" in flags and "--kernels" in flags, name
        missing = [flag for flag in flags if flag not in text]
        assert not missing, f"fsjax {name} --help lacks {missing}"


def test_version_is_the_package_metadata(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"fsjax {metadata.version('fsjax')}"


def test_global_flags_work_after_the_command(tmp_path, monkeypatch, capsys):
    parser = cli.build_parser()
    assert parser.parse_args(["info", "--kernels", "xla"]).kernels == "xla"
    assert parser.parse_args(["--kernels", "fast", "info"]).kernels == "fast"
    assert parser.parse_args(["--debug", "info"]).debug is True
    assert parser.parse_args(["info"]).debug is False
    argv = ["eval", "--checkpoint", str(tmp_path / "none"), "--data", f"folder:{tmp_path}"]
    monkeypatch.setenv("FSJAX_KERNELS", "auto")  # restored after the test, whatever main sets
    assert cli.main(argv + ["--kernels", "xla"]) == 2  # bad input: one line, status 2
    assert "fsjax: error:" in capsys.readouterr().err
    import os
    assert os.environ["FSJAX_KERNELS"] == "xla"
    with pytest.raises(FsjaxError):  # --debug after the command: the traceback, not status 2
        cli.main(argv + ["--debug"])


def test_old_spellings_still_work_hidden_and_deprecated(capsys):
    parser = cli.build_parser()
    base = ["export", "--checkpoint", "c", "--format", "onnx", "--out", "o"]
    assert parser.parse_args(base).batch_size == 1
    assert parser.parse_args(base + ["--batch-size", "3"]).batch_size == 3
    assert parser.parse_args(base + ["--batch", "4"]).batch_size == 4
    assert "--batch is deprecated; use --batch-size" in capsys.readouterr().err
    bench = parser.parse_args(["bench", "--batch", "1", "2", "--train-batch", "5"])
    assert (bench.batch_size, bench.train_batch_size) == ([1, 2], 5)
    text = _help(["bench", "--help"], capsys)
    assert "--batch-size" in text and "--batch " not in text and "--train-batch " not in text


def test_help_lists_every_dataset_input_and_peer_from_the_registries(capsys):
    def squeezed(text):  # argparse wraps long words too
        return "".join(text.split())

    train = squeezed(_help(["train", "--help"], capsys))
    assert all(squeezed(scheme.usage) in train for scheme in spec.SCHEMES.values())
    infer = squeezed(_help(["infer", "--help"], capsys))
    assert all(squeezed(source.description) in infer for source in frames.SOURCES.values())
    bench = squeezed(_help(["bench", "--help"], capsys))
    assert all(name in bench for name in PEER_NAMES)
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["bench", "--peers", "torch-nonexistent"])
    assert "invalid choice" in capsys.readouterr().err


def test_lists_are_space_separated(capsys):
    args = cli.build_parser().parse_args(["eval-nav", "--methods", "polar", "vertical",
                                          "--points", "8", "16"])
    assert (args.methods, args.points) == (["polar", "vertical"], [8, 16])
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["eval-nav", "--points", "16,32"])
    assert "--points" in capsys.readouterr().err


def test_commands_run_with_the_tuned_collector(capsys):
    import gc

    from fsjax import collector

    before = gc.get_threshold()
    try:
        gc.set_threshold(700, 10, 10)  # the interpreter's defaults
        with pytest.raises(SystemExit):
            cli.main(["info", "--help"])
        assert gc.get_threshold() == collector.THRESHOLDS
    finally:
        gc.set_threshold(*before)
