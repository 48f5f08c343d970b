"""Where the surrogate's static analyses run, and where their results are kept.

Each static analysis is a task: a pure function of the implant and contact law (by their hash,
:meth:`~knee_contact.config.Config.analyses_hash`) and the pose, loads and region
(:func:`analyse`). The tasks run on a Dask ``distributed`` cluster: a
``LocalCluster`` of ``workers`` processes by default, or an existing scheduler
(``--scheduler tcp://HOST:PORT``). A worker process builds the EF model once, on its first
task, and keeps it keyed by the hash. With one worker and no scheduler the tasks run in this
process instead (the same function, no cluster to start), which is cheaper for small builds.

Results are appended, as they finish, to ``analyses.jsonl`` in the model directory: a header
line with that hash, then one JSON record per task (pose, loads, rows). A build that was
killed resumes from it without recomputing what is there, and so does a build of the same
implant with another design or other fits (another law, Kriging options): what the two
designs share is computed once. An interrupted build of another implant or contact law is
refused unless the build is asked to start afresh.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..cluster import dask_client
from ..config import Config, recorded_analyses_hash
from ..errors import KneeContactError, ModelMismatchError
from .fields import SurrogateError

JOURNAL = "analyses.jsonl"
JOURNAL_FORMAT = "knee_contact.analyses"
JOURNAL_VERSION = 3  # 2: every row ends with its edge share; 3: bound to the analyses, not the build
# How long the build waits with tasks pending and no worker connected before it gives up.
NO_WORKER_TIMEOUT_S = 60.0

# Per worker process: EF models by the analyses hash of the configuration that made them.
_MODELS: dict[str, Any] = {}
_BUILT = 0


@dataclass(frozen=True)
class Task:
    """Static analyses at one pose (x_t in m, z_r in rad) for the given loads (N).

    A six-DOF task also names a contact ``region`` (one condyle, analysed alone) and the
    pose's off-plane coordinates z_t (m), adduction and rotation (rad); its rows then carry
    that region's whole wrench. A planar task (region "") keeps the planar key and record.
    """

    x: float
    z_r: float
    loads: tuple[float, ...]
    z: float = 0.0
    adduction: float = 0.0
    rotation: float = 0.0
    region: str = ""

    @property
    def key(self) -> tuple:
        if not self.region:
            return (self.x, self.z_r, self.loads)
        return (self.x, self.z_r, self.loads, self.z, self.adduction, self.rotation, self.region)

    def record(self) -> dict[str, Any]:
        rec: dict[str, Any] = {"x": self.x, "z_r": self.z_r, "loads": list(self.loads)}
        if self.region:
            rec.update(z=self.z, adduction=self.adduction, rotation=self.rotation, region=self.region)
        return rec

    @classmethod
    def from_record(cls, r: dict[str, Any]) -> Task:
        return cls(float(r["x"]), float(r["z_r"]), tuple(float(v) for v in r["loads"]), float(r.get("z", 0.0)),
                   float(r.get("adduction", 0.0)), float(r.get("rotation", 0.0)), str(r.get("region", "")))

    def where(self) -> str:
        text = f"x_t = {self.x * 1e3:.4f} mm, z_r = {self.z_r:.6f} rad"
        if self.region:
            text += (f", z_t = {self.z * 1e3:.4f} mm, adduction = {self.adduction:.6f} rad, "
                     f"rotation = {self.rotation:.6f} rad, region {self.region}")
        return text


# Column of a row that holds its edge share (StaticResult.edge_share), planar and six-DOF alike.
EDGE_COLUMN = -1


@dataclass
class Result:
    """Rows (load, y, fx, fy, mz, evaluations, edge_share) per load, or the reason the analysis
    failed. A six-DOF task's rows: (load, y, fx, fy, fz, mx, my, mz, evaluations, edge_share),
    its region's wrench in the insert frame, the moment about the femoral origin. ``edge_share``
    (the last column): the largest share of a region's normal force on its boundary ring."""

    rows: list[tuple[float, ...]]
    error: str = ""
    resumed: bool = False
    worker: dict[str, int] = field(default_factory=dict)


