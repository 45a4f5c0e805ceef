"""`aegis runs export|import`: finished runs carried from one store to a fresh one, and read there
as in the store they came from."""

from __future__ import annotations

import io
import json
import shutil

import pytest
from test_report import make_store

from aegis.cli import main
from aegis.errors import DataError
from aegis.tracking import archive as A


def _client(uri):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=uri)


def _jobs(client, experiment="repro"):
    """run name -> run, the FINISHED job runs of the experiment."""
    eid = client.get_experiment_by_name(experiment).experiment_id
    return {r.info.run_name: r for r in client.search_runs(
        [eid], "attributes.status = 'FINISHED' and tags.`aegis.kind` = 'job'", max_results=1000)}


def _same(metrics):
    return {k: repr(v) for k, v in metrics.items()}  # nan == nan


@pytest.fixture(scope="module", autouse=True)
def _no_download_bars():
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
        yield


@pytest.fixture(scope="module")
def carried(tmp_path_factory):
    """test_report's store, with a large artifact on one job, exported (artifacts up to 4 kB)
    and imported into a fresh store: (source uri, target uri, archive folder, that job's name)."""
    tmp = tmp_path_factory.mktemp("archive")
    source = f"sqlite:///{tmp / 'a.db'}"
    make_store(source, tmp / "artifacts")
    client = _client(source)
    first = next(iter(_jobs(client).values()))
    big = tmp / "checkpoint.pt"
    big.write_bytes(b"\0" * 5000)
    client.log_artifact(first.info.run_id, str(big))
    folder = tmp / "archive"
    out = A.export_runs(client, ["repro"], folder, source, max_artifact_bytes=4096)
    assert out.done and not out.skipped
    target = f"sqlite:///{tmp / 'b.db'}"
    from aegis.tracking.store import open_store

    done = A.import_runs(open_store(target), folder)
    assert len(done.done) == len(out.done) and not done.skipped
    return source, target, folder, first.info.run_name


def test_a_finished_job_comes_back_as_it_was(carried):
    source, target, _, _ = carried
    a, b = _client(source), _client(target)
    old, new = _jobs(a), _jobs(b)
    assert sorted(old) == sorted(new) and len(old) > 5
    for name, run in old.items():
        copy = new[name]
        assert copy.data.params == run.data.params
        assert _same(copy.data.metrics) == _same(run.data.metrics)
        assert (copy.info.start_time, copy.info.end_time) == (run.info.start_time, run.info.end_time)
        tags = {k: v for k, v in copy.data.tags.items() if k not in (A.ARCHIVED_FROM, "mlflow.parentRunId")}
        assert tags == {k: v for k, v in run.data.tags.items() if k != "mlflow.parentRunId"}
        assert copy.data.tags[A.ARCHIVED_FROM] == run.info.run_id
        for key in run.data.metrics:
            assert ([(m.step, m.timestamp, repr(m.value)) for m in b.get_metric_history(copy.info.run_id, key)]
                    == [(m.step, m.timestamp, repr(m.value)) for m in a.get_metric_history(run.info.run_id, key)])
        # each job's parent is its sweep's imported parent run
        parent = b.get_run(copy.data.tags["mlflow.parentRunId"])
        assert parent.data.tags["aegis.kind"] == "sweep"
        assert parent.data.tags["aegis.sweep"] == run.data.tags["aegis.sweep"]
        assert parent.data.tags[A.ARCHIVED_FROM] == run.data.tags["mlflow.parentRunId"]


def test_artifacts_come_back_but_the_large_ones_which_run_json_names(carried, tmp_path):
    source, target, folder, first = carried
    b = _client(target)
    copy = _jobs(b)[first]
    assert [f.path for f in b.list_artifacts(copy.info.run_id)] == ["eval.csv"]
    original = _client(source).download_artifacts(_jobs(_client(source))[first].info.run_id, "eval.csv", str(tmp_path))
    again = b.download_artifacts(copy.info.run_id, "eval.csv", str(tmp_path / "b"))
    assert open(again).read() == open(original).read()
    record = json.loads((folder / "repro" / copy.data.tags[A.ARCHIVED_FROM] / "run.json").read_text())
    assert record["left_out"] == ["checkpoint.pt"]


