"""The driver's loggers: TensorBoard event files read back with an independent reader (the
TFRecord framing and tensorboardX's protobuf), ``metrics.csv`` against the metrics, the
progress lines, and a logger of one's own."""

import csv
import io
import math
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from helpers import TINY_PAPER, assert_same_result

import jaxplan
from jaxplan.training.loggers import (
    SCALARS,
    SPS_TAG,
    CSVLogger,
    ProgressDisplay,
    ProgressLogger,
    TensorBoardLogger,
    folder_loggers,
)

pytestmark = pytest.mark.xdist_group("checkpoint")  # TINY_PAPER's chunked programs, as test_checkpoint

SEEDS = 2
CHUNK = 2  # 6 rows: 3 chunks


def read_scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(step, value)] of every scalar in the event files of ``folder``."""
    from tensorboardX.proto import event_pb2

    out: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data, i = path.read_bytes(), 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i : i + 8])  # record: length, its crc, payload, its crc
            event = event_pb2.Event.FromString(data[i + 12 : i + 12 + n])
            i += 12 + n + 4
            for v in event.summary.value:
                out.setdefault(v.tag, []).append((event.step, v.simple_value))
    return out


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    """A tiny run with every logger: (result, logdir, csv path, progress text, chunks seen)."""
    root = tmp_path_factory.mktemp("logs")
    stream, seen = io.StringIO(), []
    loggers = [
        TensorBoardLogger(root / "tb", per_seed=None),
        CSVLogger(root / "metrics.csv"),
        ProgressLogger("tiny", stream),
        seen.append,  # any callable is a logger
    ]
    result = jaxplan.train(TINY_PAPER, SEEDS, chunk_rows=CHUNK, loggers=loggers)
    return result, root / "tb", root / "metrics.csv", stream.getvalue(), seen


def test_tensorboard_scalars_have_the_steps_and_values_of_the_metrics(logged):
    result, tb, _, _, _ = logged
    m = {k: np.asarray(v) for k, v in result.metrics._asdict().items()}
    steps = m["env_steps"][0].astype(int)
    assert sorted(p.name for p in tb.iterdir()) == ["mean", "seed_000", "seed_001"]
    for seed in range(SEEDS):
        scalars = read_scalars(tb / f"seed_{seed:03d}")
        assert set(scalars) == set(SCALARS)
        for tag, field in SCALARS.items():
            values = m[field][seed].astype(np.float32)
            want = [(int(s), float(v)) for s, v in zip(steps, values, strict=True) if math.isfinite(v)]
            assert scalars[tag] == want, tag  # float32 values, bit for bit
    mean = read_scalars(tb / "mean")
    assert set(mean) == {*SCALARS, SPS_TAG}
    for tag, field in SCALARS.items():
        x = m[field].astype(np.float64)
        want = [np.mean(col[np.isfinite(col)]) for col in x.T]
        got = dict(mean[tag])
        for s, w in zip(steps, want, strict=True):
            if math.isfinite(w):
                assert got[int(s)] == pytest.approx(w, rel=1e-6), (tag, s)
    assert "losses/td_loss" in mean and "charts/episodic_return" in mean and "charts/epsilon" in mean
    sps = mean[SPS_TAG]
    assert [s for s, _ in sps] == [int(steps[k]) for k in (1, 3, 5)] and all(v > 0 for _, v in sps)


def test_metrics_csv_holds_every_row_of_every_seed(logged):
    result, _, path, _, _ = logged
    with open(path) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == SEEDS * TINY_PAPER.num_rows
    m = result.metrics
    for r in rows:
        i, k = int(r["seed"]), int(r["row"])
        assert int(r["env_steps"]) == int(m.env_steps[i, k])
        assert float(r["loss"]) == float(m.loss[i, k])  # repr round-trips the float32 value
        assert r["greedy_optimal"] == str(int(m.greedy_optimal[i, k]))
        assert r["fresh_maps"] == ""  # nan on a fixed map is an empty cell


def test_progress_lines_and_custom_loggers_see_every_chunk(logged):
    _, _, _, text, seen = logged
    lines = text.strip().splitlines()
    assert [line.split(",")[0] for line in lines] == ["tiny: row 2/6", "tiny: row 4/6", "tiny: row 6/6"]
    assert all(re.search(r"env steps/s \| \d+:\d\d ETA (\d+:\d\d|\?) \| loss ", line) for line in lines), lines
    assert lines[-1].split(" | ")[1].endswith("ETA 0:00")  # the one duration format, clock's
    assert [c.rows_done for c in seen] == [2, 4, 6] and [c.row_start for c in seen] == [0, 2, 4]
    assert seen[-1].history.loss.shape == (SEEDS, 6) and seen[0].metrics.loss.shape == (SEEDS, 2)
    one = seen[0].select(slice(1, 2))
    assert one.seeds == 1 and np.array_equal(one.metrics.loss[0], seen[0].metrics.loss[1])


def test_folder_loggers_write_event_files_and_the_csv_of_their_lanes(logged, tmp_path):
    """``folder_loggers(folder, lanes)``: what every command builds for ``--logdir``, one cell's seeds."""
    _, _, _, _, seen = logged
    loggers = folder_loggers(tmp_path / "cell", lanes=slice(1, 2))
    for chunk in seen:
        for logger in loggers:
            logger(chunk)
    for logger in loggers:
        logger.close()
    assert sorted(p.name for p in (tmp_path / "cell").iterdir()) == ["mean", "metrics.csv", "seed_000"]
    with open(tmp_path / "cell" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    loss = seen[-1].history.loss[1]
    assert [r["seed"] for r in rows] == ["0"] * TINY_PAPER.num_rows
    assert [float(r["loss"]) for r in rows] == [float(x) for x in loss]


def test_progress_display_prints_named_lines_in_one_duration_format():
    stream = io.StringIO()
    display = ProgressDisplay("compare", stream, tty=False)
    display.say("3 programs", stamp=True)
    display.say("note")
    display.show("not final: only redrawn on a terminal")
    display.show(display.join("row 2/6", "", "loss 1"), final=True)
    want = ["compare: 0:00 | 3 programs", "compare: note", "compare: row 2/6 | loss 1"]
    assert stream.getvalue().splitlines() == want
    quiet = ProgressDisplay("x", stream, enabled=False)
    quiet.say("nothing")
    assert "nothing" not in stream.getvalue()


def test_loggers_do_not_change_the_result(logged):
    """Loggers only read: the same chunks without them give the same bits."""
    result, *_ = logged
    assert_same_result(result, jaxplan.train(TINY_PAPER, SEEDS, chunk_rows=CHUNK))
