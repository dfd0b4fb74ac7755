"""The sweep's payload on every worker: a Dask worker plugin installs it once per worker process.

Registered at the start of a sweep, :class:`PayloadPlugin` writes the payload's files, unzips its
FMUs and writes its loop libraries (``bridge.sweep.runner.install``; the run code's imports
happen then too) on every worker, and on every worker that joins or restarts later (a worker
killed mid-task among them) before it gets a task. A task then names the payload by its digest
(``runner.run_installed``) instead of taking a scattered copy as an argument: a dependency costs
the scheduler and the worker about 0.5 ms of CPU per task (bench_sweep.py --task-cost; README).
Unregistered at the end of the sweep, which frees the payload's bytes on the scheduler and the
workers.
"""

from __future__ import annotations

from distributed import WorkerPlugin

from bridge.sweep.runner import Payload, install, uninstall


class PayloadPlugin(WorkerPlugin):
    """Installs ``payload`` in each worker process (``name``: by its digest, so that two sweeps
    of other payloads on one cluster keep theirs apart)."""

    def __init__(self, payload: Payload) -> None:
        self.payload = payload
        self.name = f"smc-sweep-payload-{payload.digest()}"

    def setup(self, worker) -> None:
        install(self.payload)

    def teardown(self, worker) -> None:
        uninstall(self.payload.digest())
