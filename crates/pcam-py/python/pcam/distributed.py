"""Batch registration on a Ray cluster: ``python -m pcam batch PAIRS --out-dir DIR --ray ADDRESS``.

The inputs and the output folder are those of the Rust command ``pcam batch``: a pair list (a TSV
naming ``source`` and ``target``, optionally ``name`` and ``gt``, or a 3DMatch ``gt.log``, read by
the command's own parser), one ``DIR/<name>.json`` per registered pair (the ``pcam register``
record plus ``name`` and ``gt``) and ``DIR/summary.json``, rewritten whole after every finished
pair. ``pcam eval DIR`` reads the folder unchanged.

Each Ray task registers one pair, or a chunk of pairs, reading the clouds by path and writing each
result whole (a temporary file beside it, then a rename), so every node must see the clouds, the
model file and DIR at the same paths (shared storage). A task asks for as many CPUs as it runs
threads. A worker that dies is retried by Ray (``max_retries=1``); a pair whose registration
fails is submitted once more, then reported with its error, and the other pairs go on. A rerun
keeps the pairs whose JSON is already there and valid, like ``pcam batch``: the batch's plan (its
entries, the pairs to run, that rule, how a finished pair is recorded), the summary's layout and
counts and its settings record are the core's (``pcam_core::batch``, through the extension
module's ``BatchPlan``), not this module's.

``address``: ``"local"`` starts a Ray instance on this machine (on 127.0.0.1, without dashboard)
for the duration of the batch; anything else is passed to ``ray.init(address=...)`` (``"auto"``,
``"HOST:PORT"`` of a head started with ``ray start --head``, or ``"ray://HOST:10001"``).
``address=None`` runs the same batch in this process, with no Ray at all.

Ray is an optional dependency: ``pip install "pcam[ray]"``. See docs/distributed.md.
"""

from __future__ import annotations

import abc
import json
import math
import os
import signal
import socket
import sys
import time
import warnings
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from . import Model, PcamError, register_many
from ._files import write_text_atomic
from ._pcam import BatchPlan, _batch_settings_record, _read_pairs

SUMMARY = "summary.json"
#: Attempts per pair: the first, plus one resubmission of a pair whose registration failed.
MAX_ATTEMPTS = 2
#: Test hook: the name of a pair whose first attempt kills its own worker process (SIGKILL) after
#: writing the temporary file and before the rename, as a node failure would.
KILL_HOOK_ENV = "PCAM_TEST_KILL_WORKER_AT"

_Matrix = List[List[float]]


@dataclass(frozen=True)
class Pair:
    """One pair of a pair list: a file-safe unique name, absolute paths and the optional GT."""

    name: str
    source: str
    target: str
    gt: Optional[_Matrix] = None


def read_pairs(path: "os.PathLike[str] | str", fragments: "os.PathLike[str] | str | None" = None) -> List[Pair]:
    """The pairs of the pair list ``path`` (a TSV or a 3DMatch gt.log), exactly as ``pcam batch``
    reads them (its parser); ``fragments`` is the folder of a gt.log's ``cloud_bin_*.ply`` files
    (default: the log's folder). Returns one :class:`Pair` per line, in order."""
    rows = _read_pairs(os.fspath(path), None if fragments is None else os.fspath(fragments))
    return [Pair(name, source, target, gt) for name, source, target, gt in rows]


def _finite_or_none(value: Any) -> Any:
    """NaN and infinities as null, as serde_json writes them (strict JSON for every reader)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v) for v in value]
    return value


def write_json_atomic(path: str, value: Any, before_rename: Optional[Callable[[], None]] = None) -> None:
    """Writes ``value`` to ``path`` as strict JSON (NaN and infinities as null), whole (see
    :func:`pcam._files.write_text_atomic`); ``before_rename`` is a test hook."""
    text = json.dumps(_finite_or_none(value), indent=2, ensure_ascii=False, allow_nan=False) + "\n"
    write_text_atomic(path, text, before_rename)


def pair_record(registration: Any, pair: Pair, config: Optional[str]) -> Dict[str, Any]:
    """The JSON record of ``pair``: the record of ``registration`` (a :class:`pcam.Registration`)
    with the pair's ``name`` and ``gt``, in the command's key order; ``config`` is the released
    configuration's name, or None."""
    out: Dict[str, Any] = {}
    for key, value in registration.to_dict().items():
        out[key] = value
        if key == "version":
            out["name"] = pair.name
        elif key == "network_target_from_source" and pair.gt is not None:
            out["gt"] = pair.gt
    out["source"], out["target"] = pair.source, pair.target
    out["options"]["config"] = config
    return out


