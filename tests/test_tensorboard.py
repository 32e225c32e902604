"""TensorBoard event files and the diagnostics table of `aectl export`, read back and compared
with what the database holds.

The format is checked against a file TensorBoard's own writer made (tests/data/
tensorboard-writer.tfevents: tensorboard 2.21.0's EventFileWriter, events of known steps, wall
times and values), and, where the tensorboard package is installed, TensorBoard's EventAccumulator
reads what aectl writes.
"""

from __future__ import annotations

import io
import sqlite3
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from sqlalchemy import create_engine, select

from aectl import sweeps
from aectl.db import Diagnostic, Evaluation, Job, Result, make_engine, unpack
from aectl.reports import Selection, open_database
from aectl.reports.export import export
from aectl.reports.tensorboard import EVENT_FILE, export_tensorboard, run_directories
from aectl.reports.tfevents import (
    crc32c,
    decode_event,
    encode_event,
    masked_crc32c,
    read_event_file,
    read_records,
    write_record,
)
from test_cli import aectl

REFERENCE = Path(__file__).parent / "data" / "tensorboard-writer.tfevents"


def f32(value: float) -> float:
    return float(np.float32(value))


# -- the format ------------------------------------------------------------------------------------
def test_crc32c_is_the_castagnoli_checksum():
    assert crc32c(b"123456789") == 0xE3069283                     # the standard check value
    assert crc32c(b"") == 0
    assert crc32c(bytes(32)) == 0x8A9136AA                        # RFC 3720, 32 zero bytes
    assert masked_crc32c(b"") == 0xA282EAD8                       # mask of crc 0: the delta alone


def test_reads_the_file_tensorboards_writer_made():
    events = read_event_file(REFERENCE)
    assert events[0]["file_version"] == "brain.Event:2" and events[0]["scalars"] == []
    assert [(e["wall_time"], e["step"], e["scalars"]) for e in events[1:]] == [
        (1700000000.25, 0, [("evaluation/mean", 0.5), ("evaluation/std", 0.125)]),
        (1700000001.5, 5, [("evaluation/mean", 1.25)]),
        (1700000002.75, 300, [("diagnostics/q_loss", f32(3.0e-3)), ("diagnostics/elite_q", -1.5)]),
    ]


def test_writes_what_tensorboards_writer_writes_for_the_same_events():
    # TensorBoard leaves a zero step out (proto3 default); aectl writes it: the same message.
    reference = list(read_records(REFERENCE.open("rb")))
    written = encode_event(1700000001.5, 5, [("evaluation/mean", 1.25)])
    assert written == reference[2]
    assert decode_event(encode_event(1700000000.25, 0,
                                     [("evaluation/mean", 0.5), ("evaluation/std", 0.125)])) \
        == decode_event(reference[1])


def test_a_damaged_record_is_refused():
    buffer = io.BytesIO()
    write_record(buffer, encode_event(1.0, 7, [("a", 1.0)]))
    data = bytearray(buffer.getvalue())
    assert len(list(read_records(io.BytesIO(bytes(data))))) == 1
    data[20] ^= 0x01
    with pytest.raises(ValueError, match="data checksum"):
        list(read_records(io.BytesIO(bytes(data))))
    with pytest.raises(ValueError, match="truncated"):
        list(read_records(io.BytesIO(buffer.getvalue()[:-2])))


# -- a real database: a worker's runs with diagnostics -----------------------------------------------
PROTOCOL = """
[experiments.protocol]
train_steps = 50
eval_every = 10
diagnostics_every = {every}
"""
SWEEP = f"""
name = "tb"
runs = 2

[[experiments]]
label = "SAC"
agent = "sac"
env = "Bimodal"
[experiments.params]
eval_action = ["sample", "mean"]
{PROTOCOL.format(every=8)}
[[experiments]]
label = "DDPG (OU)"
agent = "ddpg"
env = "Bimodal"
{PROTOCOL.format(every=8)}
[[experiments]]
label = "NAF"
agent = "naf"
env = "Bimodal"
runs = 1
{PROTOCOL.format(every=0)}"""


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    from aectl import worker

    tmp_path = tmp_path_factory.mktemp("tensorboard")
    url = f"sqlite:///{tmp_path / 'tb.db'}"
    path = tmp_path / "tb.toml"
    path.write_text(SWEEP)
    sweeps.create_sweep(make_engine(url), sweeps.plan_sweep(sweeps.load_sweep(str(path))))
    worker.work_loop(worker.WorkerOptions(url=url, lease_s=60.0), worker.StopRequest(), worker.JobSlots(None),
                     worker.Tally(), lambda line: None)
    return tmp_path, url


