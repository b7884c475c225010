"""Dask workers as Slurm jobs: dask-jobqueue's SLURMCluster built from a config's
``cluster`` section (flows.config.SlurmOptions); docs/operations.md has the recipe.

Before anything is created, :func:`require_slurm` checks that Slurm can take a job (its
commands, slurmctld answering, the partition) and refuses in one line naming the cause.
The scheduler (in this process) and the workers speak Dask's TLS with a temporary
self-signed certificate made for the run (``Security.temporary()``), so only the run's
own jobs can connect, and listen on one address, never on every interface.  A run whose
jobs start no worker within ``start_timeout`` stops, naming their Slurm state.
"""

from __future__ import annotations

import contextlib
import os
import shlex
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator

import dask

from flows.config import SlurmOptions

CLUSTER_CLASS = "dask_jobqueue.SLURMCluster"

#: Seconds a Slurm query may take before the controller counts as not answering
#: (Slurm's own MessageTimeout is 10 s by default, and a client retries once).
QUERY_TIMEOUT = 30.0

#: Seconds between two looks at the scheduler while the first job's worker is awaited.
POLL_SECONDS = 1.0


class SlurmUnavailable(RuntimeError):
    """Slurm cannot take this run's jobs here: a command, dask-jobqueue, the controller or
    the partition is missing."""


class SlurmJobsDidNotStart(RuntimeError):
    """No job of the run started a worker within ``start_timeout``."""


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _query(argv: list[str]) -> subprocess.CompletedProcess:
    """A Slurm command's result; one that does not answer in time is the controller's fault."""
    try:
        return subprocess.run(argv, capture_output=True, text=True, timeout=QUERY_TIMEOUT)
    except subprocess.TimeoutExpired:
        raise SlurmUnavailable(
            f"cluster: slurm: `{' '.join(argv)}` did not answer in {QUERY_TIMEOUT:.0f} s (is slurmctld up?)"
        ) from None


def _require_programs() -> None:
    missing = [p for p in ("sbatch", "squeue", "scancel", "sinfo", "scontrol") if shutil.which(p) is None]
    if missing:
        raise SlurmUnavailable(
            f"cluster: slurm needs Slurm's {', '.join(missing)} on PATH (run on a login node of the cluster)"
        )
    for module, package in (("dask_jobqueue", "dask-jobqueue"), ("cryptography", "cryptography")):
        try:
            __import__(module)
        except ImportError:
            raise SlurmUnavailable(f"cluster: slurm needs {package} (pip install {package})") from None


def _require_controller() -> None:
    ping = _query(["scontrol", "ping"])
    said = _one_line(ping.stdout + " " + ping.stderr)
    if ping.returncode != 0 or "DOWN" in ping.stdout or "UP" not in ping.stdout:
        raise SlurmUnavailable(
            f"cluster: Slurm's controller does not answer (scontrol ping: {said or 'no output'}); "
            "start slurmctld or point SLURM_CONF at the cluster's slurm.conf"
        )


def partitions() -> dict[str, tuple[str, bool]]:
    """Slurm's partitions: name -> (availability, whether it is the default)."""
    listing = _query(["sinfo", "-h", "-o", "%P %a"])
    if listing.returncode != 0:
        raise SlurmUnavailable(f"cluster: sinfo failed: {_one_line(listing.stderr) or listing.returncode}")
    found: dict[str, tuple[str, bool]] = {}
    for line in listing.stdout.splitlines():
        if line.strip():
            name, available = line.split()[:2]
            found[name.rstrip("*")] = (available, name.endswith("*"))
    return found


def _require_partition(partition: str | None) -> None:
    known = partitions()
    names = ", ".join(sorted(known)) or "none"
    if partition is None:
        default = [name for name, (_, is_default) in known.items() if is_default]
        if not default:
            raise SlurmUnavailable(f"cluster.partition: Slurm has no default partition; name one of: {names}")
        partition = default[0]
    if partition not in known:
        raise SlurmUnavailable(f"cluster.partition: Slurm has no partition {partition!r}; its partitions: {names}")
    if known[partition][0] != "up":
        raise SlurmUnavailable(f"cluster.partition: partition {partition!r} is {known[partition][0]}, not up")


