"""A capture day in one command: every take solved to a folder, resumable, on one machine or a Ray cluster.

``perfcap body solve-batch TAKES... -o DIR [--actor A] [--jobs N] [--ray ADDRESS]``

Each take ``NAME.c3d`` becomes ``DIR/NAME.bvh`` and ``DIR/NAME.json`` (the solve report), both written
atomically, the report last: a take whose report exists is done and is skipped on the next run, so a
run killed halfway goes on where it stopped. A take that fails (a truncated file, no marker matching
the layout) is reported with its error and the others are solved. ``DIR/summary.json`` lists every
take's outcome.

Locally the takes are spread over ``jobs`` worker processes, each loading the model once and using
``cores / jobs`` threads. With ``ray_address`` each take is a Ray task (``"local"`` starts a cluster on
this machine); the workers read the takes and write the outputs through paths they share with the
caller (a network file system on a real cluster).
"""

from __future__ import annotations

import json
import os
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path

from perfcap.errors import PerfcapError


@dataclass
class TakeOutcome:
    take: str
    status: str  # "solved", "skipped" (already solved), "failed"
    output: str = ""
    frames: int = 0
    seconds: float = 0.0
    marker_error_mm: float = float("nan")  # mean
    error: str = ""


def outputs_for(take: str | os.PathLike, out_dir: str | os.PathLike) -> tuple[Path, Path]:
    """``(DIR/NAME.bvh, DIR/NAME.json)`` of a take (its name without every suffix: ``a.trc.gz`` -> ``a``)."""
    name = Path(take).name.split(".")[0]
    return Path(out_dir) / f"{name}.bvh", Path(out_dir) / f"{name}.json"


_WORKER: dict = {}


def _load(model, actor, cfg_dict, layout, threads):
    import torch

    from perfcap.body.actor import read_actor
    from perfcap.body.layout import read_layout
    from perfcap.body.solve import SolveConfig, load_solver
    from perfcap.config import keep_freed_memory

    keep_freed_memory()
    if threads:
        torch.set_num_threads(threads)
    solver = load_solver(model)
    if layout:
        solver.layout = read_layout(layout).matched_to(solver.layout, str(layout))
    _WORKER.update(solver=solver, actor=read_actor(actor, solver) if actor else None,
                   cfg=SolveConfig(**cfg_dict) if cfg_dict else SolveConfig())


def solve_one(take: str, out_dir: str, up: str | None = None) -> TakeOutcome:
    """Solve one take with the worker's loaded model (:func:`_load`); any failure becomes an outcome."""
    from perfcap.anim.io import write_text_atomic
    from perfcap.body.c3d import take_frames
    from perfcap.body.solve import solve

    bvh, report = outputs_for(take, out_dir)
    t0 = time.perf_counter()
    try:
        s = _WORKER["solver"]
        frames, rate_hz = take_frames(take, s.layout, up)  # a C3D streamed from disk: any length
        res = solve(s, frames, None, rate_hz, _WORKER["cfg"], actor=_WORKER["actor"], out=bvh, inputs=(take,),
                    keep=False)
        summary = {"take": str(take), "output": str(bvh), **res.summary()}
        write_text_atomic(report, json.dumps(summary, indent=1) + "\n", inputs=[take])
        return TakeOutcome(str(take), "solved", str(bvh), res.frames, time.perf_counter() - t0,
                           res.marker_error_mm.mean())
    except PerfcapError as e:
        return TakeOutcome(str(take), "failed", "", 0, time.perf_counter() - t0, error=str(e))
    except Exception as e:  # noqa: BLE001 - one broken take must not stop a capture day
        return TakeOutcome(str(take), "failed", "", 0, time.perf_counter() - t0,
                           error=f"{type(e).__name__}: {e} (internal error; {traceback.format_exc(limit=1).strip()})")


def _pool_init(args):
    _load(*args)


def _pool_solve(job):
    return solve_one(*job)


