"""A campaign whose Dask workers are Slurm jobs, on a real single-node Slurm (tests/slurm.py):
``mpc-factory generate --cluster slurm``, one job cancelled with ``scancel`` mid-campaign;
a new job is submitted in its place, and the store equals a local run's."""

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
from tests.slurm import jobs, missing_programs, single_node_slurm

CAMPAIGN = dict(model="van_der_pol", n_scenarios=240, seed=3, horizon=400, chunk_size=4)
#: Dask waits this long for a lost worker to come back before it replaces its job (15 s
#: by default): short here, so the replacement comes well before the campaign ends.
LOST_WORKER_TIMEOUT = "2s"


@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    missing = missing_programs()
    if missing:
        pytest.skip(f"Slurm is not installed here (no {', '.join(missing)}): apt-get install slurm-wlm munge")
    with single_node_slurm(tmp_path_factory.mktemp("slurm")) as env:
        yield env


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

    started = sorted({int(m) for m in re.findall(r"dask-worker-(\d+)\.err", " ".join(os.listdir(logs)))})
    assert f"JOB {victim} ON" in (logs / f"dask-worker-{victim}.err").read_text()  # slurmstepd: CANCELLED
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


def test_the_job_script_follows_the_cluster_section():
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
