"""Run the fleet: expand the paths, hash each log where it is, analyse what the cache lacks on Dask, stream results.

One code path for a local cluster and a remote scheduler: :func:`run_fleet` takes a
``dask.distributed`` address or builds a :class:`~dask.distributed.LocalCluster` of worker
processes (one thread each, as many as the machine has cores unless told). Each log is two
tasks on a worker: its fingerprint (SHA-256, read where the worker is) and, unless the cache has
the result for that hash and these settings, its analysis. Results arrive with ``as_completed``
and are written to the cache (one JSON file per hash) as they come, so an interrupted run resumes.
"""

from __future__ import annotations

import glob
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from assistant.fleet.task import VEHICLE_PATTERN, analyze_url, fingerprint, is_url, plain, settings_key

__all__ = ["LOG_SUFFIXES", "FleetError", "FleetRun", "expand_paths", "run_fleet"]

LOG_SUFFIXES = (".bin", ".ulg", ".tlog", ".mcap")


class FleetError(ValueError):
    """Bad fleet input (no logs found, a bad scheduler address); one line for the CLI."""


def _is_glob(text: str) -> bool:
    return any(c in text for c in "*?[")


def expand_paths(paths: Iterable[str]) -> list[str]:
    """Files, folders (searched recursively for ``.BIN``/``.ulg``/``.tlog``/``.mcap``, any case) and globs; fsspec
    URLs are expanded with their file system. A named file is taken whatever its suffix. Sorted, duplicates dropped.

    Raises
    ------
    FleetError
        A path that does not exist or a glob/folder that matches no log.
    """
    out: list[str] = []
    for p in paths:
        if is_url(p):
            import fsspec

            fs, root = fsspec.core.url_to_fs(p)
            if _is_glob(root):
                found = fs.glob(root)
            elif fs.isdir(root):
                found = [f for f in fs.find(root) if f.lower().endswith(LOG_SUFFIXES)]
            else:
                found = [root] if fs.exists(root) else []
            if not found:
                raise FleetError(f"{p}: no log there")
            out += [fs.unstrip_protocol(f) for f in sorted(found)]
            continue
        if _is_glob(p):
            found = sorted(glob.glob(p, recursive=True))
            found = [f for f in found if os.path.isfile(f)]
            if not found:
                raise FleetError(f"{p}: the pattern matches no file")
            out += found
        elif os.path.isdir(p):
            found = sorted(str(f) for f in Path(p).rglob("*") if f.is_file() and f.suffix.lower() in LOG_SUFFIXES)
            if not found:
                raise FleetError(f"{p}: no .BIN, .ulg, .tlog or .mcap file in this folder")
            out += found
        elif os.path.isfile(p):
            out.append(p)
        else:
            raise FleetError(f"{p}: no such file or folder")
    seen: set[str] = set()
    unique = []
    for f in out:
        key = f if is_url(f) else os.path.abspath(f)
        if key not in seen:
            seen.add(key)
            unique.append(key)
    return unique


@dataclass
class FleetRun:
    """What a run did: the records (one per log, input order), and where they came from."""

    records: list[dict[str, Any]]
    computed: int = 0
    cached: int = 0
    workers: int = 0
    scheduler: str = ""
    wall_s: float = 0.0
    worker_memory: dict[str, Any] = field(default_factory=dict)
    phases: dict[str, float] = field(default_factory=dict)  # seconds: connect (cluster start), fingerprint, analyse


def _cache_file(cache_dir: Path, sha: str, key: str) -> Path:
    return cache_dir / f"{sha}-{key}.json"


def _read_cache(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError):  # a cache file cut short by a killed run: recompute it
        return None


def _write_cache(path: Path, record: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, allow_nan=False), encoding="utf-8")
    os.replace(tmp, path)  # atomic: a reader never sees half a file


def _client(scheduler: str | None, workers: int | None, memory_limit: str | None) -> tuple[Any, Any]:
    from dask.distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="20s"), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise FleetError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
    import dask

    n = workers or os.cpu_count() or 1
    # Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536 (memory back to the OS early): the analysis
    # allocates and frees many arrays of ~100 kB and takes 40 % more CPU so (measured); glibc's default instead.
    environ = {**dask.config.get("distributed.nanny.pre-spawn-environ"), "MALLOC_TRIM_THRESHOLD_": None}
    with dask.config.set({"distributed.nanny.pre-spawn-environ": environ}):
        # Every server on loopback at a free port (the HTTP one too: None still tries :8787).
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0",
                               memory_limit=memory_limit or "auto", silence_logs=40)
    return Client(cluster), cluster