def analyse(cfg: Config, cfg_hash: str, x: float, z_r: float, loads: tuple[float, ...], z: float = 0.0,
            adduction: float = 0.0, rotation: float = 0.0, region: str = "") -> dict[str, Any]:
    """The task: static analyses at one pose. Builds the EF model on a worker's first task.

    With a ``region``, the EF model of that region alone carries each load along y_t at the
    pose (x, ., z, z_r, adduction, rotation), and each row gives its whole wrench there.
    """
    from ..static import static_analysis

    model = _model(cfg, cfg_hash, region)
    worker = {"pid": os.getpid(), "models_built": _BUILT}
    try:
        if not region:
            res = static_analysis(model, x, z_r, list(loads))
            return {"rows": [[r.load, r.y, r.fx, r.fy, r.mz, float(r.evaluations), r.edge_share] for r in res],
                    "error": "", "worker": worker}
        res = static_analysis(model.at(z, adduction, rotation), x, z_r, list(loads))
        rows = []
        for r in res:
            w = model.wrench((x, r.y, z, z_r, adduction, rotation), detail=False)
            rows.append([r.load, r.y, *map(float, w.force), *map(float, w.moment), float(r.evaluations + 1),
                         r.edge_share])
    except KneeContactError as e:
        return {"rows": [], "error": str(e), "worker": worker}
    return {"rows": rows, "error": "", "worker": worker}


def _model(cfg: Config, cfg_hash: str, region: str = "") -> Any:
    """This process's EF model for ``cfg`` (of one region, if named), built on first use."""
    global _BUILT
    import dataclasses

    from ..ef import ef_model_from_config

    key = f"{cfg_hash}:{region}"
    model = _MODELS.get(key)
    if model is None:
        if region:
            regions = cfg.contact.regions
            if region not in regions:
                raise KneeContactError(f"contact region '{region}': expected one of {', '.join(regions)}")
            cfg = dataclasses.replace(cfg, contact=dataclasses.replace(cfg.contact, regions={region: regions[region]}))
        model = _MODELS[key] = ef_model_from_config(cfg)
        _BUILT += 1
    return model


# ------------------------------------------------------------------------------ journal
class Journal:
    """Append-only record of finished analyses, bound to the hash of what they depend on
    (:meth:`~knee_contact.config.Config.analyses_hash`: the implant and the contact law)."""

    def __init__(self, path: Path, analyses_hash: str, records: dict[tuple, Result]):
        self.path, self.hash, self.records = path, analyses_hash, records
        self._fh = None

    @classmethod
    def open(cls, out: Path, analyses_hash: str, *, fresh: bool, build_hash: str,
             finished: dict[str, Any] | None = None) -> Journal:
        """The journal in ``out``: resumed if it has ``analyses_hash``, whatever design or fits
        the build that wrote it used (its records are keyed by pose, loads and region); started
        anew if ``fresh``, or if it belongs to the model finished there (``finished``: that
        model's recorded binding) for another implant or contact law; refused if it is an
        interrupted build of another implant or contact law. A version-2 journal (bound to a
        whole build's hash) is taken over if it is this build's (``build_hash``) or the finished
        model's on the same analyses; an older one is never resumed."""
        path = Path(out) / JOURNAL
        if fresh or not path.is_file():
            return cls._start(path, analyses_hash)
        lines = path.read_bytes().split(b"\n")
        try:
            head = json.loads(lines[0])
            ok = head.get("format") == JOURNAL_FORMAT and isinstance(head.get("hash"), str)
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            ok = False
        if not ok:
            raise KneeContactError(f"{path} is not a {JOURNAL_FORMAT} journal: move it away, or rebuild with "
                                   f"--rebuild to discard it")
        fin_build = finished.get("hash") if isinstance(finished, dict) else None
        fin_analyses = recorded_analyses_hash(finished)
        version, h = head.get("version"), head["hash"]
        if version == JOURNAL_VERSION:
            same, of_finished = h == analyses_hash, h == fin_analyses
        elif version == 2:  # bound to a whole build's binding; its rows are this version's
            same = h == build_hash or (h == fin_build and fin_analyses == analyses_hash)
            of_finished = h == fin_build
        else:  # rows without edge shares: computed again
            same, of_finished = False, h in (build_hash, fin_build)
        if not same:
            if of_finished:
                return cls._start(path, analyses_hash)  # the journal of the finished model: a new build
            raise ModelMismatchError(
                f"'{out}' holds an interrupted build for another implant or contact law ({h[:12]}), not this "
                f"configuration's ({analyses_hash[:12]}): resume it with that configuration, or start afresh "
                f"with --rebuild")
        records: dict[tuple, Result] = {}
        good = len(lines[0]) + 1
        kept: list[bytes] = []
        for ln in lines[1:]:
            try:
                r = json.loads(ln)
                key = Task.from_record(r).key
                res = Result([tuple(map(float, row)) for row in r["rows"]], str(r["error"]), resumed=True)
            except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError):
                break  # a record cut short by a kill: the rest is recomputed
            records[key] = res
            kept.append(ln)
            good += len(ln) + 1
        j = cls(path, analyses_hash, records)
        if version != JOURNAL_VERSION:  # taken over: the same records under this version's header
            tmp = path.with_suffix(".tmp")
            tmp.write_bytes(b"".join(x + b"\n" for x in [cls._head(analyses_hash), *kept]))
            tmp.replace(path)
            return j
        with open(path, "r+b") as fh:  # drop a torn last line before appending after it
            fh.truncate(min(good, path.stat().st_size))
        return j

    @staticmethod
    def _head(analyses_hash: str) -> bytes:
        return json.dumps({"format": JOURNAL_FORMAT, "version": JOURNAL_VERSION, "hash": analyses_hash}).encode()

    @classmethod
    def _start(cls, path: Path, analyses_hash: str) -> Journal:
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(cls._head(analyses_hash) + b"\n")
        tmp.replace(path)
        return cls(path, analyses_hash, {})

    def append(self, task: Task, res: Result) -> None:
        if self._fh is None:
            self._fh = open(self.path, "a")
        rec = {**task.record(), "rows": [list(r) for r in res.rows], "error": res.error}
        # One write per record, flushed: a killed build loses at most the line being written.
        self._fh.write(json.dumps(rec) + "\n")
        self._fh.flush()
        self.records[task.key] = res

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


