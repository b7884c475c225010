"""A real single-node Slurm for the tests: munged, slurmctld and slurmd of Debian's
``munge`` and ``slurm-wlm``, run as root in the foreground from a temporary directory
(their own key, config, state, spool, logs and ports), without cgroups
(``proctrack/linuxproc``, ``task/none``).  docs/operations.md gives the same recipe."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path

import psutil

from flows.prefect_server import free_port, stop_process_group

PROGRAMS = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "scancel", "sinfo")


def missing_programs() -> list[str]:
    return [program for program in PROGRAMS if shutil.which(program) is None]


def slurm_conf(root: Path, node: str, cpus: int, memory_mb: int) -> str:
    ctld_port, d_port = free_port(), free_port()
    return "\n".join(
        [
            "ClusterName=mpcfactory",
            f"SlurmctldHost={node}(127.0.0.1)",
            "SlurmUser=root",
            "SlurmdUser=root",
            f"SlurmctldPort={ctld_port}",
            f"SlurmdPort={d_port}",
            "AuthType=auth/munge",
            "CredType=cred/munge",
            f"AuthInfo=socket={root}/munge/munge.socket",
            # No cgroups: a container or CI runner seldom lets slurmd manage them.
            "ProctrackType=proctrack/linuxproc",
            "TaskPlugin=task/none",
            "SelectType=select/cons_tres",
            "SelectTypeParameters=CR_CPU",
            "SchedulerType=sched/backfill",
            "JobAcctGatherType=jobacct_gather/none",
            "AccountingStorageType=accounting_storage/none",
            "MpiDefault=none",
            "ReturnToService=2",
            f"StateSaveLocation={root}/state",
            f"SlurmdSpoolDir={root}/spool",
            f"SlurmctldPidFile={root}/slurmctld.pid",
            f"SlurmdPidFile={root}/slurmd.pid",
            f"SlurmctldLogFile={root}/log/slurmctld.log",
            f"SlurmdLogFile={root}/log/slurmd.log",
            f"NodeName={node} NodeAddr=127.0.0.1 CPUs={cpus} RealMemory={memory_mb} State=UNKNOWN",
            "PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP",
            "",
        ]
    )


def _daemon(argv: list[str], log: Path, env: dict) -> subprocess.Popen:
    with open(log, "wb") as out:
        return subprocess.Popen(argv, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


def _wait(what: str, ready, processes: list[subprocess.Popen], logs: list[Path], timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not ready():
        dead = [p.args[0] for p in processes if p.poll() is not None]
        if dead or time.monotonic() > deadline:
            tails = "\n".join(f"--- {log}\n{log.read_text()[-1500:]}" for log in logs if log.exists())
            raise RuntimeError(f"{what}: {'exited: ' + ', '.join(dead) if dead else 'timed out'}\n{tails}")
        time.sleep(0.2)


@contextmanager
def single_node_slurm(root: Path):
    """Slurm on this machine for the block; yields the environment its clients need
    (``SLURM_CONF``).  Jobs left at the end are cancelled before the daemons stop."""
    root = Path(root)
    for name in ("munge", "state", "spool", "log"):
        (root / name).mkdir(parents=True, exist_ok=True)
    (root / "munge").chmod(0o755)
    key = root / "munge" / "munge.key"
    key.write_bytes(os.urandom(1024))
    key.chmod(0o400)
    node = socket.gethostname()
    memory_mb = int(psutil.virtual_memory().total / 2**20 * 0.8)
    conf = root / "slurm.conf"
    conf.write_text(slurm_conf(root, node, os.cpu_count() or 1, memory_mb))
    env = {**os.environ, "SLURM_CONF": str(conf)}
    munge_socket = root / "munge" / "munge.socket"
    logs = [root / "munged.out", root / "log" / "slurmctld.log", root / "log" / "slurmd.log"]
    with ExitStack() as stack:
        munged = _daemon(
            [
                "munged",
                "--foreground",
                "--force",  # root, and a socket under /tmp
                f"--key-file={key}",
                f"--socket={munge_socket}",
                f"--pid-file={root}/munge/munged.pid",
                f"--log-file={root}/munge/munged.log",
                f"--seed-file={root}/munge/munged.seed",
            ],
            root / "munged.out",
            env,
        )
        stack.callback(stop_process_group, munged, signal.SIGTERM, 10)
        _wait("munged", munge_socket.exists, [munged], logs)
        ctld = _daemon(["slurmctld", "-D", "-i"], root / "slurmctld.out", env)
        stack.callback(stop_process_group, ctld, signal.SIGTERM, 20)
        slurmd = _daemon(["slurmd", "-D", "-N", node], root / "slurmd.out", env)
        stack.callback(stop_process_group, slurmd, signal.SIGTERM, 20)

        def idle() -> bool:
            states = subprocess.run(["sinfo", "-h", "-o", "%T"], env=env, capture_output=True, text=True)
            return states.returncode == 0 and states.stdout.strip() == "idle"

        _wait("slurm", idle, [munged, ctld, slurmd], [*logs, root / "slurmctld.out", root / "slurmd.out"])
        stack.callback(cancel_all, env)
        yield env


def jobs(env: dict) -> dict[str, str]:
    """Job id -> state (PENDING, RUNNING, ...) of the jobs Slurm knows now."""
    out = subprocess.run(["squeue", "-h", "-o", "%i %T"], env=env, capture_output=True, text=True, check=True)
    return dict(line.split() for line in out.stdout.splitlines() if line.strip())


def cancel_all(env: dict, timeout: float = 30.0) -> None:
    if subprocess.run(["scontrol", "ping"], env=env, capture_output=True).returncode != 0:
        return  # the controller was stopped (a test of that): no job can be left to cancel
    subprocess.run(["scancel", "--user", "root"], env=env, capture_output=True)
    deadline = time.monotonic() + timeout
    while jobs(env) and time.monotonic() < deadline:
        time.sleep(0.5)


def stop_controller(env: dict, timeout: float = 30.0) -> None:
    """Stop the slurmctld of ``single_node_slurm``'s ``env`` (munged and slurmd stay up)."""
    pid = int((Path(env["SLURM_CONF"]).parent / "slurmctld.pid").read_text())
    os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout
    while psutil.pid_exists(pid) and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
        if time.monotonic() > deadline:
            raise RuntimeError(f"slurmctld {pid} did not stop in {timeout} s")
        time.sleep(0.1)
