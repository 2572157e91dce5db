"""``cdpr-gateway sweep`` on real Dask clusters: the CLI's own local cluster of
two worker processes, and an existing LocalCluster reached with
``--scheduler``. Every row is checked against ``cdpr-gateway evaluate --set``
for the same point, computed now (never stored numbers), so the test holds
whatever the detector's defaults are."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from gateway.cli import main
from gateway.sweep import parse_grid, plan_tasks, slowest_first

pytestmark = pytest.mark.slow  # real time against subprocesses and servers

BIN = Path(sys.executable).parent
TIMING_KEYS = {"wall_s"}  # the only key allowed to differ between sweep and evaluate


def sweep(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "cdpr-gateway"), "sweep", *args], capture_output=True,
                          text=True, timeout=timeout)


def evaluate_entry(recording: str, method: str, params: dict) -> dict:
    """evaluate's JSON entry for one point (the real command, in process)."""
    args = ["evaluate", recording, "--method", method, "--json", "-"]
    for name, value in params.items():
        args += ["--set", f"{name}={value}"]
    done = CliRunner().invoke(main, args, catch_exceptions=False)
    assert done.exit_code == 0, done.output
    return json.loads(done.output)["methods"][method]


def assert_rows_match_evaluate(doc: dict, method: str, expected_rows: int) -> None:
    assert doc["method"] == method and len(doc["results"]) == expected_rows
    for row in doc["results"]:
        entry = evaluate_entry(row["recording"], method, row["params"])
        for key in set(entry) | set(row):
            if key in TIMING_KEYS | {"recording", "params"}:
                continue
            assert row[key] == entry[key], (row["recording"], row["params"], key)
        assert set(row) - {"recording", "params"} == set(entry)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> list[Path]:
    folder = tmp_path_factory.mktemp("sweep")
    paths = []
    for scenario, seed in (("paper-04", 5), ("paper-09", 6)):
        out = folder / f"{scenario}.csv"
        subprocess.run([str(BIN / "cdpr-plc-mock"), "simulate", "--scenario", scenario,
                        "--hours", "0.05", "--seed", str(seed), "--out", str(out)],
                       check=True, capture_output=True, timeout=120)
        paths.append(out)
    return paths


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as running:
        yield running


def test_local_cluster_rows_equal_evaluate(recordings, tmp_path):
    unlabelled = tmp_path / "unlabelled.csv"  # no .log beside it: not scored
    shutil.copy(recordings[0], unlabelled)
    done = sweep(*map(str, recordings), str(unlabelled), "--method", "paper", "--workers", "2",
                 "--param", "M=3,5", "--param", "gamma=0.2,0.5", "--json", "-")
    assert done.returncode == 0, done.stderr
    assert "sweep" in done.stderr  # progress goes to stderr, stdout is pure JSON
    doc = json.loads(done.stdout)
    points = [{"M": m, "gamma": g} for m in (3, 5) for g in (0.2, 0.5)]
    assert [row["params"] for row in doc["results"]] == points * 3
    assert [row["recording"] for row in doc["results"]] == [
        str(p) for p in (*recordings, unlabelled) for _ in points]
    assert "tp_pct" in doc["results"][0] and "tp_pct" not in doc["results"][-1]
    assert_rows_match_evaluate(doc, "paper", 12)


def test_existing_scheduler_with_fixed_set(recordings, cluster, tmp_path):
    report = tmp_path / "sweep.json"
    done = sweep(*map(str, recordings), "--scheduler", cluster.scheduler_address,
                 "--param", "S=50,100", "--set", "refit_holdoff_s=20", "--points-per-task", "2",
                 "--json", str(report))
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()  # the table, when JSON goes to a file
    assert lines[0].split()[:4] == ["recording", "refit_holdoff_s", "S", "TP"]
    assert len(lines) == 2 + 4
    doc = json.loads(report.read_text())
    assert [row["params"] for row in doc["results"]] == [
        {"refit_holdoff_s": 20.0, "S": 50}, {"refit_holdoff_s": 20.0, "S": 100}] * 2
    assert_rows_match_evaluate(doc, "adaptive", 4)


def test_local_cluster_settings_reach_the_workers(monkeypatch):
    """The command's cluster settings are in force in its workers (a Dask
    upgrade renaming a key would otherwise silently bring back the slow
    defaults)."""
    from gateway.sweep import local_client

    # a cluster with Dask's defaults earlier in this process leaves the variable in
    # our environment, which the workers would inherit: the command never has one
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    with local_client(1) as client:
        [settings] = client.run(lambda: (
            __import__("os").environ.get("MALLOC_TRIM_THRESHOLD_"),
            __import__("os").environ.get("OMP_NUM_THREADS"),
            __import__("dask").config.get("distributed.worker.profile.enabled"),
        )).values()
        scheduler_saturation = client.run_on_scheduler(
            lambda dask_scheduler: dask_scheduler.WORKER_SATURATION)
    assert settings == (None, "1", False)
    assert scheduler_saturation == 1.0


