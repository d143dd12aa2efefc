"""The dask.distributed side of a sweep: a LocalCluster or an existing scheduler, members as futures
(a run sweep: one task per member; a steady sweep: one task per chunk of members, :func:`plan.chains`)."""

from __future__ import annotations

import logging
import os
import signal
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..io.signals import deferred_interrupts, held_interrupts
from .member import MemberResult, run_member, solve_chain
from .plan import Member, SweepError, chains
from .store import (
    create_store,
    run_file,
    write_member,
)

if TYPE_CHECKING:
    from distributed import Client

#: Chunks of a steady sweep per worker: a few, so that the workers share the chunks out as they finish
#: (and the progress bar moves), each long enough that most members start from a neighbour's state.
CHUNKS_PER_WORKER = 4

#: Set in the environment a local cluster's worker processes inherit: ``import heapflow`` in such a
#: spawned process makes it ignore Ctrl-C (heapflow/__init__.py), which its parent handles by closing
#: the cluster in order (a terminal's Ctrl-C reaches the whole process group).
WORKER_ENV = "HEAPFLOW_SWEEP_WORKER"


def connect(workers: int | None, scheduler: str | None, n_members: int) -> tuple[Client, Any]:
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            return Client(scheduler, timeout="10s"), None
        except (OSError, ValueError, TypeError) as exc:
            raise SweepError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
    n = workers if workers is not None else max(1, min(os.cpu_count() or 1, n_members))
    os.environ[WORKER_ENV] = "1"  # the workers spawned now and any the nanny restarts later
    _fork_workers_that_ignore_ctrl_c()
    cluster: Any = None
    client: Any = None
    # Ctrl-C held while the cluster starts: a LocalCluster cut halfway is left to distributed's atexit
    # hook, which prints a traceback ("AssertionError: Status.init") as the process exits.  A start
    # that fails meanwhile ("Nanny failed to start": the terminal's Ctrl-C reached a starting worker
    # process too) is the interrupt's doing, and ends as one.
    with held_interrupts() as caught:
        try:
            cluster = _local_cluster(LocalCluster, n)
            client = Client(cluster)
        except BaseException:
            shut_down(client, cluster)
            if caught:
                raise KeyboardInterrupt from None
            raise
    if caught:
        shut_down(client, cluster)
        raise KeyboardInterrupt
    return client, cluster


def _fork_workers_that_ignore_ctrl_c() -> None:
    """Have the local cluster's worker processes forked from multiprocessing's fork server, started
    here with Ctrl-C ignored (SIG_IGN is inherited across exec and fork, and Python keeps an inherited
    SIG_IGN): a worker then ignores a terminal's Ctrl-C from its first instruction, which its parent
    handles (:func:`shut_down`).  Spawned afresh (dask's default), a worker took the Ctrl-C while it
    imported dask, before heapflow's import could ignore it, and printed a traceback (3 of 10 trials
    of a Ctrl-C to the group 1.5 to 2.1 s into a sweep).  The parent ignores Ctrl-C only while it
    starts the server (a few milliseconds, once a process); the server preloads heapflow and
    distributed, so the workers start faster too.  Where there is no fork server (Windows), workers
    are spawned as before."""
    import multiprocessing
    import threading

    if "forkserver" not in multiprocessing.get_all_start_methods():
        return
    from multiprocessing import forkserver

    import dask

    dask.config.set({"distributed.worker.multiprocessing-method": "forkserver"})
    multiprocessing.get_context("forkserver").set_forkserver_preload(["heapflow", "distributed"])
    if threading.current_thread() is not threading.main_thread():
        forkserver.ensure_running()
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        forkserver.ensure_running()
    finally:
        signal.signal(signal.SIGINT, previous)


def _local_cluster(local_cluster: Any, n: int) -> Any:
    return local_cluster(
        n_workers=n,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        # the scheduler serves its HTTP routes (health, metrics) even without a dashboard, on 8787 by
        # default, warning "Port 8787 is already in use" when another cluster has it: any free port
        scheduler_kwargs={"dashboard": False, "dashboard_address": ":0"},
        # the workers' own log stays quiet: a member's failure comes back with its future (as a failed
        # member, or KilledWorker), and at shutdown a worker's last heartbeat can find the scheduler
        # gone and log an ERROR with a traceback, which is noise, not a result (seen in CI)
        silence_logs=logging.CRITICAL,
    )


