"""A campaign whose Dask workers are Slurm jobs, on a real single-node Slurm (tests/slurm.py):
``mpc-factory generate --cluster slurm``, one job cancelled with ``scancel`` mid-campaign;
a new job is submitted in its place, and the store equals a local run's.  Slurm that
cannot take a job is refused before anything is created; jobs that cannot start stop the
run naming their state; the cluster speaks TLS only, on one address (issue 28)."""

import json
import os
import re
import subprocess
import time

import pytest
import yaml
from xarray.testing import assert_identical

from flows.prefect_server import PROGRAMS
from tests.flows.conftest import comparable
from tests.processes import written
from tests.slurm import jobs, missing_programs, single_node_slurm, stop_controller

CAMPAIGN = dict(model="van_der_pol", n_scenarios=240, seed=3, horizon=400, chunk_size=4)
#: Dask waits this long for a lost worker to come back before it replaces its job (15 s
#: by default): short here, so the replacement comes well before the campaign ends.
LOST_WORKER_TIMEOUT = "2s"


def _require_slurm_installed():
    missing = missing_programs()
    if missing:
        pytest.skip(f"Slurm is not installed here (no {', '.join(missing)}): apt-get install slurm-wlm munge")


@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    _require_slurm_installed()
    with single_node_slurm(tmp_path_factory.mktemp("slurm")) as env:
        yield env


@pytest.fixture
def slurm_here(slurm, monkeypatch):
    """The module's Slurm, for this process's own Slurm commands."""
    monkeypatch.setenv("SLURM_CONF", slurm["SLURM_CONF"])
    return slurm


def _local_reference(path) -> str:
    """The same campaign solved chunk by chunk in this process."""
    from optimal_control.campaign import CampaignSpec
    from storage.store import TrajectoryStore
    from tasks.solving import solve_chunk

    fields = {k: v for k, v in CAMPAIGN.items() if k != "chunk_size"}
    store = TrajectoryStore.create(str(path), CampaignSpec(**fields), chunk_size=CAMPAIGN["chunk_size"])
    for chunk in store.pending_chunks():
        solve_chunk(store.url, chunk)
    return store.url


def test_generate_on_slurm_jobs_survives_a_cancelled_job(slurm, prefect_server, tmp_path):
    store, logs = tmp_path / "slurm.zarr", tmp_path / "jobs"
    config = tmp_path / "campaign.yaml"
    cluster = dict(
        jobs=2,
        cores=1,
        memory="1GiB",
        walltime="00:20:00",
        partition="debug",
        scheduler_host="127.0.0.1",  # the jobs run on this machine
        log_directory=str(logs),
    )
    config.write_text(yaml.safe_dump({**CAMPAIGN, "store": str(store), "cluster": cluster}))
    env = {
        **slurm,
        "PREFECT_API_URL": prefect_server,
        "COLUMNS": "300",
        "DASK_DISTRIBUTED__DEPLOY__LOST_WORKER_TIMEOUT": LOST_WORKER_TIMEOUT,
    }
    env.pop("MPC_FACTORY_DASK_ADDRESS", None)
    log_path = tmp_path / "generate.log"
    with open(log_path, "w") as log:
        process = subprocess.Popen(
            [str(PROGRAMS / "mpc-factory"), "generate", "--config", str(config), "--cluster", "slurm"],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        deadline = time.monotonic() + 300
        while not (written(store) >= 12 and list(jobs(slurm).values()).count("RUNNING") == 2):
            assert process.poll() is None, log_path.read_text()[-3000:]
            assert time.monotonic() < deadline, log_path.read_text()[-3000:]
            time.sleep(0.1)
        before = set(jobs(slurm))
        victim = min(before, key=int)
        at_cancel = written(store)
        subprocess.run(["scancel", victim], env=slurm, check=True)
        replacement = None
        while replacement is None and process.poll() is None:
            replacement = min(set(jobs(slurm)) - before, key=int, default=None)
            time.sleep(0.1)
        at_replacement = written(store)
        process.wait(timeout=600)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, 9)
    output = log_path.read_text()
    assert process.returncode == 0, output[-3000:]
    assert at_cancel < CAMPAIGN["n_scenarios"], "the campaign ended before the job was cancelled"
    assert replacement is not None, "no job was submitted in place of the cancelled one before the run ended"

    started = sorted({int(m) for m in re.findall(r"mpc-factory-\w+-(\d+)\.err", " ".join(os.listdir(logs)))})
    (victim_log,) = logs.glob(f"mpc-factory-*-{victim}.err")
    assert f"JOB {victim} ON" in victim_log.read_text()  # slurmstepd: CANCELLED
    assert not jobs(slurm), "the run left jobs behind"

    reference = _local_reference(tmp_path / "local.zarr")
    assert_identical(comparable(store), comparable(reference))
    figures = {
        "jobs_started": started,
        "cancelled": int(victim),
        "written_at_cancel": at_cancel,
        "replacement": int(replacement),
        "written_when_replaced": at_replacement,
    }
    print(json.dumps(figures))
    (tmp_path / "figures.json").write_text(json.dumps(figures))


