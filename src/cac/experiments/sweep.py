"""Run many training jobs: a local process pool by default, or a Ray cluster.

Each job is one ``cac train`` run in its own directory ``OUT/runs/SYSTEM/METHOD/seedS``; a
worker trains several seeds of one (system, method) in one process as one batch
(:func:`batches`, :func:`cac.algos.loop.train_seeds`). The sweep is resumable: a job whose
directory holds ``summary.json`` is skipped, one with a checkpoint continues from it. A failing
job is recorded with its error and does not stop the others (a batch in which one seed fails
goes on seed by seed). ``OUT/sweep.json`` lists every job with its status.

Progress is one bar over the env-steps of all jobs (:class:`SweepProgress`) with a status line
per job. Local workers report their env-steps after every update through a queue; the Ray
backend reports a job only when it finishes, so there the bar moves by whole budgets.
"""

from __future__ import annotations

import json
import os
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, BrokenExecutor, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, TextIO

from tqdm.auto import tqdm

from cac.algos.config import TrainConfig
from cac.algos.methods import METHODS, method_parts
from cac.io import write_json
from cac.rundir import RunLock, RunPaths, is_own_file, read_json
from cac.runs import set_aside_path

BACKENDS = ("local", "ray")
REPORT_SECONDS = 0.5
"""How often the sweep reads its workers' progress reports while it waits for results."""


@dataclass(frozen=True)
class Job:
    system: str
    method: str
    seed: int
    preset: str
    out: str
    overrides: dict[str, Any] = field(default_factory=dict)

    def config(self) -> TrainConfig:
        """The resolved config this job trains (validated: a bad key or value is an error)."""
        from cac.algos.presets import preset_config

        algo, method_overrides = method_parts(self.method)
        overrides = {**method_overrides, **self.overrides}
        return preset_config(algo, self.system, self.preset, self.seed, **overrides)


def job_dir(out: str | Path, system: str, method: str, seed: int) -> Path:
    """Where the sweep ``out`` keeps a job's run: ``OUT/runs/SYSTEM/METHOD/seedS``."""
    from cac.systems import system_name

    # A module:Class system's directory is its registry name, and a module:Class method's is
    # module.Class: free of the colon (not a file-name character everywhere, a host to rsync).
    return Path(out) / "runs" / system_name(system) / method.replace(":", ".") / f"seed{seed}"


def plan(
    systems: Sequence[str],
    methods: Sequence[str],
    seeds: Iterable[int],
    preset: str,
    out: str | Path,
    overrides: dict[str, Any] | None = None,
) -> list[Job]:
    """Every (system, method, seed) job, with clear errors for unknown names."""
    from cac.algos.presets import PRESETS
    from cac.algos.registry import algorithm_class
    from cac.systems import check_system

    unknown = [m for m in methods if m not in METHODS and ":" not in m]
    if unknown:
        raise ValueError(
            f"unknown method {unknown[0]!r}; choose from: {', '.join(METHODS)}, or name your "
            "own algorithm class as module:Class"
        )
    for method in methods:
        if ":" in method:
            algorithm_class(method)  # imports it here, with a clear error, before any job
    for system in systems:
        check_system(system)
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from: {', '.join(PRESETS)}")
    jobs = [
        Job(system, method, seed, preset, str(job_dir(out, system, method, seed)), overrides or {})
        for system in systems
        for method in methods
        for seed in seeds
    ]
    seen: set[str] = set()
    for job in jobs:
        if job.out in seen:
            raise ValueError(
                f"two jobs would train into {job.out}: a system, method or seed is named twice"
            )
        seen.add(job.out)
        job.config()  # every config is valid before any job starts
    return jobs


def config_changes(job: Job, run: RunPaths) -> list[str]:
    """How the config of the run in ``run`` differs from the one ``job`` trains, in the fields
    its method reads (:meth:`cac.algos.base.Algorithm.config_changes`); empty if it is the
    job's run."""
    from cac.algos.registry import algorithm_class

    wanted = job.config()
    return algorithm_class(wanted.algo).config_changes(read_json(run.config), wanted)


