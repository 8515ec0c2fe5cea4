"""Batches on Dask distributed, with the real engine: a ``LocalCluster`` of 2 spawned worker
processes (the session fixture ``dask_client`` of conftest.py, started once, on first use).

Results identical to one process and in order, ``on_chunk`` once per chunk, the workers'
environment, programs compiled once per worker and reused, a worker killed mid-chunk
recovered, ``--scheduler`` on the command line, and :func:`sostiae_jax.cluster.connect`
failing within seconds, in one line, for addresses without a Dask scheduler. The cases are the
shape of test_runner.py (one compiled program serves every test).
"""

import importlib.util
import json
import os
import signal
import socket
import sys
import threading
import time
from concurrent.futures import Executor

import numpy as np
import pytest
from conftest import DASK_WORKER_ENV

import sostiae_jax as sj
from sostiae_jax.cli import main
from sostiae_jax.cluster import EXTRA, connect, describe_workers

needs_distributed = pytest.mark.skipif(
    importlib.util.find_spec("distributed") is None,
    reason="distributed is not installed: pip install 'sostiae-jax[dask]' (it is in the test "
    "extra, so CI must not skip this)",
)

SPECS = [("1/(s+1)^3", 1.0), ("1/(s+1)^3", 5.0), ("-1/(s+1)^3", 1.0), ("1/(s+1)^3", 10.0)]
CASES = [sj.make_case(plant, 2.5, po) for plant, po in SPECS]
OPTIONS = sj.TuneOptions(starts=4, chunk_size=2)
CHUNKS = [[0, 1], [2, 3]]


@pytest.fixture(scope="module")
def serial():
    return sj.tune_cases(CASES, OPTIONS)


@pytest.fixture
def executor(dask_client):
    return dask_client.get_executor(pure=False)


def assert_identical(batch, reference):
    assert [r.to_dict() for r in batch] == [r.to_dict() for r in reference]
    np.testing.assert_array_equal(batch.kp, reference.kp)
    assert [r.po for r in batch] == [c.po for c in CASES]  # in the order of the cases


def test_results_are_those_of_one_process_in_order_one_call_per_chunk(
    dask_client, executor, serial, capsys
):
    seen = []
    batch = sj.tune_cases(
        CASES,
        OPTIONS,
        executor=executor,
        progress=True,
        on_chunk=lambda indices, results: seen.append((list(indices), [r.po for r in results])),
    )
    assert sorted(seen) == [(chunk, [CASES[i].po for i in chunk]) for chunk in CHUNKS]
    assert "4/4" in capsys.readouterr().err
    assert_identical(batch, serial)
    assert batch[2].status == sj.Status.ZERO_GAINS  # a case that fails is a status in its row
    assert dask_client.status == "running"  # the client and its executor are still usable
    assert executor.submit(abs, -3).result() == 3


def test_tune_batch_takes_the_executor(executor):
    arguments = {"ts": 2.5, "po": [1.0, 5.0, 10.0, 3.0], "starts": 4, "chunk_size": 2}
    batch = sj.tune_batch("1/(s+1)^3", executor=executor, **arguments)
    local = sj.tune_batch("1/(s+1)^3", **arguments)
    assert [r.to_dict() for r in batch] == [r.to_dict() for r in local]


def test_the_environment_arrived_on_spawned_workers(dask_client):
    states = describe_workers(dask_client, names=tuple(DASK_WORKER_ENV))
    assert len(states) == 2
    for state in states.values():
        assert state["pid"] != os.getpid()
        assert {k: state["env"][k] for k in DASK_WORKER_ENV} == DASK_WORKER_ENV
        assert state["backend"] == "cpu"


def test_each_worker_compiles_once_and_reuses_its_programs(dask_client, executor):
    import distributed

    sj.tune_cases(CASES, OPTIONS, executor=executor)  # every worker that got a chunk compiled
    before = describe_workers(dask_client)
    with distributed.get_task_stream(client=dask_client) as stream:
        sj.tune_cases(CASES * 3, OPTIONS, executor=executor)  # 6 more chunks of the same shape
    after = describe_workers(dask_client)
    served: dict[str, int] = {}
    for task in stream.data:
        served[task["worker"]] = served.get(task["worker"], 0) + 1
    assert sum(served.values()) == 6 and max(served.values()) >= 3  # a worker served several
    programs = {address: after[address]["programs"] for address in served}
    assert all(n >= 1 for counts in programs.values() for n in counts.values())
    assert len({tuple(sorted(counts.items())) for counts in programs.values()}) == 1
    for address in served:
        assert after[address]["pid"] == before[address]["pid"]  # the same process throughout
        if any(before[address]["programs"].values()):  # it had compiled: nothing new since
            assert after[address]["programs"] == before[address]["programs"]