def test_unreadable_recording_on_the_worker_names_the_file(cluster, tmp_path):
    broken = tmp_path / "broken.csv"
    broken.write_text("this is not a recording\n")
    done = sweep(str(broken), "--scheduler", cluster.scheduler_address, "--param", "M=5")
    assert done.returncode != 0
    assert "broken.csv" in done.stderr and "Traceback" not in done.stderr


def test_unreachable_scheduler_is_a_clear_error(recordings):
    done = sweep(str(recordings[0]), "--scheduler", "tcp://127.0.0.1:9", "--param", "M=5",
                 timeout=60)
    assert done.returncode != 0 and "cannot connect" in done.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--param", "Q=1,2"], "unknown detector parameter 'Q'; known: M, S, gamma"),
        (["--param", "M=3,x"], "M needs a int value, got 'x'"),
        (["--param", "M"], "expected NAME=V1,V2,..."),
        (["--param", "M=3,,5"], "empty value"),
        (["--param", "M=3,3"], "listed twice"),
        (["--param", "M=3", "--param", "M=5"], "already a grid axis"),
        (["--param", "M=3", "--set", "M=5"], "also fixed with --set"),
        (["--param", "gamma=0.5,1.5"], "gamma must be < 1"),
        # 1001 x 1001 points: refused from the axis lengths, before a list is built
        (["--param", "S=" + ",".join(map(str, range(1, 1002))),
          "--param", "fast_S=" + ",".join(map(str, range(1001)))], "more than 100000"),
        (["--param", "M=3", "--set", "nope=1"], "unknown detector parameter 'nope'"),
    ],
)
def test_bad_grid_is_refused_before_any_cluster(recordings, args, message):
    done = CliRunner().invoke(main, ["sweep", str(recordings[0]), *args])
    assert done.exit_code == 2 and message in done.output, done.output


def test_missing_recording_is_refused(tmp_path):
    done = CliRunner().invoke(main, ["sweep", str(tmp_path / "none.csv"), "--param", "M=5"])
    assert done.exit_code == 2 and "none.csv" in done.output


def test_grid_is_the_cartesian_product_and_tasks_cover_it():
    grid = parse_grid(["M=1,2,3", "gamma=0.5,0.9"], {"S": 50})
    assert grid == [{"S": 50, "M": m, "gamma": g} for m in (1, 2, 3) for g in (0.5, 0.9)]
    order = slowest_first(grid)
    assert order == [4, 5, 2, 3, 0, 1]  # largest M first, grid order among equal M
    for per_task in (1, 4, 100):
        tasks = plan_tasks(order, per_task)
        assert sorted(i for task in tasks for i in task) == list(range(len(grid)))
        assert len(tasks) == -(-len(grid) // per_task)  # as few tasks as the limit allows
        assert max(map(len, tasks)) - min(map(len, tasks)) <= 1  # of even sizes
    assert plan_tasks(order) == [[i] for i in order]  # default: one point per task
    assert plan_tasks(order, 2) == [[4, 3], [5, 0], [2, 1]]  # strides mix slow and fast
    assert slowest_first(parse_grid(["gamma=0.5,0.9"])) == [0, 1]  # no M axis: grid order


def test_worker_rereads_a_recording_that_changed(recordings, tmp_path):
    """A worker keeps its last recording for the next task on that file, but
    never serves it once the file (or its label log) was replaced."""
    from gateway.sweep import evaluate_points

    path = tmp_path / "rec.csv"
    for source in (*recordings, recordings[0]):
        shutil.copy(source, path.with_name("new.csv"))
        shutil.copy(source.with_suffix(".log"), path.with_name("new.log"))
        path.with_name("new.csv").replace(path)  # a new file under the same name
        path.with_name("new.log").replace(path.with_suffix(".log"))
        [row] = evaluate_points(str(path), "paper", [{"M": 5}])
        entry = evaluate_entry(str(path), "paper", {"M": 5})
        assert {k: v for k, v in row.scores.items() if k not in TIMING_KEYS} == {
            k: v for k, v in entry.items() if k not in TIMING_KEYS}


def test_method_choices_are_the_detector_methods():
    from gateway.detector import DEFAULT_METHOD, METHODS
    from gateway.sweep import sweep_command

    option = next(p for p in sweep_command.params if p.name == "method")
    assert tuple(option.type.choices) == METHODS and option.default == DEFAULT_METHOD