def test_the_report_from_the_imported_store_is_the_original_one(carried, tmp_path, monkeypatch):
    source, target, _, _ = carried
    texts = []
    for i, uri in enumerate((source, target)):
        monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
        (tmp_path / str(i)).mkdir()
        monkeypatch.chdir(tmp_path / str(i))
        monkeypatch.setattr("sys.stdout", io.StringIO())
        assert main(["report", "--experiment", "repro", "--resamples", "200", "--no-log"]) == 0
        texts.append((tmp_path / str(i) / "docs" / "reproduction" / "table4.csv").read_text())
    assert texts[0] == texts[1] and "SwimmerVel" in texts[0]


def test_importing_twice_adds_nothing_and_a_sweep_sees_the_jobs_done(carried):
    from aegis.tracking.runs import finished_jobs
    from aegis.tracking.store import open_store

    source, target, folder, _ = carried
    client = open_store(target)
    before = len(_jobs(client))
    again = A.import_runs(client, folder)
    assert not again.done and {why for _, why in again.skipped} == {"imported before"}
    assert len(_jobs(client)) == before
    eid = client.get_experiment_by_name("repro").experiment_id
    assert set(finished_jobs(client, eid)) == set(finished_jobs(_client(source), eid))


def test_a_config_already_finished_there_is_left_out(carried, tmp_path):
    from aegis.tracking.store import open_store

    source, _, folder, _ = carried
    client = open_store(f"sqlite:///{tmp_path / 'c.db'}")
    eid = client.create_experiment("repro")
    job = next(iter(_jobs(_client(source)).values()))
    mine = client.create_run(eid, tags={"aegis.kind": "job", "aegis.config_digest": job.data.tags["aegis.config_digest"]})
    client.set_terminated(mine.info.run_id, "FINISHED")
    out = A.import_runs(client, folder)
    skipped = [why for _, why in out.skipped]
    assert skipped == [f"a FINISHED run of config {job.data.tags['aegis.config_digest']} is there"]
    assert len(_jobs(client)) == len(_jobs(_client(source)))  # one FINISHED run per config


def test_an_import_that_fails_keeps_nothing(carried, tmp_path, monkeypatch):
    from mlflow.tracking import MlflowClient

    from aegis.tracking.store import open_store

    _, _, folder, _ = carried
    client = open_store(f"sqlite:///{tmp_path / 'd.db'}")
    calls = []

    def fail_third(self, run_id, local_dir, artifact_path=None):
        calls.append(run_id)
        if len(calls) == 3:
            raise OSError("disk full")
        return original(self, run_id, local_dir, artifact_path)

    original = MlflowClient.log_artifacts
    monkeypatch.setattr(MlflowClient, "log_artifacts", fail_third)
    with pytest.raises(DataError, match=r"import failed, nothing kept: disk full$"):
        A.import_runs(client, folder)
    eid = client.get_experiment_by_name("repro").experiment_id
    kept = client.search_runs([eid])
    assert calls[2] not in {r.info.run_id for r in kept} and len(kept) == 2 + 3  # 3 parents, 2 jobs
    assert all(r.info.status != "RUNNING" for r in kept)
    monkeypatch.setattr(MlflowClient, "log_artifacts", original)
    # Imported again, the rest comes in and nothing twice.
    A.import_runs(client, folder)
    assert len(_jobs(client)) == len(_jobs(_client(carried[0])))