def _hold_first(marker, fn, *args):
    """Run in a worker: note the process; the first run of the chunk waits to be killed."""
    with open(marker, "a") as stream:
        stream.write(f"{os.getpid()}\n")
    with open(marker) as stream:
        first = len(stream.read().split()) == 1
    if first:
        time.sleep(120)
    return fn(*args)


class _HoldFirstChunk(Executor):
    """Any executor: here Dask's, whose first chunk waits (in :func:`_hold_first`)."""

    def __init__(self, executor, marker):
        self.executor, self.marker, self.held = executor, marker, False
        self._max_workers = 2

    def submit(self, fn, *args):
        if self.held:
            return self.executor.submit(fn, *args)
        self.held = True
        return self.executor.submit(_hold_first, self.marker, fn, *args)


def _wait_for_a_whole_cluster(client, gone, timeout=60.0):
    """Until the nanny has replaced the worker at ``gone`` (leave the session's cluster whole)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        workers = client.nthreads()
        if len(workers) == 2 and gone not in workers:
            return
        time.sleep(0.1)
    raise AssertionError(f"the cluster did not get 2 workers back within {timeout} s")


def test_a_worker_killed_mid_chunk_is_recovered(dask_client, executor, serial, tmp_path):
    marker = str(tmp_path / "held")
    killed: list[int] = []

    def kill_the_holder():
        end = time.monotonic() + 120
        while time.monotonic() < end and not killed:
            if os.path.exists(marker) and open(marker).read().strip():
                killed.append(int(open(marker).read().split()[0]))
                os.kill(killed[0], signal.SIGKILL)
            time.sleep(0.02)

    address_of = {state["pid"]: address for address, state in describe_workers(dask_client).items()}
    killer = threading.Thread(target=kill_the_holder, daemon=True)
    killer.start()
    seen = []
    try:
        batch = sj.tune_cases(
            CASES,
            OPTIONS,
            executor=_HoldFirstChunk(executor, marker),
            on_chunk=lambda indices, _: seen.append(sorted(indices)),
        )
    finally:
        killer.join(1.0)
        if killed:
            _wait_for_a_whole_cluster(dask_client, address_of[killed[0]])
    runs = [int(pid) for pid in open(marker).read().split()]
    assert killed and len(runs) == 2 and runs[0] == killed[0] != runs[1]  # rerun elsewhere
    assert sorted(seen) == CHUNKS  # every chunk once: none lost, none twice
    assert_identical(batch, serial)


def test_ctrl_c_cancels_the_chunks_on_the_cluster(dask_client, executor):
    from sostiae_jax import interrupt

    seen = []

    def stop_after_the_first(indices, results):
        seen.append(list(indices))
        interrupt.request()  # what Ctrl-C does

    with pytest.raises(interrupt.Interrupted):
        sj.tune_cases(CASES * 4, OPTIONS, executor=executor, on_chunk=stop_after_the_first)
    assert 1 <= len(seen) < 8
    end = time.monotonic() + 30
    while any(dask_client.processing().values()) and time.monotonic() < end:
        time.sleep(0.05)
    assert not any(dask_client.processing().values())  # the rest was cancelled
    assert executor.submit(abs, -1).result() == 1


# --- the command line -----------------------------------------------------------------------


def test_cli_scheduler_writes_the_rows_of_a_local_run_and_resumes(dask_client, tmp_path):
    cases = tmp_path / "cases.csv"
    cases.write_text("plant,ts,po\n" + "".join(f"{p},2.5,{po}\n" for p, po in SPECS * 2))
    flags = ["--starts", "4", "--chunk-size", "2", "--no-progress"]
    local, remote, resumed = (tmp_path / name for name in ("local.csv", "dask.csv", "res.csv"))
    address = dask_client.scheduler.address
    assert main(["tune-batch", str(cases), "-o", str(local), *flags]) == 0
    assert main(["tune-batch", str(cases), "-o", str(remote), "--scheduler", address, *flags]) == 0
    assert remote.read_text() == local.read_text()
    lines = local.read_text().splitlines(keepends=True)
    resumed.write_text("".join(lines[:3]))  # header and cases 0, 1: as if interrupted
    scheduler_file = tmp_path / "scheduler.json"
    scheduler_file.write_text(json.dumps({"address": address}))
    argv = ["tune-batch", str(cases), "-o", str(resumed), "--resume", *flags]
    assert main([*argv, "--scheduler", str(scheduler_file)]) == 0
    assert resumed.read_text() == local.read_text()


SWEEP = """
[grid]
ts = [2.5]
po = [1.0, 5.0, 10.0, 3.0]
[options]
starts = 4
chunk_size = 2
[[plant]]
name = "third order"
expr = "1/(s+1)^3"
structure = "PID"
"""


def test_cli_sweep_on_the_scheduler_writes_the_rows_of_a_local_run(dask_client, tmp_path):
    config = tmp_path / "sweep.toml"
    config.write_text(SWEEP)
    local, remote = tmp_path / "local.csv", tmp_path / "dask.csv"
    assert main(["sweep", str(config), "-o", str(local), "--no-progress"]) == 0
    address = dask_client.scheduler.address
    argv = ["sweep", str(config), "-o", str(remote), "--no-progress", "--scheduler", address]
    assert main(argv) == 0
    assert remote.read_text() == local.read_text() and len(local.read_text().splitlines()) == 5


def test_cli_scheduler_errors_are_one_line(tmp_path, capsys, monkeypatch):
    cases = tmp_path / "cases.csv"
    cases.write_text("plant,ts,po\n1/(s+1)^3,2.5,1\n")
    argv = ["tune-batch", str(cases), "--no-progress", "--scheduler"]
    assert main([*argv, str(tmp_path / "missing.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--scheduler" in err and "no such scheduler file" in err
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if it were not installed
    assert main([*argv, "tcp://127.0.0.1:8786"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--scheduler" in err and EXTRA in err


# --- connect: fails within seconds, in one line --------------------------------------------


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _server(reply: bytes):
    """A TCP server on a free port that is not Dask: it accepts, sends ``reply`` (maybe
    nothing) and keeps the connection open."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen()
    held = []

    def serve():
        while True:
            try:
                connection, _ = listener.accept()
            except OSError:
                return
            held.append(connection)
            if reply:
                connection.sendall(reply)

    threading.Thread(target=serve, daemon=True).start()
    return listener


