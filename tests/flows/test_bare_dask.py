"""The bare-Dask recipe of docs/reliability.md, run as written (HOST = WORKER_HOST =
127.0.0.1, the scheduler on a free port): no process of it listens on a wildcard address
(0.0.0.0 or ::), where anyone who reaches the machine could send the workers code.
Before, the README's `dask worker tcp://HOST:8786` listened on every interface."""

import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil

from flows.prefect_server import free_port

DOCS = Path(__file__).resolve().parents[2] / "docs" / "reliability.md"
WILDCARDS = {"0.0.0.0", "::", ""}


def recipe() -> list[list[str]]:
    text = DOCS.read_text()
    block = re.search(r"<!-- bare-dask recipe.*?-->\s*```bash\n(.*?)```", text, re.S).group(1)
    return [shlex.split(line) for line in block.splitlines() if line.strip() and not line.startswith("#")]


def _listening(pids) -> list[tuple[int, str, int]]:
    found = []
    for pid in pids:
        try:
            connections = psutil.Process(pid).net_connections(kind="inet")
        except psutil.NoSuchProcess:
            continue
        found += [(pid, c.laddr.ip, c.laddr.port) for c in connections if c.status == psutil.CONN_LISTEN]
    return found


def test_the_bare_dask_recipe_listens_on_the_private_address_only():
    scheduler_argv, worker_argv = recipe()
    assert scheduler_argv[:2] == ["dask", "scheduler"] and worker_argv[:2] == ["dask", "worker"]
    port = str(free_port())
    bin_dir = Path(sys.executable).parent

    def concrete(argv):
        text = " ".join(argv).replace("WORKER_HOST", "127.0.0.1").replace("HOST", "127.0.0.1").replace("8786", port)
        text = text.replace("127.0.0.1:8787", "127.0.0.1:0")  # the dashboard port may be taken on a shared machine
        words = shlex.split(text)
        return [str(bin_dir / words[0]), *words[1:]]

    processes = [subprocess.Popen(concrete(scheduler_argv), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        time.sleep(1)
        processes.append(subprocess.Popen(concrete(worker_argv), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
        deadline = time.monotonic() + 120
        while True:  # the worker is up once it listens on more than its nanny's port
            pids = [p.pid for p in processes]
            pids += [c.pid for p in processes for c in psutil.Process(p.pid).children(recursive=True)]
            listening = _listening(pids)
            if len({pid for pid, _, _ in listening}) >= 3:  # scheduler, nanny, worker
                break
            assert time.monotonic() < deadline, f"the recipe's processes did not start: {listening}"
            assert all(p.poll() is None for p in processes), "a process of the recipe exited"
            time.sleep(0.5)
        time.sleep(2)  # the worker's dashboard starts last
        listening = _listening(pids)
        wild = [entry for entry in listening if entry[1] in WILDCARDS]
        assert not wild, f"listening on every interface: {wild}"
        assert all(ip == "127.0.0.1" for _, ip, _ in listening), listening
    finally:
        for process in reversed(processes):
            process.send_signal(signal.SIGTERM)
        for process in processes:
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
