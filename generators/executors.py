"""Executors: where and in what order a dataset's episodes (:class:`~generators.episode.Episode`)
are generated.

- :func:`generate_in_turn`: one after another in this process (a one-worker run), overlapping
  each episode's last frames with the next trial, and generating again the episodes a dead render
  server owed frames.
- :func:`run_local`: a process pool on this machine, each worker generating whole episodes
  (:func:`generate_episode`).
- :func:`run_ray`: Ray tasks, for generation that outgrows one machine.

How a process generates is an explicit :class:`ExecutionPlan` (its thread budget), handed to each
worker with its episodes; nothing is read from a global.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

from generators.episode import Episode, EpisodeJob, State


def cpu_count() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


@dataclass(frozen=True)
class ExecutionPlan:
    """How one process generates episodes.

    Parameters
    ----------
    threads : int
        The threads it may keep busy. With 2 or more, an episode's frames render in a server
        process of their own (:mod:`sim.remote`) beside its simulation, which then goes on to the
        next trial while the last frames render; with 1, everything runs in this process.
    """

    threads: int

    def __post_init__(self) -> None:
        if self.threads < 1:
            raise ValueError(f"an execution plan needs at least one thread, got {self.threads}")

    @property
    def render_server(self) -> bool:
        """Whether frames render in a server beside the trial."""
        return self.threads >= 2

    @classmethod
    def sharing(cls, workers: int) -> "ExecutionPlan":
        """The plan of each of `workers` processes sharing this machine's cores."""
        return cls(threads=max(1, cpu_count() // workers))


def limit_threads(threads: int) -> None:
    """Cap this process's library threads at `threads` (set in every worker, before its first render).

    llvmpipe's rasteriser and OpenCV's filters each start one thread per core by default, so N
    workers on N cores would run N x N threads. ``LP_NUM_THREADS`` and ``OPENCV_FOR_THREADS_NUM``
    set by the user win.
    """
    threads = max(1, int(threads))
    os.environ.setdefault("LP_NUM_THREADS", str(threads))  # read when the first GL context is made
    if "OPENCV_FOR_THREADS_NUM" not in os.environ:
        import cv2

        cv2.setNumThreads(threads)
        os.environ["OPENCV_FOR_THREADS_NUM"] = str(threads)  # for the render server, a fresh interpreter


def generate_episode(spec: dict, plan: dict, out: str, execution: ExecutionPlan) -> dict:
    """Generate one episode into ``out/episodes/<id>`` (atomically); return its index line.

    Runs in worker processes: takes and returns plain data only. If the render server dies during
    the episode, the episode is generated once more, with a new server; the arrays are the same
    (:func:`generate_in_turn` of this one episode).
    """
    (line,) = generate_in_turn([EpisodeJob(spec, plan, out)], execution)
    return line


def generate_in_turn(jobs: Iterable[EpisodeJob], execution: ExecutionPlan) -> Iterator[dict]:
    """Generate episodes one after another in this process, yielding their index lines; a
    one-worker run's loop.

    Where the frames render in a server (``execution.render_server``), an episode is committed
    after the next one's trial has run: that trial simulates while the server renders the last
    frames of the one before, so neither process waits for the other at an episode's end. Two
    episodes are so under way at a time: an error (or a kill) discards both, and a rerun generates
    both. If the server dies, the episodes whose frames it still owed are generated once more, one
    by one, with a new server; if it dies again then, the run fails.
    """
    from sim.remote import render_server

    jobs = [EpisodeJob(*job) for job in jobs]
    if execution.render_server and jobs and jobs[0].spec["image"]["modalities"]:
        render_server()  # started now, its interpreter starts while the first scene builds
    waiting: Episode | None = None  # trial run, its last frames rendering, committed after the next trial
    try:
        for job in [*jobs, None]:
            current = None if job is None else Episode(job, remote=execution.render_server)
            lines, lost, died = _step(current, waiting)
            waiting = current if current is not None and current.state is State.RENDERED else None
            yield from lines
            if lost:
                print(f"stise: episode(s) {', '.join(e.id for e in lost)}: {died}; generating them again",
                      file=sys.stderr)
                for episode in lost:
                    again = Episode(episode.job, remote=execution.render_server)
                    again.start()
                    yield again.commit()
    finally:
        if waiting is not None:
            waiting.discard()


def _step(current: Episode | None, waiting: Episode | None):
    """One turn of :func:`generate_in_turn`: start `current`'s trial, then commit `waiting`.

    Returns ``(lines, lost, died)``: the index lines of the episodes committed, in order; the
    episodes that lost frames to a dead render server (discarded, oldest first); and the
    :class:`~sim.remote.ServerDied` that says so (None if the server lived). `current` is left
    RENDERED where it still waits for its last frames (to be committed next turn), else DONE or
    DISCARDED. Any other error discards `current` and is raised.
    """
    from sim.remote import ServerDied

    lines, lost, died = [], [], None
    try:
        if current is not None:
            try:
                current.start()
            except ServerDied as e:
                lost, died = [current], e
        if waiting is not None:
            try:
                lines.append(waiting.commit())  # still commits if its frames were all in when the server died
            except ServerDied as e:
                lost, died = [waiting, *lost], e
        if current is not None and current.state is State.RENDERED:
            if died is not None:  # its trial ran, its frames died with the server
                current.discard()
                lost.append(current)
            elif not current.renders_on:
                lines.append(current.commit())
        elif current is not None and current.state is State.DONE:  # it was on disk already
            lines.append(current.line)
    except BaseException:
        if current is not None:
            current.discard()
        raise
    return lines, lost, died


def _start_worker(threads: int, parent: int) -> None:
    """A pool worker's initializer: :func:`limit_threads`, and a watch that ends the worker when
    its parent, process `parent`, is gone.

    A parent killed outright (``kill PID``, SIGKILL, the out-of-memory killer) runs no clean-up,
    and its pool's workers would otherwise go on, orphaned, holding their cores. What a worker
    leaves half-written is never listed (the parent commits each episode's index line), and the
    rerun generates it again.
    """
    import threading
    import time

    limit_threads(threads)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def run_local(jobs: list[EpisodeJob], workers: int) -> Iterator[dict]:
    """The index lines of `jobs` generated on this machine by `workers` processes, as they finish
    (in turn in this process for one worker)."""
    if workers == 1:
        yield from generate_in_turn(jobs, ExecutionPlan(threads=cpu_count()))
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    execution = ExecutionPlan.sharing(workers)
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                             initializer=_start_worker, initargs=(execution.threads, os.getpid())) as pool:
        futures = [pool.submit(generate_episode, *job, execution) for job in jobs]
        try:
            for fut in as_completed(futures):
                yield fut.result()
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


def _ray_episode(spec: dict, plan: dict, out: str) -> dict:
    limit_threads(1)  # a Ray task has one CPU
    return generate_episode(spec, plan, out, ExecutionPlan(threads=1))


def run_ray(jobs: list[EpisodeJob], workers: int, address: str | None = None) -> Iterator[dict]:
    """The index lines of `jobs` generated as Ray tasks of one CPU each, as they finish: on the
    cluster at `address`, else on a local Ray of `workers` CPUs started (and stopped) here."""
    import ray

    started = not ray.is_initialized()
    if started:
        env = {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        kwargs = {"address": address} if address else {"num_cpus": workers, "include_dashboard": False}
        ray.init(runtime_env={"env_vars": env}, log_to_driver=False, configure_logging=False, **kwargs)
    try:
        remote = ray.remote(num_cpus=1)(_ray_episode)
        pending = [remote.remote(*job) for job in jobs]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield ray.get(ready[0])
    finally:
        if started:
            ray.shutdown()