def database_rows(url: str):
    engine = create_engine(url)
    with engine.connect() as conn:
        evaluations = conn.execute(select(Evaluation.job_id, Evaluation.step, Evaluation.mean,
                                          Evaluation.std)).all()
        diagnostics = conn.execute(select(Diagnostic.job_id, Diagnostic.step, Diagnostic.name,
                                          Diagnostic.value)).all()
        episodes = conn.execute(select(Result.job_id, Result.episode_returns, Result.episode_lengths)).all()
        jobs = conn.execute(select(Job.id, Job.config_id, Job.seed)).all()
    engine.dispose()
    return evaluations, diagnostics, episodes, jobs


def test_the_sweep_file_switches_diagnostics_per_experiment(finished):
    _, url = finished
    _, diagnostics, _, jobs = database_rows(url)
    assert len(jobs) == 7
    assert len({job_id for job_id, *_ in diagnostics}) == 6               # all but NAF's (switched off)


def test_tensorboard_export_holds_every_curve_point_episode_and_diagnostic(finished, tmp_path):
    _, url = finished
    engine = open_database(url)
    try:
        runs, values = export_tensorboard(engine, tmp_path / "tb")
        directories = run_directories(pd.read_csv(_tables(engine, tmp_path) / "runs.csv"))
    finally:
        engine.dispose()
    evaluations, diagnostics, episodes, jobs = database_rows(url)
    assert runs == len(jobs) == 7
    expected: dict[int, set] = {job_id: set() for job_id, *_ in jobs}
    for job_id, step, mean, std in evaluations:
        expected[job_id] |= {(step, "evaluation/mean", f32(mean)), (step, "evaluation/std", f32(std))}
    for job_id, step, name, value in diagnostics:
        expected[job_id].add((step, f"diagnostics/{name}", f32(value)))
    for job_id, returns, lengths in episodes:
        ends = np.cumsum(unpack(lengths, "i4"))
        expected[job_id] |= {(int(step), "training/episode_return", f32(value))
                             for step, value in zip(ends, unpack(returns, "f8"))}
    assert values == sum(len(points) for points in expected.values())
    files = sorted((tmp_path / "tb").rglob("*tfevents*"))
    assert len(files) == 7
    for job_id, directory in directories.items():
        events = read_event_file(tmp_path / "tb" / directory / EVENT_FILE)
        assert events[0]["file_version"] == "brain.Event:2"
        found = {(event["step"], tag, value) for event in events[1:] for tag, value in event["scalars"]}
        assert found == expected[job_id], directory
        steps = [event["step"] for event in events[1:]]
        walls = [event["wall_time"] for event in events[1:]]
        assert steps == sorted(set(steps)) and walls == sorted(walls)     # one event per step, in order


def _tables(engine, tmp_path) -> Path:
    export(engine, tmp_path / "tables")
    return tmp_path / "tables"


def test_run_directories_name_the_sweep_label_setting_and_seed(finished, tmp_path):
    _, url = finished
    engine = open_database(url)
    try:
        export_tensorboard(engine, tmp_path / "tb")
        export_tensorboard(engine, tmp_path / "tb")                   # again: replaced, not doubled
    finally:
        engine.dispose()
    found = sorted(str(path.parent.relative_to(tmp_path / "tb"))
                   for path in (tmp_path / "tb").rglob("*tfevents*"))
    assert found == ["tb/DDPG_OU/seed_0", "tb/DDPG_OU/seed_1", "tb/NAF/seed_0",
                     "tb/SAC/eval_action=mean/seed_0", "tb/SAC/eval_action=mean/seed_1",
                     "tb/SAC/eval_action=sample/seed_0", "tb/SAC/eval_action=sample/seed_1"]
    assert not list((tmp_path / "tb").rglob("*.partial"))


def test_the_diagnostics_table_round_trips(finished, tmp_path):
    _, url = finished
    engine = open_database(url)
    try:
        written = export(engine, tmp_path / "out", "parquet", Selection(labels=("SAC",)))
    finally:
        engine.dispose()
    table = pd.read_parquet(written["diagnostics"][0])
    assert list(table.columns) == ["job_id", "config_id", "seed", "step", "name", "value"]
    _, diagnostics, _, jobs = database_rows(url)
    runs = pd.read_parquet(written["runs"][0])
    sac_jobs = {job_id for job_id, *_ in runs[["job_id"]].itertuples(index=False)}
    assert sorted(map(tuple, table[["job_id", "step", "name", "value"]].itertuples(index=False))) == \
           sorted(row for row in diagnostics if row[0] in sac_jobs)
    assert set(table["name"]) == {"q_loss", "v_loss", "actor_loss", "q_mean", "entropy"}
    seeds = {job_id: (config_id, seed) for job_id, config_id, seed in jobs}
    assert all(seeds[row.job_id] == (row.config_id, row.seed) for row in table.itertuples())