def test_an_export_that_did_not_finish_is_named_and_redone(carried, tmp_path, monkeypatch, capsys):
    source, _, folder, _ = carried
    copy = tmp_path / "archive"
    shutil.copytree(folder, copy)
    torn = sorted((copy / "repro").iterdir())[-1]
    (torn / "run.json").unlink()
    with pytest.raises(DataError, match=rf"^{torn}: no run.json \(an export that did not finish: export it again\)$"):
        A.read_archive(copy)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'e.db'}")
    assert main(["runs", "import", str(copy)]) == 2
    assert capsys.readouterr().err == f"aegis runs: error: {torn}: no run.json (an export that did not finish: export it again)\n"
    assert not (tmp_path / "e.db").exists()  # nothing made before the folder was read
    # Exported again, only that run is written.
    monkeypatch.setenv("MLFLOW_TRACKING_URI", source)
    assert main(["runs", "export", str(copy), "--experiment", "repro"]) == 0
    assert capsys.readouterr().out.endswith(f"1 runs exported to {copy}, {len(list(folder.glob('*/*'))) - 1} already there\n")
    assert (torn / "run.json").is_file()


@pytest.mark.parametrize("argv, message", [
    (["runs", "import", "nowhere"], "no archive folder nowhere"),
    (["runs", "export", "out", "--experiment", "absent"], "no MLflow experiment 'absent'"),
    (["runs", "export", "out", "--experiment", "repro", "--max-artifact-mb", "0"],
     "--max-artifact-mb must be > 0, got 0.0"),
])
def test_bad_input_is_one_line(carried, tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", carried[0])
    monkeypatch.chdir(tmp_path)
    assert main(argv) != 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


def test_a_resumed_job_s_killed_attempt_travels_with_it_and_its_curve_is_whole(tmp_path):
    # A job killed after step 50 and resumed: the FINISHED run logs from its checkpoint on
    # (50, 75, 100), the KILLED attempt 25 and 50. Another config only ever got KILLED.
    from mlflow.entities import Metric

    from aegis.curves import build_curves, read_curve_runs
    from aegis.tracking.store import open_store

    source = f"sqlite:///{tmp_path / 'a.db'}"
    client = _client(source)
    eid = client.create_experiment("long", artifact_location=(tmp_path / "art").as_uri())
    parent = client.create_run(eid, run_name="sweep", tags={"aegis.kind": "sweep"}).info.run_id
    crr = "eval/crr/2.0"
    for start, digest, status, points in [(1, "d1", "KILLED", [(25, 0.1), (50, 0.2)]),
                                          (2, "d1", "FINISHED", [(50, 0.25), (75, 0.3), (100, 0.4)]),
                                          (3, "d2", "KILLED", [(25, 0.9)])]:
        seed = "0" if digest == "d1" else "1"
        rid = client.create_run(eid, run_name=f"HalfCheetahVel-a0.5-n8-s{seed}", start_time=start, tags={
            "aegis.kind": "job", "aegis.config_digest": digest, "mlflow.parentRunId": parent}).info.run_id
        client.log_batch(rid, metrics=[Metric(crr, v, start, step) for step, v in points])
        for k, v in {"task": "OfflineHalfCheetahVelocityGymnasium-v1", "alpha": "0.5", "seed": seed}.items():
            client.log_param(rid, k, v)
        client.set_terminated(rid, status)
    client.set_terminated(parent)
    folder = tmp_path / "archive"
    out = A.export_runs(client, ["long"], folder, source)
    statuses = sorted(json.loads((folder / "long" / d.rsplit("/", 1)[1] / "run.json").read_text())["status"]
                      for d in out.done)
    assert statuses == ["FINISHED", "FINISHED", "KILLED"]  # the parent, the job and its attempt, not d2
    target = f"sqlite:///{tmp_path / 'b.db'}"
    A.import_runs(open_store(target), folder)
    curve = {p.step: p.mean for p in build_curves(read_curve_runs("long", [crr], uri=target), ["eval/crr"]).points}
    assert curve == {25: 0.1, 50: 0.25, 75: 0.3, 100: 0.4}


def test_the_runs_a_job_trained_on_from_travel_with_it_and_its_curve_is_whole(tmp_path):
    # c (100 steps) trained on from b's step 50, and b from a's step 25; a was killed, b too,
    # and only c FINISHED. d was killed and nothing trained on from it.
    from mlflow.entities import Metric

    from aegis.curves import group_runs, read_curve_runs
    from aegis.tracking.store import open_store

    source = f"sqlite:///{tmp_path / 'a.db'}"
    client = _client(source)
    eid = client.create_experiment("long", artifact_location=(tmp_path / "art").as_uri())
    crr = "eval/crr/2.0"
    for start, digest, steps, status, came_from, points in [
            (1, "a", 30, "KILLED", None, [(25, 0.1)]),
            (2, "b", 60, "KILLED", "a@25", [(50, 0.2), (55, 9.0)]),
            (3, "c", 100, "FINISHED", "b@50", [(75, 0.3), (100, 0.4)]),
            (4, "d", 40, "KILLED", None, [(25, 0.9)])]:
        tags = {"aegis.kind": "job", "aegis.config_digest": digest,
                **({"aegis.continued_from": came_from} if came_from else {})}
        rid = client.create_run(eid, run_name="HalfCheetahVel-a0.5-n8-s0", start_time=start, tags=tags).info.run_id
        client.log_batch(rid, metrics=[Metric(crr, v, start, step) for step, v in points])
        for k, v in {"task": "OfflineHalfCheetahVelocityGymnasium-v1", "alpha": "0.5", "seed": "0",
                     "steps": str(steps)}.items():
            client.log_param(rid, k, v)
        client.set_terminated(rid, status)
    folder = tmp_path / "archive"
    out = A.export_runs(client, ["long"], folder, source)
    names = sorted(json.loads((folder / "long" / d.rsplit("/", 1)[1] / "run.json").read_text())["tags"]["aegis.config_digest"]
                   for d in out.done)
    assert names == ["a", "b", "c"]
    target = f"sqlite:///{tmp_path / 'b.db'}"
    A.import_runs(open_store(target), folder)
    [group], _ = group_runs(read_curve_runs("long", [crr], uri=target, finished_only=True))
    assert dict(group.runs[0].history[crr]) == {25: 0.1, 50: 0.2, 75: 0.3, 100: 0.4}


def test_exporting_an_imported_store_adds_only_its_new_runs(carried, tmp_path):
    # The session's workflow: import the committed folder, run more, export into that folder.
    from aegis.tracking.store import open_store

    _, _, folder, _ = carried
    shutil.copytree(folder, tmp_path / "archive")
    folder = tmp_path / "archive"
    uri = f"sqlite:///{tmp_path / 'c.db'}"
    client = open_store(uri)
    A.import_runs(client, folder)
    eid = client.get_experiment_by_name("repro").experiment_id
    new = client.create_run(eid, run_name="new-job", tags={"aegis.kind": "job", "aegis.config_digest": "new"})
    client.set_terminated(new.info.run_id, "FINISHED")
    before = sorted(p.name for p in (folder / "repro").iterdir())
    out = A.export_runs(client, ["repro"], folder, uri)
    assert out.done == [str(folder / "repro" / new.info.run_id)]
    assert {why for _, why in out.skipped} == {"imported from here"}
    assert sorted(p.name for p in (folder / "repro").iterdir()) == sorted(before + [new.info.run_id])


def test_a_parent_exported_while_its_launcher_ran_is_exported_again_and_never_imported_running(tmp_path):
    # A session ends mid-sweep: the export takes the RUNNING parent with the finished jobs.
    from mlflow.entities import Metric

    from aegis.tracking.store import open_store

    source = f"sqlite:///{tmp_path / 'a.db'}"
    client = _client(source)
    eid = client.create_experiment("long", artifact_location=(tmp_path / "art").as_uri())
    parent = client.create_run(eid, run_name="sweep", start_time=1000, tags={"aegis.kind": "sweep"}).info.run_id
    client.log_batch(parent, metrics=[Metric("sweep/done", 1.0, 5000, 0)])
    job = client.create_run(eid, run_name="HalfCheetahVel-a0.5-n8-s0", tags={
        "aegis.kind": "job", "aegis.config_digest": "d1", "mlflow.parentRunId": parent}).info.run_id
    client.set_terminated(job, "FINISHED")
    folder = tmp_path / "archive"
    A.export_runs(client, ["long"], folder, source)
    record = folder / "long" / parent / "run.json"
    assert json.loads(record.read_text())["status"] == "RUNNING"

    target = open_store(f"sqlite:///{tmp_path / 'b.db'}")
    A.import_runs(target, folder)
    A.import_runs(target, folder)  # a second import neither redoes nor duplicates it
    [copy] = target.search_runs([target.get_experiment_by_name("long").experiment_id],
                                "tags.`aegis.kind` = 'sweep'")
    assert copy.info.status == "KILLED" and copy.data.tags[A.ARCHIVED_WHILE_RUNNING] == "true"
    assert copy.info.end_time == 5000  # when it was last heard of, not when it was imported
    [child] = target.search_runs([copy.info.experiment_id], "tags.`aegis.kind` = 'job'")
    assert child.data.tags["mlflow.parentRunId"] == copy.info.run_id

    # Still running at the next export: written again. Ended by the one after: written as it
    # ended, and from then on left as it is.
    again = A.export_runs(client, ["long"], folder, source)
    assert str(folder / "long" / parent) in again.done
    client.set_terminated(parent, "FINISHED")
    A.export_runs(client, ["long"], folder, source)
    assert json.loads(record.read_text())["status"] == "FINISHED"
    last = A.export_runs(client, ["long"], folder, source)
    assert not last.done and {why for _, why in last.skipped} == {"already exported"}
    assert not [p for p in (folder / "long").iterdir() if p.name.startswith(".")]


def test_an_export_stopped_between_its_renames_leaves_no_dot_folder_once_redone(tmp_path, monkeypatch):
    # A RUNNING parent is exported again by each export; this one stops after moving the old
    # record aside and before putting the new one in place, and another was killed outright
    # while it wrote its staging folder.
    source = f"sqlite:///{tmp_path / 'a.db'}"
    client = _client(source)
    eid = client.create_experiment("long", artifact_location=(tmp_path / "art").as_uri())
    parent = client.create_run(eid, run_name="sweep", tags={"aegis.kind": "sweep"}).info.run_id
    job = client.create_run(eid, run_name="HalfCheetahVel-a0.5-n8-s0", tags={
        "aegis.kind": "job", "aegis.config_digest": "d1", "mlflow.parentRunId": parent}).info.run_id
    client.set_terminated(job, "FINISHED")
    folder = tmp_path / "archive"
    A.export_runs(client, ["long"], folder, source)

    replace, calls = A.os.replace, []

    def stop_at_the_second(src, dst):
        calls.append(dst)
        if len(calls) == 2:
            raise KeyboardInterrupt
        replace(src, dst)

    monkeypatch.setattr(A.os, "replace", stop_at_the_second)
    with pytest.raises(KeyboardInterrupt):
        A.export_runs(client, ["long"], folder, source)
    monkeypatch.setattr(A.os, "replace", replace)
    runs = folder / "long"
    [moved] = [p.name for p in runs.iterdir() if p.name.startswith(".")]
    assert moved.startswith(f".{parent}.old.") and not (runs / parent).exists()
    (runs / f".{parent}.killed").mkdir()
    (runs / f".{job}x.other").mkdir()  # another run's name, one character longer: not this one's

    A.export_runs(client, ["long"], folder, source)
    assert json.loads((runs / parent / "run.json").read_text())["status"] == "RUNNING"
    assert sorted(p.name for p in runs.iterdir() if p.name.startswith(".")) == [f".{job}x.other"]