def check_existing(jobs: Sequence[Job], force: bool = False) -> list[str]:
    """Make sure no job reports a result of another config than the one it asks for.

    A job whose directory holds a run (finished or not) of a different config is an error
    naming the differing fields; with ``force`` that directory is moved aside, to
    ``DIR.replaced-K``, and the job trains afresh; none is moved while another process writes
    one of them. Returns the directories moved aside.
    """
    stale = []
    for job in jobs:
        run = RunPaths.of(job.out)
        if not run.config.is_file():
            continue
        changes = config_changes(job, run)
        if changes:
            stale.append((job, changes))
    if stale and not force:
        job, changes = stale[0]
        raise ValueError(
            f"{len(stale)} job(s) would report a run of another config, e.g. {job.out} "
            f"({'; '.join(changes[:4])}{'; …' if len(changes) > 4 else ''}); use another --out, "
            "or pass --force to move those runs aside and train them again"
        )
    # Each run's lock is taken before any is moved: a run another process is writing is
    # refused (that writer would go on in a directory recreated under the old name).
    locks: list[RunLock] = []
    try:
        for job, _ in stale:
            locks.append(RunLock(job.out).acquire())
        moved = []
        for job, _ in stale:
            target = str(set_aside_path(job.out))
            os.replace(job.out, target)
            moved.append(target)
    finally:
        for lock in locks:
            lock.release()
    return moved


def reuse_finished(jobs: Sequence[Job], source: str | Path) -> dict[str, str]:
    """Copy into each job that has no run yet the finished run of the same (system, method,
    seed) of the sweep ``source`` (:func:`job_dir`) where that run's config is the job's (in
    the fields the method reads, :func:`config_changes`): a study's preset rows taken from a
    benchmark that trained them, by the command itself. A run of another config, or
    unfinished, is not copied. Returns the copies made, each job's directory mapped to the
    run it was copied from.
    """
    import shutil

    source = Path(source)
    if not (source / "runs").is_dir():
        raise FileNotFoundError(f"{source} holds no sweep (no {source / 'runs'})")
    copied = {}
    for job in jobs:
        target, place = Path(job.out), (job.system, job.method, job.seed)
        if len(target.parents) < 4 or job_dir(target.parents[3], *place) != target:
            raise ValueError(
                f"{target} is not a sweep's job directory OUT/runs/SYSTEM/METHOD/seedS"
            )
        run = RunPaths.of(job_dir(source, *place))
        if target.exists() or not run.summary.is_file() or config_changes(job, run):
            continue
        partial = target.with_name(f".{target.name}.reuse.tmp")
        shutil.rmtree(partial, ignore_errors=True)
        try:
            shutil.copytree(
                run.root, partial, ignore=lambda _, names: [n for n in names if is_own_file(n)]
            )
            os.replace(partial, target)  # a run appears whole or not at all
        except BaseException:
            shutil.rmtree(partial, ignore_errors=True)
            raise
        copied[str(target)] = str(run.root)
    return copied


def _reused_before(out: Path) -> dict[str, str]:
    """The ``reused_from`` of the runs an earlier sweep into ``out`` copied in (its
    ``sweep.json``): a copy made once stays attributed on every rerun."""
    try:
        results = json.loads((out / "sweep.json").read_text())["results"]
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    return {
        r["out"]: r["reused_from"] for r in results if isinstance(r, dict) and "reused_from" in r
    }


def _cell(job: Job) -> tuple[str, ...]:
    """What the seeds trained together share: everything of the job but its seed."""
    return job.system, job.method, job.preset, json.dumps(job.overrides, sort_keys=True)


def batches(jobs: Sequence[Job], together: int | None, workers: int = 1) -> list[list[Job]]:
    """``jobs`` in groups of at most ``together`` seeds of one (system, method, preset,
    overrides), each trained in one process as one batch (:func:`cac.algos.loop.train_seeds`).

    ``together=None`` chooses per cell: :func:`auto_together` seeds where batching pays
    (:data:`BATCHING_MINIBATCH`), one elsewhere. A fitted method (LQR, SD-LQR) is never
    batched: its seeds would only run one after another in one worker.
    """
    if together is not None and together < 1:
        raise ValueError(f"seeds trained together must be at least 1, got {together}")
    cells: dict[tuple[str, ...], list[Job]] = {}
    for job in jobs:
        cells.setdefault(_cell(job), []).append(job)
    auto = auto_together(jobs, workers) if together is None else together
    groups = []
    for cell in cells.values():
        size = auto if _batching_pays(cell[0], explicit=together is not None) else 1
        groups += [cell[i : i + size] for i in range(0, len(cell), size)]
    return groups