@pytest.fixture
def silent_server():
    listener = _server(b"")
    yield f"tcp://127.0.0.1:{listener.getsockname()[1]}"
    listener.close()


@pytest.fixture
def http_server():
    listener = _server(b"HTTP/1.0 200 OK\r\nContent-Type: text/html\r\n\r\n<html></html>\r\n" * 4)
    yield f"tcp://127.0.0.1:{listener.getsockname()[1]}"
    listener.close()


def _bad_files(tmp_path):
    (tmp_path / "bad.json").write_text("not json")
    (tmp_path / "noaddr.json").write_text('{"id": "Scheduler-1"}')
    return {
        "missing": (str(tmp_path / "missing.json"), "no such scheduler file"),
        "not json": (str(tmp_path / "bad.json"), "not a Dask scheduler file (not JSON"),
        "no address": (str(tmp_path / "noaddr.json"), "no 'address'"),
        "folder": (str(tmp_path), "cannot read the scheduler file"),
        "nothing listening": (f"tcp://127.0.0.1:{_free_port()}", "no Dask scheduler there"),
        "not an address": ("tcp://localhost", "not an address like"),
    }


@pytest.mark.parametrize(
    "which",
    [
        "missing",
        "not json",
        "no address",
        "folder",
        pytest.param("nothing listening", marks=needs_distributed),
        pytest.param("not an address", marks=needs_distributed),
    ],
)
def test_connect_refuses_bad_addresses_at_once(which, tmp_path):
    address, fragment = _bad_files(tmp_path)[which]
    start = time.monotonic()
    with pytest.raises(ValueError, match="--scheduler ") as error:
        connect(address, timeout=2.0, name="--scheduler")
    assert fragment in str(error.value) and "\n" not in str(error.value)
    assert time.monotonic() - start < 1.5


@needs_distributed
@pytest.mark.parametrize("server", ["silent_server", "http_server"])
def test_connect_to_a_server_that_is_not_dask_fails_within_the_timeout(server, request):
    address = request.getfixturevalue(server)
    start = time.monotonic()
    with pytest.raises(ValueError, match="no Dask scheduler answered within 1 s") as error:
        connect(address, timeout=1.0)
    assert "\n" not in str(error.value)
    assert time.monotonic() - start < 4.0


def test_connect_without_distributed_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(ValueError, match=r"address: Dask is not installed; .*sostiae-jax\[dask\]"):
        connect("tcp://127.0.0.1:8786")


@pytest.mark.parametrize("timeout", [0, -1.0, float("nan"), "5", True])
def test_connect_bad_timeout(timeout):
    with pytest.raises(ValueError, match="timeout="):
        connect("tcp://127.0.0.1:8786", timeout=timeout)


def test_connect_by_address_or_scheduler_file(dask_client, tmp_path):
    address = dask_client.scheduler.address
    scheduler_file = tmp_path / "scheduler.json"
    scheduler_file.write_text(json.dumps({"address": address, "type": "Scheduler"}))
    host_port = address.removeprefix("tcp://")
    for spec in (address, str(scheduler_file), host_port):
        with connect(spec, timeout=5.0) as client:
            assert client.scheduler.address == address and len(client.nthreads()) == 2


def test_a_client_is_not_an_executor(dask_client):
    with pytest.raises(ValueError, match=r"executor: Client is not .* client.get_executor\(pure"):
        sj.tune_cases(CASES, OPTIONS, executor=dask_client)