# Models loaded by this process (a Ray worker process runs many tasks): path -> Model.
_MODELS: Dict[Optional[str], Any] = {}


def _model(path: Optional[str], quiet: bool = False) -> Any:
    """The model at ``path`` (the bundled one for None), loaded once per process. ``quiet``: the
    warning that the file has no input convention is not repeated (the driver gave it)."""
    if path not in _MODELS:
        with warnings.catch_warnings():
            if quiet:
                warnings.filterwarnings("ignore", message=".*no input convention", category=UserWarning)
            _MODELS[path] = Model.default() if path is None else Model.load(path)
    return _MODELS[path]


def _error_text(e: BaseException) -> str:
    text = " ".join(str(e).split())
    if isinstance(e, PcamError) and text:
        return text
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _kill_hook(out_dir: str, name: str) -> Optional[Callable[[], None]]:
    if os.environ.get(KILL_HOOK_ENV) != name:
        return None
    marker = os.path.join(out_dir, f".{name}.killed")
    if os.path.exists(marker):
        return None

    def kill() -> None:
        with open(marker, "w", encoding="utf-8") as f:
            f.write(f"{os.getpid()}\n")
        os.kill(os.getpid(), signal.SIGKILL)

    return kill


def _node_label() -> str:
    """This machine's name, with the Ray node's id when running in a Ray worker."""
    host = socket.gethostname()
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        try:
            return f"{host}/{ray.get_runtime_context().get_node_id()[:8]}"
        except Exception:
            pass
    return host


def register_chunk(
    pairs: Sequence[Pair],
    options: Dict[str, Any],
    config: Optional[str],
    model_path: Optional[str],
    threads: int,
    out_dir: str,
) -> List[Dict[str, Any]]:
    """Registers each of ``pairs`` and writes ``out_dir/<name>.json``; one outcome dict per pair.

    ``options``: the keyword options of :func:`pcam.register`; ``config``: the released
    configuration's name, only recorded; ``model_path``: a safetensors file (None: the bundled
    model), loaded once per process; ``threads``: threads per registration.

    The body of a Ray task (and of the in-process batch). A failing pair does not stop the chunk:
    its outcome holds the error.
    """
    node = _node_label()
    outcomes = []
    for pair in pairs:
        started = time.perf_counter()
        outcome: Dict[str, Any] = {"name": pair.name, "node": node, "pid": os.getpid()}
        try:
            model = _model(model_path, quiet=True)
            (reg,) = register_many([(pair.source, pair.target)], threads=threads, model=model, **options)
            record = pair_record(reg, pair, config)
            json_name = pair.name + ".json"
            write_json_atomic(os.path.join(out_dir, json_name), record,
                              before_rename=_kill_hook(out_dir, pair.name))
            outcome.update(status="ok", error=None, json=json_name, model_sha256=model.sha256,
                           reliable=reg.reliable,
                           reliability_codes=list(reg.reliability_codes))
        except Exception as e:  # every failure of one pair is reported, the others go on
            outcome.update(status="failed", error=_error_text(e), json=None, model_sha256=None,
                           reliable=None, reliability_codes=None)
        outcome["time_s"] = time.perf_counter() - started
        outcomes.append(outcome)
    return outcomes


