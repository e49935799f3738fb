r"""Several processes on one sweep: local worker processes, or a cluster launcher.

:func:`~quadjax.analysis.sweep.run_sweep` is written for any number of processes joined by
``jax.distributed``: process ``p`` of ``P`` computes its contiguous share of the
trajectories and the tables are gathered with CPU collectives (gloo), so every process
holds the whole table and process 0 writes it. Two ways to start them:

- ``quadjax sweep ... --processes N`` (:func:`launch_local`): the command starts ``N``
  copies of itself on this machine, each with ``cores / N`` CPU devices, joined through a
  coordinator on a free localhost port (the environment variables of :data:`ENV`).
- A cluster launcher, ``srun quadjax sweep ... --cluster``: every task calls
  ``jax.distributed.initialize()`` with no arguments, which reads SLURM's environment
  (coordinator, task count, task id). See the README for an ``sbatch`` example.

``--processes auto`` picks :data:`AUTO_PROCESSES`, the layout measured faster on a
2-core machine (``benchmarks/throughput.py``, the processes row).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time

import jax

from quadjax._base.validation import ValidationError

ENV = ("QUADJAX_COORDINATOR", "QUADJAX_NUM_PROCESSES", "QUADJAX_PROCESS_ID")
#: ``--processes auto``: one process with every core as a device (2 x 1 measured no faster
#: on this machine's two cores; see the README, Performance)
AUTO_PROCESSES = 1


def _use_cpu_collectives():
    jax.config.update("jax_cpu_collectives_implementation", "gloo")


def launched_locally() -> bool:
    """Whether :func:`launch_local` started this process (the variables of :data:`ENV`)."""
    return ENV[0] in os.environ


def initialize_from_env() -> bool:
    """Join the local group if this process was started by :func:`launch_local`; must run
    before JAX's first computation."""
    if not launched_locally():
        return False
    _use_cpu_collectives()
    jax.distributed.initialize(os.environ[ENV[0]], int(os.environ[ENV[1]]), int(os.environ[ENV[2]]))
    return True


def initialize_cluster():
    """Join a cluster launcher's group (SLURM and the others ``jax.distributed`` detects).
    Raises :class:`~quadjax._base.validation.ValidationError` (field ``cluster``) where no
    launcher's environment is found."""
    _use_cpu_collectives()
    try:
        jax.distributed.initialize()
    except (ValueError, RuntimeError) as e:
        raise ValidationError(f"no cluster launcher found ({e}); run under srun, "
                              "or use --processes N on one machine", "cluster") from None  # fmt: skip


def is_writer() -> bool:
    """Whether this process writes results and prints (process 0, or the only one)."""
    return jax.process_index() == 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def launch_local(argv: list[str], n: int, cores: int | None = None) -> int:
    """Run ``python -m quadjax ARGV`` as ``n`` processes joined by ``jax.distributed`` on
    this machine, each exposing ``cores // n`` CPU devices. Process 0 prints; the others'
    output is dropped unless they fail. Returns the first non-zero exit status, else 0."""
    cores = cores or os.cpu_count() or 1
    per = max(1, cores // n)
    base = dict(os.environ)
    flags = " ".join(f for f in base.get("XLA_FLAGS", "").split()
                     if "xla_force_host_platform_device_count" not in f)  # fmt: skip
    base["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={per}".strip()
    coordinator = f"localhost:{_free_port()}"
    procs, logs = [], []
    for pid in range(n):
        env = dict(base, **dict(zip(ENV, (coordinator, str(n), str(pid)), strict=True)))
        log = None if pid == 0 else tempfile.TemporaryFile()  # a worker's stderr, shown if it fails
        logs.append(log)
        procs.append(subprocess.Popen([sys.executable, "-m", "quadjax", *argv], env=env,
                                      stdout=subprocess.DEVNULL if pid else None, stderr=log))  # fmt: skip
    status = 0
    try:
        while any(p.poll() is None for p in procs):  # a failed worker stops the others
            failed = [p for p in procs if p.poll() not in (None, 0)]
            if failed:
                status = failed[0].returncode
                break
            time.sleep(0.05)
        status = status or next((p.returncode for p in procs if p.returncode), 0)
    except KeyboardInterrupt:
        status = 130
    for p, log in zip(procs, logs, strict=True):
        if p.poll() is None:
            p.kill()
            p.wait()
        if log is not None:
            if p.returncode not in (0, -9):
                log.seek(0)
                sys.stderr.write(log.read().decode(errors="replace"))
            log.close()
    return status