def shut_down(client: Any, cluster: Any, *, interrupted: bool = False) -> None:
    """Close the client, then the cluster (None: not there), with Ctrl-C held until both are closed.

    A close cut by Ctrl-C leaves the cluster to distributed's atexit hook, which waits up to 10 s for
    it (measured: exit 10.4 s after a Ctrl-C that came as the last member finished) and can print a
    traceback; held, the Ctrl-C is raised once both are closed.  ``interrupted``: the sweep stops
    now, so a local cluster's worker processes are killed first (:func:`_stop_workers`)."""
    quiet = logging.getLogger("distributed")
    level = quiet.level
    with deferred_interrupts():
        try:
            if interrupted and cluster is not None:
                # the scheduler (in this process) logs the killed workers' closed connections with a
                # traceback ("CommClosedError"): expected here, so not shown
                quiet.setLevel(logging.CRITICAL)
                _stop_workers(cluster)
            if client is not None:
                client.close()
        finally:
            try:
                if cluster is not None:
                    cluster.close()
            finally:
                quiet.setLevel(level)


def _stop_workers(cluster: Any) -> None:
    """SIGKILL the worker processes of our local cluster: the members they run are lost either way (a
    rerun runs them; what is finished is in the store already), and a worker busy in compiled code
    answers a close only when its member ends.  Measured, two workers busy: the cluster closed in
    4.0 s gracefully, in 0.01 s with its workers killed first."""
    for nanny in list(getattr(cluster, "workers", {}).values()):
        pid = getattr(nanny, "pid", None)
        if isinstance(pid, int) and pid > 0:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:  # gone already
                pass


def run_members(
    todo: list[Member],
    results: dict[int, MemberResult],
    store: Path | None,
    identity: dict[str, Any],
    *,
    workers: int | None,
    scheduler: str | None,
    progress: bool,
    snapshots: bool,
    already: int,
    total: int,
    steady: bool = False,
) -> None:
    from tqdm.auto import tqdm

    client, cluster = connect(workers, scheduler, len(todo))
    if store is not None:  # once the cluster is there: a sweep that cannot start leaves nothing behind
        try:
            create_store(store, identity)
        except BaseException:
            shut_down(client, cluster)
            raise
    bar = tqdm(
        total=total,
        initial=already,
        unit="member",
        desc="heapflow sweep",
        disable=None if progress else True,
        mininterval=0.5,
    )
    # Ctrl-C and SIGTERM are held from here until the cluster is closed, and looked at between the
    # members' results (every POLL_SECONDS): a KeyboardInterrupt raised anywhere inside distributed,
    # tqdm or a member's file write left tracebacks ("IOLoop is closed") or a close waiting on a lock
    with held_interrupts() as caught:
        try:
            futures: dict[Any, list[Member]] = {}
            if steady:
                workers_there = max(1, sum(client.nthreads().values()))
                for chunk in chains(todo, CHUNKS_PER_WORKER * workers_there):
                    texts = [(member.scene.to_toml(), member.scene.name) for member in chunk]
                    futures[client.submit(solve_chain, texts, pure=False)] = chunk
            else:
                for member in todo:
                    run_path = str(run_file(store, member)) if snapshots and store is not None else None
                    future = client.submit(run_member, member.scene.to_toml(), member.scene.name, run_path, pure=False)
                    futures[future] = [member]
            for future in _completed(futures, caught):
                chunk = futures[future]
                try:
                    found = future.result()
                    returned = found if steady else [found]
                except Exception as exc:  # the worker died, or the task could not run
                    returned = [MemberResult("failed", f"{type(exc).__name__}: {exc}")] * len(chunk)
                for member, result in zip(chunk, returned, strict=False):  # a chunk cut short: the rest pending
                    if result.status == "interrupted":
                        continue  # still pending: a rerun runs it
                    results[member.flat] = result
                    if store is not None:
                        write_member(store, member, result, steady)
                    bar.update(1)
                    if result.status == "failed" and not bar.disable:
                        bar.write(f"heapflow sweep: member {member.label()} failed: {result.message}")
        finally:
            bar.close()
            if caught and cluster is None:  # another's scheduler: what is left of ours is not run
                client.cancel(list(futures))
            shut_down(client, cluster, interrupted=bool(caught))
    if caught:
        raise KeyboardInterrupt


#: Seconds between two looks for a Ctrl-C while no member's result is ready.
POLL_SECONDS = 0.05


def _completed(futures: dict[Any, list[Member]], caught: list[int]) -> Any:
    """The futures as they complete (``distributed.as_completed``), until a held Ctrl-C or SIGTERM
    has come (``caught``): then the rest is left to the shutdown."""
    from distributed import as_completed

    ready = as_completed(futures)
    while not caught and not ready.is_empty():
        if ready.has_ready():
            yield from ready.next_batch(block=False)
        else:
            time.sleep(POLL_SECONDS)