def require_slurm(options: SlurmOptions | None = None) -> None:
    """Refuse early, in one line, where Slurm cannot take this run's jobs: its commands or
    dask-jobqueue missing, and (given ``options``) slurmctld not answering or the
    partition missing or not up."""
    _require_programs()
    if options is not None:
        _require_controller()
        _require_partition(options.partition)


def controller_facing_address() -> str:
    """This machine's address on the route to slurmctld: the network the cluster's nodes
    share (a UDP socket's connect sends nothing; it only picks the route)."""
    config = _query(["scontrol", "show", "config"])
    settings = dict(
        (key.strip(), value.strip()) for key, _, value in (line.partition("=") for line in config.stdout.splitlines())
    )
    host = settings.get("SlurmctldHost[0]", "")
    host = host.partition("(")[2].rstrip(")") or host  # name(address)
    port = int(settings.get("SlurmctldPort", "6817").split("-")[0])
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.connect((socket.gethostbyname(host), port))
            return probe.getsockname()[0]
    except (OSError, UnicodeError):
        raise SlurmUnavailable(
            f"cluster.scheduler_host: cannot tell this machine's address towards slurmctld ({host!r}); "
            "set it to the address the jobs reach this machine on"
        ) from None


#: The job script's variable holding the node's address towards the scheduler.
WORKER_HOST_VARIABLE = "MPC_FACTORY_WORKER_HOST"


def _worker_host_line(python: str, scheduler_host: str) -> str:
    """The job script's line that sets WORKER_HOST_VARIABLE (a UDP connect sends nothing)."""
    probe = (
        "import socket; s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); "
        f"s.connect(({scheduler_host!r}, 9)); print(s.getsockname()[0])"
    )
    return f"{WORKER_HOST_VARIABLE}=$({shlex.quote(python)} -c {shlex.quote(probe)})"


def cluster_kwargs(options: SlurmOptions) -> dict:
    """SLURMCluster's arguments: ``cores`` single-threaded worker processes per job, TLS
    with a certificate made for the run, one listening address, a job name of this run."""
    worker_args = []
    if options.worker_lifetime:
        # Staggered so that the jobs of one run do not all leave at once.
        worker_args += ["--lifetime", options.worker_lifetime, "--lifetime-stagger", "2m"]
    scheduler = {"dashboard_address": "127.0.0.1:0"}  # the dashboard: this machine only
    prologue = []
    if options.scheduler_host or not options.interface:
        scheduler["host"] = options.scheduler_host or controller_facing_address()
    if not options.interface:
        # A worker given no host listens on every interface (its nanny does not): give it
        # the node's own address towards the scheduler, found when the job starts.
        prologue.append(_worker_host_line(options.python or sys.executable, scheduler["host"]))
        worker_args += ["--host", f"${WORKER_HOST_VARIABLE}"]
    worker_args += ["--dashboard-address", "127.0.0.1:0"]  # a worker's dashboard: its node only
    kwargs = {
        "cores": options.cores,
        "processes": options.cores,  # one thread per worker: IPOPT/MUMPS is not thread-safe
        "memory": options.memory,
        "walltime": options.walltime,
        "queue": options.partition,
        "account": options.account,
        "job_name": f"mpc-factory-{uuid.uuid4().hex[:8]}",  # finds this run's jobs in squeue
        "job_extra_directives": list(options.job_directives),
        "job_script_prologue": prologue,
        "worker_extra_args": worker_args,
        "scheduler_options": scheduler,
        "interface": options.interface,
        "log_directory": options.log_directory,
    }
    kwargs["security"], kwargs["shared_temp_directory"] = run_security(options)
    if options.python:
        kwargs["python"] = options.python
    return kwargs