def test_the_python_api_gives_the_diagnostics_with_each_runs_keys(finished):
    import aectl.api as ae

    _, url = finished
    frame = ae.diagnostics(url, label=["DDPG (OU)", "NAF"])
    _, diagnostics, _, _ = database_rows(url)
    ddpg_jobs = set(frame["job_id"])
    assert len(ddpg_jobs) == 2 and set(frame["label"]) == {"DDPG (OU)"}      # NAF recorded none
    assert set(frame["agent"]) == {"ddpg"} and set(frame["name"]) == {"q_loss", "actor_loss", "q_mean"}
    assert sorted(map(tuple, frame[["job_id", "step", "name", "value"]].itertuples(index=False))) == \
           sorted(row for row in diagnostics if row[0] in ddpg_jobs)


def test_a_database_from_before_the_diagnostics_table_is_upgraded_then_exports(finished, tmp_path):
    """Schema 1 had no diagnostics table: it is refused in one line until `aectl db upgrade` adds it."""
    from aectl import migrations
    from aectl.db import DatabaseError, make_engine

    _, url = finished
    old = tmp_path / "old.db"
    # Through SQLite's backup, not the file's bytes: the fixture's database is in WAL mode, and
    # what its open engine wrote may still be in the -wal file (then the copy had no tables).
    source, copy = sqlite3.connect(url.split(":///", 1)[1]), sqlite3.connect(old)
    source.backup(copy)
    source.close()
    copy.close()
    engine = create_engine(f"sqlite:///{old}")
    with engine.begin() as conn:
        conn.exec_driver_sql("DROP TABLE diagnostics")
        conn.exec_driver_sql("UPDATE schema_info SET value = '1' WHERE key = 'schema_version'")
    engine.dispose()
    with pytest.raises(DatabaseError, match="aectl db upgrade"):
        open_database(f"sqlite:///{old}")
    writer = make_engine(f"sqlite:///{old}")
    assert migrations.upgrade(writer).tables == ("diagnostics",)
    writer.dispose()
    engine = open_database(f"sqlite:///{old}")
    try:
        written = export(engine, tmp_path / "out")
        runs, _ = export_tensorboard(engine, tmp_path / "tb")
    finally:
        engine.dispose()
    assert written["diagnostics"][1] == 0 and runs == 7
    assert pd.read_csv(written["diagnostics"][0]).columns.tolist() == ["job_id", "config_id", "seed", "step",
                                                                       "name", "value"]


def test_tensorboard_reads_what_aectl_writes(finished, tmp_path):
    accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    _, url = finished
    engine = open_database(url)
    try:
        export_tensorboard(engine, tmp_path / "tb", Selection(labels=("DDPG (OU)",)))
    finally:
        engine.dispose()
    reader = accumulator.EventAccumulator(str(tmp_path / "tb" / "tb" / "DDPG_OU" / "seed_1"))
    reader.Reload()
    assert {"evaluation/mean", "diagnostics/q_loss",
            "diagnostics/actor_loss"} <= set(reader.Tags()["scalars"])
    assert [event.step for event in reader.Scalars("diagnostics/q_loss")] == [40, 48]


# -- the command line ------------------------------------------------------------------------------
def test_export_tensorboard_from_the_command_line(finished, tmp_path):
    _, url = finished
    done = aectl("export", "--tensorboard", str(tmp_path / "tb"), "--sweep", "tb", "--label", "NAF", db=url)
    assert done.returncode == 0, done.stderr
    assert "wrote 1 TensorBoard runs" in done.stderr
    assert f"tensorboard --logdir {tmp_path / 'tb'}" in done.stderr
    assert [p.name for p in (tmp_path / "tb" / "tb" / "NAF" / "seed_0").iterdir()] == [EVENT_FILE]
    both = aectl("export", str(tmp_path / "tables"), "--table", "diagnostics", "--tensorboard",
                 str(tmp_path / "tb2"),
                 db=url)
    assert both.returncode == 0, both.stderr
    assert (tmp_path / "tables" / "diagnostics.csv").exists() and (tmp_path / "tb2" / "tb").is_dir()


def test_export_without_a_destination_is_one_clear_error(finished, tmp_path):
    _, url = finished
    refused = aectl("export", db=url)
    assert refused.returncode == 2
    assert refused.stderr.strip() == ("aectl: error: give DIR for the tables, --tensorboard TBDIR for "
                                      "TensorBoard, or both")
    wrong = aectl("export", "--tensorboard", str(tmp_path / "tb"), "--sweep", "nope", db=url)
    assert wrong.returncode == 2
    assert "no sweep named 'nope'" in wrong.stderr and "Traceback" not in wrong.stderr
    assert not (tmp_path / "tb").exists()