def test_the_job_script_follows_the_cluster_section(tmp_path):
    """Cores, memory, walltime, partition, account and extra directives reach sbatch; each
    job runs one single-threaded worker process per core."""
    from dask_jobqueue import SLURMCluster

    from flows.config import SlurmOptions
    from flows.slurm import cluster_kwargs

    options = SlurmOptions(
        jobs=3,
        cores=4,
        memory="8GiB",
        walltime="02:30:00",
        partition="short",
        account="lab42",
        job_directives=["--qos=normal"],
        worker_lifetime="140m",
        scheduler_host="127.0.0.1",
        certificate_directory=str(tmp_path),
    )
    with SLURMCluster(**cluster_kwargs(options)) as cluster:
        script = cluster.job_script()
    for line in (
        "#SBATCH -p short",
        "#SBATCH -A lab42",
        "#SBATCH --cpus-per-task=4",
        "#SBATCH -t 02:30:00",
        "#SBATCH --qos=normal",
    ):
        assert line in script, script
    for words in ("--nthreads 1", "--nworkers 4", "--memory-limit 2.00GiB", "--lifetime 140m"):
        assert words in script, script


def _slurm_config(store, **cluster) -> dict:
    fields = dict(model="van_der_pol", n_scenarios=8, seed=3, horizon=20, chunk_size=4, store=str(store))
    return {**fields, "cluster": {"jobs": 1, "cores": 1, "memory": "1GiB", "partition": "debug", **cluster}}


def test_a_stopped_slurm_controller_is_refused_in_one_line_before_anything_is_created(
    prefect_server, tmp_path, monkeypatch
):
    """Before: sbatch's error inside a traceback, three times, then 0/10 chunks until killed,
    a store created."""
    from flows.config import GenerateConfig
    from flows.generate import generate
    from flows.slurm import SlurmUnavailable, require_slurm

    _require_slurm_installed()
    with single_node_slurm(tmp_path / "slurm") as env:
        monkeypatch.setenv("SLURM_CONF", env["SLURM_CONF"])
        stop_controller(env)
        config = GenerateConfig(**_slurm_config(tmp_path / "c.zarr"))
        started = time.monotonic()
        with pytest.raises(SlurmUnavailable) as refused:
            require_slurm(config.cluster)
        print(f"refused in {time.monotonic() - started:.2f} s")
        message = str(refused.value)
        assert "\n" not in message and "controller does not answer" in message and "DOWN" in message, message
        with pytest.raises(SlurmUnavailable, match="controller does not answer"):
            generate(config)
        result = _cli_generate(tmp_path, _slurm_config(tmp_path / "c.zarr"))
        assert result.exit_code == 2 and result.output.strip() == message, result.output
    assert not list(tmp_path.glob("c.zarr*")), "the store (or its lease) was created"


def _cli_generate(tmp_path, fields: dict):
    from typer.testing import CliRunner

    from flows.cli import app

    path = tmp_path / "campaign.yaml"
    path.write_text(yaml.safe_dump(fields))
    return CliRunner().invoke(app, ["generate", "--config", str(path), "--cluster", "slurm"])


