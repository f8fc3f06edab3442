"""fsjax's TensorBoard event files are what tensorboardX writes for the same scalars, and read
back with TensorBoard's own message classes."""

import struct

import pytest

from conftest import require_module
from fsjax import event_file
from fsjax.train_log import TrainLog


def read_records(path):
    """Each record's data, its framing and both checksums verified."""
    data, records = path.read_bytes(), []
    while data:
        header, (length_crc,) = data[:8], struct.unpack("<I", data[8:12])
        (length,) = struct.unpack("<Q", header)
        assert length_crc == event_file.masked_crc(header)
        payload, (payload_crc,) = data[12:12 + length], struct.unpack("<I", data[12 + length:16 + length])
        assert payload_crc == event_file.masked_crc(payload), "payload checksum"
        records.append(payload)
        data = data[16 + length:]
    return records


def events(folder):
    event_pb2 = require_module("tensorboardX.proto.event_pb2")
    (path,) = folder.glob("events.out.tfevents.*")
    return [event_pb2.Event.FromString(r) for r in read_records(path)]


def test_crc32c_has_the_castagnoli_check_value():
    assert event_file.crc32c(b"123456789") == 0xE3069283
    assert event_file.crc32c(b"") == 0


SCALARS = [("train/loss", 0.6931, 1), ("train/lr", 6e-4, 1), ("train/loss", 0.25, 2),
           ("val/miou", 0.875, 300), ("train/loss", -1.5, 70000)]


def test_scalars_equal_what_tensorboardx_writes(tmp_path):
    tensorboardx = require_module("tensorboardX")
    ours = event_file.ScalarWriter(tmp_path / "ours")
    theirs = tensorboardx.SummaryWriter(str(tmp_path / "theirs"))
    for tag, value, step in SCALARS:
        ours.add_scalar(tag, value, step)
        theirs.add_scalar(tag, value, step)
    ours.close()
    theirs.close()
    got, expected = events(tmp_path / "ours"), events(tmp_path / "theirs")
    assert got[0].file_version == "brain.Event:2"
    assert [(e.summary.value[0].tag, e.step) for e in got[1:]] == [(t, s) for t, _, s in SCALARS]
    assert [e.summary.value[0].simple_value for e in got[1:]] == pytest.approx([v for _, v, _ in SCALARS])
    assert len(got) == len(expected)
    for mine, reference in zip(got, expected):
        assert mine.wall_time > 1e9
        mine.wall_time = reference.wall_time = 0.0
        assert mine.SerializeToString() == reference.SerializeToString()


def test_the_training_log_writes_each_step_and_validation(tmp_path):
    log = TrainLog(tmp_path, total_steps=2, start_step=0, batch_size=2, steps_per_epoch=2,
                   progress=False)

    def written():  # read while the log is open: TensorBoard follows a running training
        return [(e.summary.value[0].tag, e.step, e.summary.value[0].simple_value)
                for e in events(tmp_path / "tensorboard")[1:]]

    log.steps([(1, {"loss": 0.5, "lr": 1e-3, "grad_norm": 2.0}),
               (2, {"loss": 0.25, "lr": 1e-3, "grad_norm": 1.0})])
    steps = [("train/loss", 1, 0.5), ("train/lr", 1, pytest.approx(1e-3)),
             ("train/grad_norm", 1, 2.0), ("train/loss", 2, 0.25),
             ("train/lr", 2, pytest.approx(1e-3)), ("train/grad_norm", 2, 1.0)]
    assert written() == steps
    log.validation(1, {"miou": 0.75})
    assert written() == [*steps, ("val/miou", 1, 0.75)]
    log.close()