def solve_batch(takes: list[str], out_dir: str | os.PathLike, model=None, actor=None, cfg=None, layout=None,
                up: str | None = None, jobs: int = 1, ray_address: str | None = None, log=None) -> list[TakeOutcome]:
    """Solve ``takes`` into ``out_dir`` (module docstring); returns one :class:`TakeOutcome` per take, in
    order, and writes ``out_dir/summary.json``. ``cfg``: a :class:`perfcap.body.solve.SolveConfig`."""
    from perfcap.anim.io import write_text_atomic

    if not takes:
        raise PerfcapError("no takes to solve")
    names = [Path(t).name.split(".")[0] for t in takes]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise PerfcapError(f"two takes would write the same output: {', '.join(dup)} (solve them into separate folders)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    outcomes: dict[int, TakeOutcome] = {}
    todo = []
    for i, t in enumerate(takes):
        bvh, report = outputs_for(t, out)
        if report.exists() and bvh.exists():
            outcomes[i] = TakeOutcome(str(t), "skipped", str(bvh))
        else:
            todo.append(i)
    cfg_dict = asdict(cfg) if cfg is not None else None
    jobs = max(1, int(jobs))
    threads = max(1, (os.cpu_count() or 1) // jobs)
    load_args = (model, actor, cfg_dict, layout, threads)

    def done(i, o):
        outcomes[i] = o
        if log:
            extra = f"{o.frames} frames in {o.seconds:.1f} s" if o.status == "solved" else o.error
            log(f"[{len(outcomes)}/{len(takes)}] {Path(o.take).name}: {o.status}, {extra}")

    if todo and ray_address:
        _run_ray(todo, takes, out, up, load_args, ray_address, done)
    elif todo and jobs > 1:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(min(jobs, len(todo)), initializer=_pool_init, initargs=(load_args,))
        try:
            for i, o in zip(todo, pool.imap(_pool_solve, [(takes[i], str(out), up) for i in todo])):
                done(i, o)
            pool.close()  # let the workers finish and exit: terminating them leaks their semaphores
        except BaseException:
            pool.terminate()
            raise
        finally:
            pool.join()
    elif todo:
        _load(*load_args)
        for i in todo:
            done(i, solve_one(takes[i], str(out), up))
    result = [outcomes[i] for i in range(len(takes))]
    write_text_atomic(out / "summary.json", json.dumps([asdict(o) for o in result], indent=1) + "\n")
    return result


def _run_ray(todo, takes, out, up, load_args, address, done) -> None:
    try:
        import ray
    except ImportError:
        raise PerfcapError("--ray needs Ray: pip install 'ray==2.40.0'") from None
    started = not ray.is_initialized()
    if started:
        ray.init(address=None if address == "local" else address, include_dashboard=False,
                 log_to_driver=False, configure_logging=False)

    task = ray.remote(num_cpus=1)(_ray_task)

    try:
        refs = {task.remote(takes[i], str(out), up, load_args): i for i in todo}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for r in ready:
                done(refs[r], ray.get(r))
    finally:
        if started:
            ray.shutdown()


def _ray_task(take: str, out_dir: str, up: str | None, load_args: tuple) -> TakeOutcome:
    """One take on a Ray worker; the worker process loads the model once, at its first take. A
    module-level function, so Ray ships its name, not the caller's loaded model."""
    if "solver" not in _WORKER:
        _load(*load_args[:-1], 1)
    return solve_one(take, out_dir, up)


def format_summary(outcomes: list[TakeOutcome]) -> str:
    """The end-of-day table: one line per take and the totals."""
    rows = [f"{'take':<32} {'status':<8} {'frames':>7} {'s':>7} {'marker mm':>9}  error"]
    for o in outcomes:
        err = "" if o.status != "failed" else o.error
        mm = f"{o.marker_error_mm:9.1f}" if o.status == "solved" else f"{'':9}"
        rows.append(f"{Path(o.take).name[:32]:<32} {o.status:<8} {o.frames:>7} {o.seconds:>7.1f} {mm}  {err}")
    n = {k: sum(o.status == k for o in outcomes) for k in ("solved", "skipped", "failed")}
    rows.append(f"{len(outcomes)} takes: {n['solved']} solved, {n['skipped']} already solved, {n['failed']} failed")
    return "\n".join(rows)