def run_fleet(paths: list[str], settings: Any, *, cache_dir: str | Path, scheduler: str | None = None,
              workers: int | None = None, pattern: str = VEHICLE_PATTERN, progress: bool = True,
              on_record: Callable[[dict[str, Any]], None] | None = None, memory_limit: str | None = None,
              retries: int = 1, propose: bool = True, client: Any = None) -> FleetRun:
    """Analyse every log of ``paths`` (already expanded) on Dask, the cache first; returns a :class:`FleetRun`.

    Parameters
    ----------
    paths : list of str
        Local paths or fsspec URLs, each read by the worker that runs its task.
    settings : DesignSettings
        As ``mavtune analyze`` takes them; part of the cache key.
    cache_dir : str or Path
        One JSON file per (file hash, settings); a run finds there what a previous one computed.
    scheduler : str or None, optional
        ``tcp://HOST:PORT`` of a running ``dask scheduler``; ``None`` starts a local cluster. Default ``None``.
    workers : int or None, optional
        Local cluster size; default the machine's core count.
    pattern : str, optional
        Vehicle/date file-name pattern (:data:`assistant.fleet.task.VEHICLE_PATTERN`).
    progress : bool, optional
        A ``tqdm`` bar on stderr. Default True.
    on_record : callable or None, optional
        Called with each record as it arrives (cached ones first).
    memory_limit : str or None, optional
        Per local worker (``"2GB"``); default Dask's ``auto``.
    retries : int, optional
        Dask retries of a task whose worker died. Default 1.
    propose : bool, optional
        Design and propose gains per log (``analyze``'s work); ``False`` identifies only. Default True.
    client : dask.distributed.Client or None, optional
        A connected client to run on (the caller keeps and closes it; ``scheduler`` and ``workers`` are then
        unused): a benchmark warms its workers once and times runs apart from the cluster's start. Default None.
    """
    import time

    from dask.distributed import as_completed
    from tqdm import tqdm

    if not paths:
        raise FleetError("no logs to analyse")
    cache = Path(cache_dir)
    key = settings_key(settings, propose)
    t0 = time.monotonic()
    own = client is None
    if own:
        client, cluster = _client(scheduler, workers, memory_limit)
    else:
        cluster = None
    records: dict[int, dict[str, Any]] = {}
    run = FleetRun(records=[], scheduler=str(client.scheduler.address) if client.scheduler else "")
    try:
        run.workers = len(client.scheduler_info(n_workers=-1).get("workers", {}))
        bar = tqdm(total=len(paths), desc="mavtune fleet", unit="log", disable=not progress, file=None, dynamic_ncols=True)
        t1 = time.monotonic()
        run.phases["connect"] = t1 - t0
        prints = client.gather(client.map(fingerprint, paths, pure=False, retries=retries))
        t2 = time.monotonic()
        run.phases["fingerprint"] = t2 - t1
        pending = {}
        for i, (path, fp) in enumerate(zip(paths, prints)):
            if fp.get("sha256") is None:
                records[i] = {"file": path, "name": Path(path).name, "status": "unreadable", "reason": fp["error"], "sha256": None}
                bar.update(1)
                continue
            hit = _read_cache(_cache_file(cache, fp["sha256"], key))
            if hit is not None and hit.get("file") is not None:
                hit = {**hit, "file": path, "name": Path(path).name, "cached": True}
                records[i] = hit
                run.cached += 1
                bar.update(1)
                if on_record:
                    on_record(hit)
                continue
            pending[i] = (path, fp)
        # Files with the same content are one task (same key); each still gets its own row.
        futures: dict[str, Any] = {}
        index_of: dict[str, list[int]] = {}
        for i, (path, fp) in pending.items():
            k = f"mavtune-analyze-{fp['sha256']}-{key}"
            index_of.setdefault(k, []).append(i)
            if k not in futures:
                futures[k] = client.submit(analyze_url, path, settings, pattern=pattern, sha256=fp["sha256"], key=k, propose=propose,
                                           retries=retries, pure=False)
        for fut in as_completed(list(futures.values())):
            try:
                rec = plain(fut.result())
            except Exception as exc:  # noqa: BLE001 - a worker died or the task raised: the row says so
                first = index_of[fut.key][0]
                rec = {"file": pending[first][0], "name": Path(pending[first][0]).name, "sha256": pending[first][1]["sha256"],
                       "status": "failed", "reason": f"{type(exc).__name__}: {exc}"}
            if rec.get("status") != "failed":
                _write_cache(_cache_file(cache, rec["sha256"], key), rec)
            for i in index_of[fut.key]:
                path = pending[i][0]
                records[i] = {**rec, "file": path, "name": Path(path).name, "cached": False}
                if on_record:
                    on_record(records[i])
                bar.update(1)
            run.computed += 1
            fut.release()
        bar.close()
        run.phases["analyse"] = time.monotonic() - t2
        run.worker_memory = _worker_memory(client)
    finally:
        if own:
            client.close()
        if cluster is not None:
            cluster.close()
    run.records = [records[i] for i in range(len(paths))]
    run.wall_s = time.monotonic() - t0
    return run


def _worker_memory(client: Any) -> dict[str, Any]:
    """Resident memory per worker now and its peak (``ru_maxrss``), bytes, from the workers themselves."""
    def peak() -> dict[str, int]:
        import resource

        import psutil

        return {"rss": int(psutil.Process().memory_info().rss), "peak_rss": int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024}

    try:
        return dict(client.run(peak))
    except Exception as exc:  # noqa: BLE001 - memory figures are informative; the run's results stand without them
        return {"error": f"{type(exc).__name__}: {exc}"}