class _Executor(abc.ABC):
    """Runs chunks of pairs: ``submit`` returns a handle, ``wait`` one finished (handle, outcomes).
    Two implementations: :class:`_InProcess` and :class:`_OnRay`."""

    concurrency = 1
    description: Dict[str, Any] = {}

    @abc.abstractmethod
    def submit(self, chunk: Sequence[Pair]) -> Any: ...

    @abc.abstractmethod
    def wait(self) -> Tuple[Any, List[Dict[str, Any]]]: ...

    def cancel(self) -> None:
        pass

    def close(self) -> None:
        pass


class _InProcess(_Executor):
    """No Ray: the chunks run one after the other in this process."""

    def __init__(self, run: Callable[[Sequence[Pair]], List[Dict[str, Any]]]):
        self._run = run
        self._queue: List[Tuple[int, Sequence[Pair]]] = []
        self._next = 0
        self.description = {"kind": "local"}

    def submit(self, chunk: Sequence[Pair]) -> Any:
        self._next += 1
        self._queue.append((self._next, chunk))
        return self._next

    def wait(self) -> Tuple[Any, List[Dict[str, Any]]]:
        handle, chunk = self._queue.pop(0)
        return handle, self._run(chunk)

    def cancel(self) -> None:
        self._queue.clear()


def _import_ray(local: bool) -> Any:
    # No usage reports from this batch's clusters (the machine may have no outside network).
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if local:
        # Ray binds a local instance to the machine's routable address unless multi-node
        # clusters are switched off; switched off, it stays on 127.0.0.1.
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    try:
        import ray
    except ImportError as e:
        raise PcamError(
            f"--ray needs the ray package ({e}); install it with: pip install 'pcam[ray]'"
        ) from None
    return ray