def auto_together(jobs: Sequence[Job], workers: int, limit: int = 10) -> int:
    """Seeds per process: the cells' seeds split evenly into enough batches to keep
    ``workers`` busy, at most ``limit`` in one."""
    cells = len({_cell(j) for j in jobs}) or 1
    per_cell = max(1, -(-len(jobs) // cells))
    per_cell_batches = -(-workers // cells)
    return max(1, min(limit, -(-per_cell // per_cell_batches)))


BATCHING_MINIBATCH = 1024
"""Seeds are trained together by default only where a PPO minibatch is at most this large:
there one seed's update is overhead-bound and S seeds in one batched pass share the overhead
(paper preset, minibatches of 256: ~3× the env-steps/s of one seed for 10 seeds); at 4096 (the
first round's quick preset) one seed is compute-bound and batching is ~20% slower, at the quick
preset's 1024 now it gives 1.2–1.3× (``benchmarks/results/train_speed.md``)."""


def _batching_pays(job: Job, explicit: bool = False) -> bool:
    """Whether ``job``'s seeds gain from training together: a rollout algorithm whose
    minibatches are at most :data:`BATCHING_MINIBATCH` (any rollout algorithm when the
    user asked for batching)."""
    from cac.algos.base import RolloutAlgorithm
    from cac.algos.registry import algorithm_class

    try:
        config = job.config()
    except ValueError:  # a bad job fails as it starts, with this error in its record
        return False
    if not issubclass(algorithm_class(config.algo), RolloutAlgorithm):
        return False
    return explicit or config.ppo.minibatch_size <= BATCHING_MINIBATCH


def finished_record(job: Job) -> dict[str, Any]:
    """A job's sweep record read from its run directory alone, training nothing: ``done``
    with its summary if it has finished, else ``failed`` (for tabulating a sweep that has
    not run to the end)."""
    summary = RunPaths.of(job.out).summary
    if not summary.is_file():
        return {**asdict(job), "status": "failed"}
    return {**asdict(job), "status": "done", "summary": json.loads(summary.read_text())}


def run_job(job: Job, on_progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Run one job in this process (one torch thread) and report its status; never raises."""
    return run_jobs([job], [on_progress] if on_progress is not None else None)[0]


def run_jobs(
    jobs: Sequence[Job], on_progress: Sequence[Callable[[int], None]] | None = None
) -> list[dict[str, Any]]:
    """Run seeds of one (system, method) in this process, together as one batch (one torch
    thread), and report each job's status; never raises. A job whose directory holds
    ``summary.json`` is skipped; one with a checkpoint continues from it.

    ``on_progress[i]`` is told 0 when training starts, then job i's env-steps after every
    update.
    """

    import torch

    torch.set_num_threads(1)
    hooks = list(on_progress) if on_progress is not None else [None] * len(jobs)
    records: list[dict[str, Any]] = [asdict(job) for job in jobs]
    todo = []
    for i, job in enumerate(jobs):
        summary_path = RunPaths.of(job.out).summary
        if summary_path.is_file():
            records[i].update(status="skipped", summary=json.loads(summary_path.read_text()))
        else:
            todo.append(i)
    start = time.perf_counter()
    try:
        from cac.algos.loop import train_seeds

        configs = [jobs[i].config() for i in todo]
        resumed = [RunPaths.of(jobs[i].out).config.is_file() for i in todo]
        for i in todo:
            hook = hooks[i]
            if hook is not None:
                hook(0)
        summaries = (
            train_seeds(
                configs,
                [jobs[i].out for i in todo],
                resume=True,
                progress=False,
                log=lambda m: None,
                on_progress=[h if h is not None else _ignore for h in (hooks[i] for i in todo)],
            )
            if todo
            else []
        )
        for i, again, summary in zip(todo, resumed, summaries, strict=True):
            records[i].update(status="resumed" if again else "done", summary=summary)
    except Exception as e:  # a failing batch is reported, the other batches go on
        failed = _failed_seeds(e, [jobs[i] for i in todo])
        if len(todo) > 1 and len(failed) < len(todo):
            # One seed's failure must not cost the others: the diverged seeds are recorded,
            # the rest go on from their last checkpoints (together, when the failed seeds are
            # known; else each alone, which finds the culprit).
            for i in todo:
                if jobs[i].seed in failed:
                    records[i].update(_failure(e))
            rest = [i for i in todo if jobs[i].seed not in failed]
            if failed:
                retried = run_jobs([jobs[i] for i in rest], [hooks[i] or _ignore for i in rest])
            else:
                retried = [run_job(jobs[i], hooks[i]) for i in rest]
            for i, record in zip(rest, retried, strict=True):
                records[i] = record
            return records
        for i in todo:
            records[i].update(_failure(e))
    seconds = time.perf_counter() - start
    for i in todo:
        records[i]["seconds"] = seconds
    return records


def _failure(e: Exception) -> dict[str, Any]:
    return {
        "status": "failed",
        "error": f"{type(e).__name__}: {e}",
        "traceback": traceback.format_exc(limit=8),
    }


def _failed_seeds(e: Exception, jobs: Sequence[Job]) -> set[int]:
    """The seeds an error names as failed (a divergence names its seeds); empty if unknown."""
    from cac.algos.loop import SeedsDiverged

    return set(e.seeds) if isinstance(e, SeedsDiverged) else set()


def _ignore(_: int) -> None:
    return None


def die_with_parent(parent: int, poll_seconds: float = 1.0) -> None:
    """Make this worker exit when the sweep process ``parent`` is gone, however it ended.

    A SIGKILLed parent runs no clean-up, and its pool workers would go on training queued jobs
    into directories that a rerun of the sweep then writes too. Linux delivers SIGKILL to the
    worker at the parent's death (``PR_SET_PDEATHSIG``); everywhere, a daemon thread also
    checks that the parent is still this process's parent.
    """
    import signal
    import threading

    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(pr_set_pdeathsig, signal.SIGKILL)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_seconds)
        os._exit(1)

    if os.getppid() != parent:  # the parent died before the death signal was armed
        os._exit(1)
    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()


class SweepProgress:
    """One bar over the env-steps of all jobs, with a status line per job printed above it.

    The bar's total is Σ each job's ``total_steps``; it shows the rate and the ETA. A job
    advances it as it reports its env-steps (:meth:`advance`); a finished job, whatever its
    status, counts its whole budget, as nothing of it is left to do. Jobs finished before the
    sweep started count from the start, so that they do not inflate the rate. Reports of a job
    that has already finished are ignored: they may arrive after its result.
    """

    def __init__(
        self, jobs: Sequence[Job], desc: str, enabled: bool = True, file: TextIO | None = None
    ) -> None:
        self.budgets = {job.out: _budget(job) for job in jobs}
        self.labels = {job.out: f"{job.system} / {job.method} / seed {job.seed}" for job in jobs}
        self.finished = {job.out for job in jobs if RunPaths.of(job.out).summary.is_file()}
        self.steps = {
            out: budget if out in self.finished else 0 for out, budget in self.budgets.items()
        }
        self.started: set[str] = set()
        self.failed = 0
        self.enabled = enabled
        self.file = file if file is not None else sys.stderr
        self.bar = tqdm(
            total=sum(self.budgets.values()),
            initial=sum(self.steps.values()),
            desc=desc,
            unit="step",
            unit_scale=True,
            disable=not enabled,
            file=self.file,
        )

    def advance(self, out: str, env_steps: int) -> None:
        """Job ``out`` has done ``env_steps``; its first report prints its start line."""
        if out in self.finished:
            return
        if out not in self.started:
            self.started.add(out)
            self._write(f"start   {self.labels[out]}")
        self._move(out, min(env_steps, self.budgets[out]))

    def finish(self, result: dict[str, Any]) -> None:
        """Job ``result["out"]`` ended (a record of :func:`run_job`): its status line."""
        out, status = result["out"], result["status"]
        self.finished.add(out)
        self._move(out, self.budgets[out])
        label = self.labels[out]
        if status == "failed":
            self.failed += 1
            self._write(f"failed  {label}: {result['error']}")
        else:
            mauc = result.get("summary", {}).get("mauc_mean")
            score = f"MAUC {mauc:.3f}" if isinstance(mauc, (int, float)) else "no MAUC"
            when = "finished before" if status == "skipped" else f"{result['seconds']:.0f} s"
            self._write(f"{status:<7} {label}: {score} ({when})")
        self.bar.set_postfix(failed=self.failed)

    def close(self) -> None:
        self.bar.close()

    def _move(self, out: str, steps: int) -> None:
        delta = steps - self.steps[out]
        if delta > 0:
            self.steps[out] = steps
            self.bar.update(delta)

    def _write(self, line: str) -> None:
        if self.enabled:
            tqdm.write(line, file=self.file)


def _budget(job: Job) -> int:
    try:
        return job.config().total_steps
    except ValueError:  # the job fails as it starts, with this error in its record
        return 0


_REPORTS: Any = None
"""In a local worker process: the sweep's queue of (job out, env-steps) progress reports."""


def _start_worker(parent: int, reports: Any) -> None:
    global _REPORTS
    die_with_parent(parent)
    _REPORTS = reports


def _run_reporting(jobs: list[Job]) -> list[dict[str, Any]]:
    """:func:`run_jobs` in a local worker, its progress put on the sweep's queue as (job's out,
    env-steps, worker's pid): first with env-steps None for each job, which says that this
    worker holds it."""
    reports, pid = _REPORTS, os.getpid()
    for job in jobs:
        reports.put((job.out, None, pid))

    def hook(out: str) -> Callable[[int], None]:
        return lambda steps: reports.put((out, steps, pid))

    return run_jobs(jobs, [hook(job.out) for job in jobs])


def _local(
    groups: list[list[Job]], workers: int, on_report: Callable[[str, int], None]
) -> Iterable[dict[str, Any]]:
    """The groups' records from a local pool of ``workers`` processes.

    A worker that dies (killed by the system, e.g. out of memory) breaks the pool, and the
    pool ends its other workers with it. Every group runs again in a new pool, resuming from
    its checkpoints, except a group whose own worker died for the second time: that one is
    recorded as failed (a rerun of the sweep resumes it). Where the pool cannot tell which
    worker died, every group a worker held counts as one whose worker died; a pool that
    broke before any worker took a group fails the groups it had.
    """
    # spawn: a fresh interpreter per worker, so no torch thread pool is inherited by fork.
    # Workers read the thread variables at start-up; the caller's are restored afterwards.
    saved = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    os.environ.update(dict.fromkeys(saved, "1"))
    context = get_context("spawn")
    deaths = [0] * len(groups)
    try:
        todo = list(range(len(groups)))
        while todo:
            # A plain queue handed to each worker as it starts (a Manager's queue would need a
            # server process, which would outlive a killed sweep), without a feeder thread: a
            # report is in the pipe once put, so the group of a worker killed right after it
            # took it is known. A new one per pool, as a killed writer may hold its lock.
            reports = context.SimpleQueue()
            taken: dict[str, int] = {}  # job's out → the pid of the worker that took it

            def drain(reports: Any = reports, taken: dict[str, int] = taken) -> None:
                while not reports.empty():
                    out, steps, pid = reports.get()
                    taken[out] = pid
                    if steps is not None:
                        on_report(out, steps)

            broken: list[int] = []
            finished = False
            pool = ProcessPoolExecutor(
                max_workers=workers,
                mp_context=context,
                initializer=_start_worker,
                initargs=(os.getpid(), reports),
            )
            # CPython's own map of the pool's workers (not public API), kept past the pool's
            # shutdown, which drops it: their exit codes say which worker died first.
            processes = getattr(pool, "_processes", None)
            try:
                futures = {pool.submit(_run_reporting, groups[i]): i for i in todo}
                pending = set(futures)
                while pending:
                    done, pending = wait(
                        pending, timeout=REPORT_SECONDS, return_when=FIRST_COMPLETED
                    )
                    drain()
                    for future in sorted(done, key=futures.__getitem__):
                        try:
                            records = future.result()
                        except BrokenExecutor:
                            broken.append(futures[future])
                            continue
                        finished = True
                        yield from records
            except BaseException:
                # The consumer stopped (an error, an interrupt): end the workers now; waiting
                # would run every queued job with nobody draining their reports.
                pool.shutdown(wait=False, cancel_futures=True)
                for process in list((processes or {}).values()):
                    process.terminate()
                raise
            else:
                pool.shutdown(wait=True)
            finally:
                reports.close()
            dead = _died_of_their_own(processes)
            todo = []
            for i in sorted(broken):
                pids = {taken[job.out] for job in groups[i] if job.out in taken}
                deaths[i] += bool(pids & dead if dead is not None else pids)
                if deaths[i] > 1 or not (taken or finished):
                    yield from (_died(job) for job in groups[i])
                else:
                    todo.append(i)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _died_of_their_own(processes: Any) -> set[int] | None:
    """The pids of a broken pool's workers (``processes``: pid → Process, all joined) that died
    otherwise than by the SIGTERM with which the pool ends the others; None where the pool did
    not keep them."""
    import signal

    if not isinstance(processes, dict):
        return None
    return {
        pid
        for pid, process in processes.items()
        if process.exitcode not in (None, 0, -signal.SIGTERM)
    }


def _died(job: Job) -> dict[str, Any]:
    """The record of a job whose worker process died under it (twice)."""
    return {
        **asdict(job),
        "status": "failed",
        "error": "the worker process training it died (killed by the system, e.g. out of "
        "memory); rerun the sweep to resume it from its last checkpoint",
        "traceback": None,
        "seconds": 0.0,
    }


def _ray(groups: list[list[Job]], workers: int, address: str | None) -> Iterable[dict[str, Any]]:
    try:
        import ray
    except ImportError:
        raise RuntimeError(
            'the ray backend needs Ray: pip install "contraction-actor-critic[ray]" '
            '(in a clone: pip install -e ".[ray]")'
        ) from None
    started = not ray.is_initialized()
    if started:
        if address:
            ray.init(address=address)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    remote = ray.remote(num_cpus=1, runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})(run_jobs)
    pending = [remote.remote(group) for group in groups]
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield from ray.get(ready[0])
    finally:
        if started:
            ray.shutdown()


def run_sweep(
    jobs: list[Job],
    out: str | Path,
    backend: str = "local",
    workers: int = 2,
    address: str | None = None,
    progress: bool = True,
    on_result: Callable[[dict[str, Any]], None] | None = None,
    force: bool = False,
    together: int | None = None,
    reuse: str | Path | None = None,
) -> list[dict[str, Any]]:
    """Run ``jobs`` on ``backend``; writes ``OUT/sweep.json`` after every finished job. One
    sweep writes to ``OUT`` at a time (``OUT/.lock``); a second is refused, naming the first.

    Each worker trains up to ``together`` seeds of one (system, method) in one process, as
    one batch (default: where that pays, :data:`BATCHING_MINIBATCH`, :func:`auto_together`,
    as many as keep every worker busy, at most 10; elsewhere one).

    Existing runs are checked against the jobs first (:func:`check_existing`; ``force``
    moves stale ones aside); then, with ``reuse``, jobs without a run get the same run of that
    sweep (:func:`reuse_finished`); their records in ``sweep.json`` name the run each was
    copied from (``reused_from``), on this and every later rerun. With ``progress``, a
    :class:`SweepProgress` bar and status lines go to stderr.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose from: {', '.join(BACKENDS)}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    out = Path(out)
    # One sweep per root at a time: a second would overwrite OUT/sweep.json with its own jobs.
    lock = RunLock(out).acquire()
    try:
        check_existing(jobs, force)
        reused = _reused_before(out)
        if reuse is not None:
            copied = reuse_finished(jobs, reuse)
            reused.update(copied)
            if progress and copied:
                print(f"reused {len(copied)} finished runs of {reuse}", file=sys.stderr)
        groups = batches(jobs, together, workers)
        board = SweepProgress(jobs, f"sweep ({backend})", enabled=progress)
        if backend == "local":
            stream = _local(groups, workers, board.advance)
        else:
            stream = _ray(groups, workers, address)
        results: list[dict[str, Any]] = []
        start = time.perf_counter()
        for result in stream:
            if result["status"] == "skipped" and result["out"] in reused:
                result["reused_from"] = reused[result["out"]]
            results.append(result)
            board.finish(result)
            if on_result is not None:
                on_result(result)
            write_json(
                out / "sweep.json",
                {
                    "backend": backend,
                    "workers": workers,
                    "seeds_together": max(len(g) for g in groups),
                    "seconds": time.perf_counter() - start,
                    "jobs": len(jobs),
                    "results": sorted(results, key=lambda r: r["out"]),
                },
            )
        board.close()
    finally:
        lock.release()
    return sorted(results, key=lambda r: r["out"])