def run_security(options: SlurmOptions):
    """The run's TLS: a self-signed key and certificate made now (``Security.temporary()``),
    held in memory for the scheduler and this process's clients; the workers' copy written
    (mode 0600) into a directory of the run's own (mode 0700) under
    ``certificate_directory``, which :func:`remove_credentials` deletes with the cluster.
    Returns (the Security, that directory)."""
    from distributed.security import Security

    made = Security.temporary()
    base = options.certificate_directory or options.log_directory or "."
    os.makedirs(base, exist_ok=True)  # the jobs' log directory may not exist yet
    directory = tempfile.mkdtemp(prefix=".mpc-factory-tls-", dir=base)
    files = {}
    for name, text in (
        ("ca.pem", made.tls_ca_file),
        ("cert.pem", made.tls_worker_cert),
        ("key.pem", made.tls_worker_key),
    ):
        files[name] = os.path.join(directory, name)
        with open(os.open(files[name], os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600), "w") as handle:
            handle.write(text)
    security = Security(
        require_encryption=True,
        tls_ca_file=files["ca.pem"],
        tls_worker_cert=files["cert.pem"],
        tls_worker_key=files["key.pem"],
        tls_scheduler_cert=made.tls_scheduler_cert,
        tls_scheduler_key=made.tls_scheduler_key,
        tls_client_cert=made.tls_client_cert,
        tls_client_key=made.tls_client_key,
    )
    return security, directory


def remove_credentials(kwargs: dict) -> None:
    """Delete the workers' copy of the run's key (:func:`cluster_kwargs`'s directory)."""
    shutil.rmtree(kwargs["shared_temp_directory"], ignore_errors=True)


def adapt_kwargs(options: SlurmOptions) -> dict:
    """Keep ``jobs`` jobs: one that ends is replaced (Dask's adaptive deployment)."""
    return {"minimum_jobs": options.jobs, "maximum_jobs": options.jobs}


def jobs_state(job_name: str) -> str:
    """What Slurm says of the jobs called ``job_name``, in words."""
    queue = subprocess.run(
        ["squeue", "-h", "-n", job_name, "-o", "%i %T %r"], capture_output=True, text=True, timeout=QUERY_TIMEOUT
    )
    if queue.returncode != 0:
        return f"squeue failed: {_one_line(queue.stderr)}"
    listed = [line.split(None, 2) for line in queue.stdout.splitlines() if line.strip()]
    if not listed:
        return "no job of the run is in Slurm's queue (sbatch refused them, or they ended: see the jobs' logs)"
    return "; ".join(
        f"job {job} {state}" + (f" ({reason})" if reason and reason != "None" else "") for job, state, reason in listed
    )


def wait_for_first_worker(client, options: SlurmOptions, job_name: str) -> None:
    """Block until a worker of the run's jobs reached the scheduler; past
    ``options.start_timeout`` raise :class:`SlurmJobsDidNotStart` naming the jobs' state."""
    deadline = time.monotonic() + options.start_timeout
    while not client.scheduler_info(n_workers=-1)["workers"]:
        if time.monotonic() > deadline:
            try:
                state = jobs_state(job_name)
            except subprocess.TimeoutExpired:
                state = f"squeue did not answer in {QUERY_TIMEOUT:.0f} s"
            raise SlurmJobsDidNotStart(
                f"cluster: no Slurm job of this run started a Dask worker within start_timeout = "
                f"{options.start_timeout} s: {state}"
            )
        time.sleep(POLL_SECONDS)


@contextlib.contextmanager
def slurm_cluster(options: SlurmOptions) -> Iterator[str]:
    """A SLURMCluster for the block, its jobs kept at ``options.jobs``, its first worker
    awaited; yields the scheduler's address."""
    require_slurm(options)
    from dask_jobqueue import SLURMCluster
    from distributed import Client

    kwargs = cluster_kwargs(options)
    try:
        with SLURMCluster(**kwargs) as cluster, dask.config.set(client_tls_settings(cluster.security)):
            cluster.adapt(**adapt_kwargs(options))
            with Client(cluster) as client:
                wait_for_first_worker(client, options, kwargs["job_name"])
            yield cluster.scheduler_address
    finally:
        remove_credentials(kwargs)


def client_tls_settings(security) -> dict:
    """Dask settings under which a client of this process given only the scheduler's
    address (a subflow's task runner) connects with the run's certificate."""
    return {
        "distributed.comm.tls.ca-file": security.tls_ca_file,
        "distributed.comm.tls.client.cert": security.tls_client_cert,
        "distributed.comm.tls.client.key": security.tls_client_key,
    }