# ------------------------------------------------------------------------------- engine
class Engine:
    """Runs :class:`Task` s on Dask (or in this process), through a :class:`Journal`."""

    def __init__(self, cfg: Config, journal: Journal | None, *, workers: int,
                 scheduler: str | None = None, in_process: bool | None = None,
                 log: Callable[[str], None] = lambda s: None):
        # Tasks and worker models are named by what an analysis depends on: the journal's hash
        # (not the mesh files read and hashed again), or without a journal the configuration's.
        self.hash = journal.hash if journal is not None else cfg.analyses_hash()
        self.cfg, self.journal, self.log = cfg, journal, log
        self.scheduler = scheduler
        self.workers = workers or os.cpu_count() or 1
        self.in_process = (self.workers == 1 and scheduler is None) if in_process is None else in_process
        self.client = None
        self._cluster = None
        self.computed = 0  # tasks computed by this run
        self.models_built: dict[int, int] = {}  # worker pid -> EF models it built
        self._pending: dict[Any, Task] = {}  # future -> task
        self._queue: list[Task] = []  # in-process tasks not yet run
        self._ready: list[tuple[Task, Result]] = []

    @property
    def kind(self) -> str:
        return "in-process" if self.in_process else ("dask-scheduler" if self.scheduler else "dask-local")

    def __enter__(self) -> Engine:
        if self.in_process:
            return self
        self._cluster = dask_client(self.workers, self.scheduler, self.log)
        try:
            self.client = self._cluster.__enter__()
        except BaseException:
            self._cluster = None
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if self.client is not None and self._pending:
            self.client.cancel(list(self._pending))
        if self._cluster is not None:
            self._cluster.__exit__(None, None, None)
            self._cluster = None
        self.client = None
        if self.journal is not None:
            self.journal.close()

    def warm_up(self) -> None:
        """Build the EF model on every worker now (a benchmark's timing then excludes it)."""
        if self.in_process:
            _model(self.cfg, self.hash)
        else:
            self.client.run(_model, self.cfg, self.hash)

    # -- submission
    def submit(self, tasks: Iterable[Task]) -> list[Task]:
        """Queue tasks; those already in the journal come back at once from :meth:`results`.
        Returns the tasks as queued (duplicates of a pending task are dropped)."""
        out = []
        queued = {t.key for t in self._pending.values()} | {t.key for t in self._queue}
        for t in tasks:
            if self.journal is not None and t.key in self.journal.records:
                self._ready.append((t, self.journal.records[t.key]))
            elif t.key in queued:
                continue
            elif self.in_process:
                self._queue.append(t)
            else:
                # The key names what the task computes: the same analysis is the same task.
                tag = hashlib.sha1(repr(t.key).encode()).hexdigest()[:16]
                fut = self.client.submit(analyse, self.cfg, self.hash, t.x, t.z_r, t.loads, t.z, t.adduction,
                                         t.rotation, t.region, pure=False, retries=2,
                                         key=f"static-{self.hash[:12]}-{tag}")
                self._pending[fut] = t
            queued.add(t.key)
            out.append(t)
        return out

    def cancel(self) -> None:
        """Drop every task not yet finished (what finished is journalled already)."""
        if self.client is not None and self._pending:
            self.client.cancel(list(self._pending))
        self._pending.clear()
        self._queue.clear()

    @property
    def busy(self) -> int:
        return len(self._pending) + len(self._queue)

    def wait_for(self, keys: set, got: dict[tuple, Result]) -> None:
        """Collect results into ``got`` (task key -> result) until every key of ``keys`` is in
        it; raises :class:`~knee_contact.surrogate.fields.SurrogateError` if tasks were lost."""
        while not keys <= got.keys():
            batch = self.results()
            if not batch and not self.busy:
                raise SurrogateError("analyses were lost (no pending task left)")
            for t, r in batch:
                got[t.key] = r

    def results(self, *, block: bool = True) -> list[tuple[Task, Result]]:
        """Tasks finished since the last call (at least one if ``block`` and any is pending)."""
        done, self._ready = self._ready, []
        if self.in_process:
            if self._queue and block and not done:
                t = self._queue.pop(0)
                done.append((t, self._record(t, analyse(self.cfg, self.hash, t.x, t.z_r, t.loads, t.z, t.adduction,
                                                        t.rotation, t.region))))
            return done
        if not self._pending:
            return done
        if block and not done:
            self._wait_one()
        for fut in [f for f in self._pending if f.done()]:
            t = self._pending.pop(fut)
            try:
                value = fut.result()
            except Exception as e:  # KilledWorker: a task that took several workers down with it
                raise KneeContactError(f"static analysis at {t.where()} failed on the Dask cluster: "
                                       f"{type(e).__name__}: {e}") from None
            done.append((t, self._record(t, value)))
        return done

    def _wait_one(self) -> None:
        from distributed import wait

        idle_since = None
        while True:
            try:
                wait(list(self._pending), timeout=2.0, return_when="FIRST_COMPLETED")
                return
            except TimeoutError:
                pass
            if self.client.scheduler_info().get("workers"):
                idle_since = None
            elif idle_since is None:
                idle_since = time.monotonic()
            elif time.monotonic() - idle_since > NO_WORKER_TIMEOUT_S:
                raise KneeContactError(f"no Dask worker is connected to {self.scheduler or 'the local cluster'} "
                                       f"for {NO_WORKER_TIMEOUT_S:.0f} s with {len(self._pending)} analyses "
                                       f"pending")

    def _record(self, t: Task, value: dict[str, Any]) -> Result:
        res = Result([tuple(r) for r in value["rows"]], value["error"], worker=value.get("worker", {}))
        w = res.worker
        if w:
            self.models_built[w["pid"]] = max(self.models_built.get(w["pid"], 0), w["models_built"])
        self.computed += 1
        if self.journal is not None:
            self.journal.append(t, res)
        return res

    def run(self, tasks: list[Task], progress: Callable[[int], None] = lambda n: None) -> list[Result]:
        """Every task's result, in the order given (blocking)."""
        self.submit(tasks)
        got: dict[tuple, Result] = {}
        need = {t.key for t in tasks}
        while not need <= got.keys():
            batch = self.results()
            if not batch and not self.busy:
                break
            for t, r in batch:
                got[t.key] = r
            progress(len(batch))
        return [got[t.key] for t in tasks]

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "workers": self.workers if not self.scheduler else self._n_workers(),
                "scheduler": self.scheduler, "ef_models_built": sum(self.models_built.values()),
                "worker_processes": len(self.models_built)}

    def _n_workers(self) -> int:
        try:
            return len(self.client.scheduler_info().get("workers", {}))
        except Exception:  # a report only
            return 0


@contextlib.contextmanager
def progress_bar(total: int, desc: str, enabled: bool) -> Iterator[Callable[[int], None]]:
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="pt", disable=not enabled, file=sys.stderr, leave=False)
    try:
        yield bar.update
    finally:
        bar.close()


__all__ = ["JOURNAL", "Engine", "Journal", "Result", "Task", "analyse"]