class _OnRay(_Executor):
    """Each chunk is one Ray task with ``num_cpus=threads``."""

    def __init__(self, address: str, threads: int, num_cpus: Optional[int],
                 task_args: Tuple[Any, ...]):
        local = address == "local"
        ray = _import_ray(local)
        self._ray = ray
        import logging

        clock = time.perf_counter()
        if not local and num_cpus is not None:
            raise PcamError("--ray-cpus applies to --ray local only (a running cluster has its own CPUs)")
        try:
            if local:
                ray.init(address="local", num_cpus=num_cpus or os.cpu_count() or 1,
                         include_dashboard=False,
                         object_store_memory=80 * 1024 * 1024, logging_level=logging.WARNING)
            else:
                ray.init(address=address, logging_level=logging.WARNING)
        except Exception as e:
            where = "start a local Ray instance" if local else f"connect to the Ray cluster at {address}"
            raise PcamError(f"cannot {where}: {_error_text(e)}") from None
        self._started = True
        try:
            cluster_cpus = int(ray.cluster_resources().get("CPU", 0))
            if cluster_cpus < threads:
                raise PcamError(
                    f"--threads {threads}: the Ray cluster has only {cluster_cpus} CPUs, so no task "
                    "could ever start; lower --threads"
                )
            nodes = [n for n in ray.nodes() if n.get("Alive")]
            self.concurrency = max(1, cluster_cpus // threads)
            self.description = {
                "kind": "ray",
                "address": address,
                "ray_version": ray.__version__,
                "num_nodes": len(nodes),
                "num_cpus": cluster_cpus,
                # Seconds to start or join the cluster, part of the batch's elapsed_s.
                "startup_s": time.perf_counter() - clock,
            }
            self._remote = ray.remote(register_chunk).options(
                num_cpus=threads, max_retries=1, retry_exceptions=False, name="pcam_register"
            )
            self._task_args = task_args
            self._pending: Dict[Any, Sequence[Pair]] = {}
        except BaseException:
            self.close()
            raise

    def submit(self, chunk: Sequence[Pair]) -> Any:
        ref = self._remote.remote(list(chunk), *self._task_args)
        self._pending[ref] = chunk
        return ref

    def wait(self) -> Tuple[Any, List[Dict[str, Any]]]:
        ray = self._ray
        (ref,), _ = ray.wait(list(self._pending), num_returns=1)
        chunk = self._pending.pop(ref)
        try:
            return ref, ray.get(ref)
        except Exception as e:  # the task failed as a whole (its worker died twice, ...)
            why = _error_text(getattr(e, "cause", None) or e)
            return ref, [
                {"name": p.name, "status": "failed", "error": f"Ray task failed: {why}",
                 "json": None, "time_s": None, "node": None, "model_sha256": None}
                for p in chunk
            ]

    def cancel(self) -> None:
        for ref in list(self._pending):
            try:
                self._ray.cancel(ref, force=True)
            except Exception:
                pass
        self._pending.clear()

    def close(self) -> None:
        if self._started:
            self._started = False
            self._ray.shutdown()


def _chunks(pairs: Sequence[Pair], size: int) -> List[List[Pair]]:
    return [list(pairs[k:k + size]) for k in range(0, len(pairs), size)]


def run_batch(
    pairs_file: "os.PathLike[str] | str",
    out_dir: "os.PathLike[str] | str",
    *,
    address: Optional[str] = None,
    fragments: "os.PathLike[str] | str | None" = None,
    threads: Optional[int] = None,
    chunk_size: int = 1,
    num_cpus: Optional[int] = None,
    force: bool = False,
    model: Optional[str] = None,
    config: Optional[str] = None,
    options: Optional[Dict[str, Any]] = None,
    progress: Optional[Callable[[str], None]] = None,
) -> Dict[str, Any]:
    """Registers every pair of ``pairs_file`` into ``out_dir``; returns the final summary dict.

    ``pairs_file``: a TSV or a 3DMatch gt.log, as for ``pcam batch``; ``fragments``: the folder of a
    gt.log's fragments (default: the log's folder). ``address``: None (in this process),
    ``"local"`` (a Ray instance on this machine, ``num_cpus`` CPUs, default all) or a Ray cluster
    address. ``threads``: threads per registration = CPUs per
    Ray task (default: 1 on Ray, every core in this process). ``chunk_size``: pairs per task.
    ``model``: a safetensors path visible to every node (None: the bundled model). ``options``:
    the keyword options of :func:`pcam.register` (``seed``, ``num_points``, ...); ``config`` is
    only recorded. ``force``: recompute pairs whose valid JSON already exists (default: keep
    them). ``progress`` receives one line per finished pair (None: quiet).
    """
    started = time.perf_counter()
    say = progress or (lambda line: None)
    options = dict(options or {})
    if threads is not None and threads < 1:
        raise PcamError(f"invalid option --threads: must be at least 1, got {threads}")
    if chunk_size < 1:
        raise PcamError(f"invalid option --chunk-size: must be at least 1, got {chunk_size}")
    if num_cpus is not None and num_cpus < 1:
        raise PcamError(f"invalid option --ray-cpus: must be at least 1, got {num_cpus}")
    pairs = read_pairs(pairs_file, fragments)
    model_path = os.path.abspath(model) if model is not None else None
    # A bad model file fails here, once, and a bad option next, before any task; the model's
    # warnings (no input convention) follow only when both are good.
    with warnings.catch_warnings(record=True) as model_warnings:
        warnings.simplefilter("always")
        loaded = _model(model_path)
    register_many([], model=loaded, **options)
    for w in model_warnings:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    settings = _batch_settings_record(config, **options)
    out_abs = os.path.abspath(os.fspath(out_dir))
    try:
        os.makedirs(out_abs, exist_ok=True)
    except OSError as e:
        raise PcamError(f"cannot create the output folder {os.fspath(out_dir)}: {e.strerror or e}") from None
    if threads is None:
        threads = 1 if address is not None else (os.cpu_count() or 1)

    # The batch's plan is the core's (that of `pcam batch`): the entries, the pairs to run (an
    # earlier valid result is kept unless forced), how a finished pair is recorded. This runner
    # adds its own fields to each entry: how often the pair was submitted, and where it ran.
    plan = BatchPlan([(p.name, p.source, p.target, p.gt) for p in pairs], out_abs, force=force,
                     fields={"attempts": 0, "node": None})
    todo = plan.todo
    by_name = {p.name: p for p in pairs}
    attempts = {name: 0 for name in todo}

    summary_state = {"executor": {"kind": "ray" if address is not None else "local"}, "jobs": 1}

    def write_summary(complete: bool) -> Dict[str, Any]:
        """summary.json as ``pcam batch`` writes it (the core's layout and counts)."""
        summary = plan.summary(
            pairs_file=os.fspath(pairs_file), out_dir=os.fspath(out_dir),
            complete=complete, jobs=summary_state["jobs"], threads_per_job=threads,
            elapsed_s=time.perf_counter() - started, model=loaded, settings=settings,
            executor=dict(summary_state["executor"], chunk_size=chunk_size, max_attempts=MAX_ATTEMPTS),
        )
        write_json_atomic(os.path.join(out_abs, SUMMARY), summary)
        return summary

    write_summary(not todo)
    if not todo:
        say(f"{len(pairs)} pairs: every result is already in {os.fspath(out_dir)}; nothing to run")
        return write_summary(True)

    task_args = (options, config, model_path, threads, out_abs)
    executor: _Executor
    if address is None:
        executor = _InProcess(lambda chunk: register_chunk(chunk, *task_args))
    else:
        executor = _OnRay(address, threads, num_cpus, task_args)
    summary_state["executor"] = executor.description
    summary_state["jobs"] = executor.concurrency
    done = 0
    in_flight = 0
    try:
        # A few tasks per slot are in flight, the rest wait here (retries join the end), so a
        # list of many thousand pairs does not become as many queued Ray tasks at once.
        queue = deque(_chunks([by_name[name] for name in todo], chunk_size))
        window = max(2, 4 * executor.concurrency)

        def top_up() -> int:
            submitted = 0
            while queue and in_flight + submitted < window:
                chunk = queue.popleft()
                for p in chunk:
                    attempts[p.name] += 1
                    plan.set_fields(p.name, attempts=attempts[p.name])
                executor.submit(chunk)
                submitted += 1
            return submitted

        in_flight += top_up()
        while in_flight:
            _, outcomes = executor.wait()
            in_flight -= 1
            for o in outcomes:
                p = by_name[o["name"]]
                error = o["error"]
                if o["status"] == "ok":
                    if o["model_sha256"] != loaded.sha256:
                        error = (f"the worker on {o['node']} ran model sha256 {o['model_sha256']}, "
                                 f"not {loaded.sha256}: every node needs the same pcam and model file")
                    elif plan.valid_result(p.name) is None:
                        error = (f"the result written on {o['node']} is not readable here: "
                                 "--out-dir must be on storage that every node shares")
                if error is not None and attempts[p.name] < MAX_ATTEMPTS:
                    say(f"pair {p.name} failed (attempt {attempts[p.name]} of {MAX_ATTEMPTS}), retrying: {error}")
                    queue.append([p])
                    continue
                done += 1
                plan.set_fields(p.name, node=o["node"])
                if error is None:
                    plan.record_ok(p.name, time_s=o["time_s"], reliable=o.get("reliable"),
                                   reliability_codes=o.get("reliability_codes"))
                    say(f"[{done}/{len(todo)}] {p.name}: ok in {o['time_s']:.2f} s on {o['node']}")
                else:
                    # The plan also removes a leftover file of an earlier run.
                    error = plan.record_failed(p.name, error=error, time_s=o["time_s"])
                    say(f"[{done}/{len(todo)}] {p.name}: failed after {attempts[p.name]} attempts: {error}")
                write_summary(False)
            in_flight += top_up()
    except BaseException:
        executor.cancel()
        executor.close()
        write_summary(False)
        raise
    executor.close()
    plan.remove_stale_temporaries()
    summary = write_summary(True)
    kept = summary["num_skipped"]
    say(f"{len(pairs)} pairs: {summary['num_ok']} ok ({kept} kept from an earlier run), "
        f"{summary['num_failed']} failed; summary in {os.path.join(os.fspath(out_dir), SUMMARY)}")
    return summary


def stderr_progress(line: str) -> None:
    """A ``progress`` callback for :func:`run_batch`: prints ``line`` on stderr at once."""
    print(line, file=sys.stderr, flush=True)