def test_a_partition_slurm_lacks_is_refused_naming_it(slurm_here, prefect_server, tmp_path):
    from flows.config import GenerateConfig
    from flows.generate import generate
    from flows.slurm import SlurmUnavailable

    config = GenerateConfig(**_slurm_config(tmp_path / "c.zarr", partition="gpu-nope"))
    with pytest.raises(SlurmUnavailable) as refused:
        generate(config)
    assert str(refused.value) == "cluster.partition: Slurm has no partition 'gpu-nope'; its partitions: debug"
    result = _cli_generate(tmp_path, _slurm_config(tmp_path / "c.zarr", partition="gpu-nope"))
    assert result.exit_code == 2 and result.output.strip() == str(refused.value), result.output
    assert not list(tmp_path.glob("c.zarr*"))


def test_the_start_timeout_is_bounded():
    from pydantic import ValidationError

    from flows.config import SlurmOptions

    for bad in (0, 9, 7 * 24 * 3600 + 1):
        with pytest.raises(ValidationError, match="start_timeout"):
            SlurmOptions(start_timeout=bad)


def test_jobs_that_cannot_start_stop_the_run_naming_their_state(slurm_here, prefect_server, tmp_path):
    """A job Slurm holds (here: not before an hour from now) never starts a worker: past
    start_timeout the run stops naming the job's state and reason, and leaves no job."""
    from flows.config import GenerateConfig
    from flows.generate import generate
    from flows.slurm import SlurmJobsDidNotStart

    config = GenerateConfig(
        **_slurm_config(
            tmp_path / "c.zarr",
            start_timeout=10,
            job_directives=["--begin=now+3600"],
            scheduler_host="127.0.0.1",
            log_directory=str(tmp_path / "jobs"),
        )
    )
    with pytest.raises(SlurmJobsDidNotStart) as stopped:
        generate(config)
    message = str(stopped.value)
    assert "within start_timeout = 10 s" in message and "PENDING (BeginTime)" in message, message
    assert not jobs(slurm_here), "the held job was left in the queue"


def _pid_and_parent() -> tuple[int, int]:
    return os.getpid(), os.getppid()


def _listening(process) -> set[str]:
    return {c.laddr.ip for c in process.net_connections(kind="inet") if c.status == "LISTEN"}


def test_the_cluster_speaks_tls_only_on_one_address(slurm_here, tmp_path):
    """The scheduler (in this process) listens on the address towards slurmctld, not on
    0.0.0.0 and [::]; a plain-TCP client without the run's certificate is refused; the
    run's own client computes on the job's worker, which listens on one address too."""
    import psutil
    from distributed import Client

    from flows.config import SlurmOptions
    from flows.slurm import slurm_cluster

    options = SlurmOptions(jobs=1, cores=1, memory="1GiB", partition="debug", log_directory=str(tmp_path / "jobs"))
    before = _listening(psutil.Process())
    with slurm_cluster(options) as address:
        assert address.startswith("tls://127.0.0.1:"), address  # slurmctld is 127.0.0.1 here
        with Client(address, timeout="10s") as client:  # the run's certificate (slurm_cluster's settings)
            assert client.submit(sum, [1, 2]).result(timeout=60) == 3
            # Each worker process and its nanny (its parent): both listen.
            worker_pids = [pid for pids in client.run(_pid_and_parent).values() for pid in pids]
        with pytest.raises((OSError, TimeoutError)):
            Client("tcp://" + address.removeprefix("tls://"), timeout="5s").close()
        here = _listening(psutil.Process()) - before
        workers = set().union(*(_listening(psutil.Process(pid)) for pid in worker_pids))
        keys = list((tmp_path / "jobs").glob(".mpc-factory-tls-*/key.pem"))
        assert len(keys) == 1 and keys[0].stat().st_mode & 0o777 == 0o600, keys
        assert keys[0].parent.stat().st_mode & 0o777 == 0o700
    assert not list((tmp_path / "jobs").glob(".mpc-factory-tls-*")), "the run's key was left behind"
    assert here and not here & {"0.0.0.0", "::"}, here
    assert workers and not workers & {"0.0.0.0", "::"}, workers
