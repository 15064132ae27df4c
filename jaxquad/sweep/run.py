"""`run_sweep`: the batch in chunks, each finished chunk written atomically so that a killed
sweep resumes where it stopped, split between processes, merged by process 0."""

from __future__ import annotations

import json
import os
import time
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxquad._progress import Progress
from jaxquad.errors import UserError
from jaxquad.io import _atomic_write
from jaxquad.plots.sweep import plot_sweep
from jaxquad.sweep.engine import _check_precision, _engine, _results, trace_times
from jaxquad.sweep.recorder import study_gains
from jaxquad.sweep.sampling import sample_vehicles
from jaxquad.sweep.study import Study, _fingerprint, study_to_toml
from jaxquad.sweep.summary import summarize

Array = jax.Array


DEFAULT_CHUNK = 8192


def _write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    _atomic_write(path, write)


def _write_text(path: Path, text: str) -> None:
    _atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def _chunk_path(out: Path, k: int) -> Path:
    return out / "chunks" / f"chunk-{k:06d}.npz"


def _read_chunk(
    path: Path, fingerprint: str, start: int, stop: int
) -> dict[str, np.ndarray] | None:
    """A finished chunk's results, or None if the file is missing, unreadable (truncated or
    corrupt: the chunk runs again) or not this chunk's."""
    if not path.exists():
        return None
    try:
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
        return None
    meta = (
        str(arrays.pop("fingerprint", "")),
        int(arrays.pop("start", -1)),
        int(arrays.pop("stop", -1)),
    )
    if meta != (fingerprint, start, stop):
        return None
    return arrays


class _Progress(Progress):
    """A tqdm bar over vehicles when tqdm is installed; else one line per chunk."""

    def __init__(self, total: int, enabled: bool, chunks: int):
        # As before: the sweep shows its bar on a redirected stderr too (identify does not).
        super().__init__(
            total, enabled, terminal_only=False, unit="vehicle", desc="sweep", smoothing=0.1
        )
        self.chunks = chunks

    def vehicles(self, count: int) -> None:
        if self.bar is not None:
            self.bar.update(count)

    def chunk(self, k: int, start: int, stop: int) -> None:
        self.line(
            f"jaxquad sweep: chunk {k + 1}/{self.chunks} (vehicles {start}-{stop - 1}) written"
        )


def run_sweep(
    study: Study,
    out: str | Path,
    *,
    chunk: int | None = None,
    resume: bool = False,
    plots: bool = True,
    progress: bool = True,
    devices: list[Any] | None = None,
    process_index: int | None = None,
    process_count: int | None = None,
    poll_s: float = 0.5,
) -> dict[str, Any] | None:
    """Run a study into folder `out` and return its summary.

    Writes ``study.toml`` (reproduces the study), ``sweep.json`` (the chunking), one file
    per finished chunk under ``chunks/`` (atomically: a killed sweep loses at most the chunk
    in flight), and at the end ``vehicles.npz`` (every per-vehicle result, see
    `simulate_vehicles` but the traces; also ``vehicles.parquet`` when pyarrow is installed),
    ``summary.json`` (`summarize`), ``altitude.npy`` ((n, S) float32 altitude traces at
    the times ``t`` of vehicles.npz, written chunk by chunk so memory stays bounded),
    ``run.json`` (timings, devices) and, with `plots`, the PNGs of `plot_sweep`.

    Args:
      chunk: vehicles per chunk file (default `DEFAULT_CHUNK`; when resuming, the sweep's
        own). A multiple of 1024 per device wastes nothing.
      resume: finish the sweep already in `out` (its study must equal `study`); without it,
        a folder that already holds a sweep is an error.
      devices: devices to run on (default: all local devices).
      process_index: this process's index in a multi-process sweep (default
        ``jax.process_index()``): chunk k runs on process k mod count; every process writes
        into the same `out` (a shared file system), and process 0 waits for all chunks,
        merges them and returns the summary (the others return None).
      process_count: the number of processes (default ``jax.process_count()``).
    """
    _check_precision(study)
    out = Path(out)
    pid = jax.process_index() if process_index is None else process_index
    count = jax.process_count() if process_count is None else process_count
    fingerprint = _fingerprint(study)
    manifest_path = out / "sweep.json"
    if manifest_path.exists():
        try:
            manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
            old_chunk, old_print = int(manifest["chunk"]), str(manifest["fingerprint"])
        except (OSError, ValueError, KeyError, TypeError):
            raise UserError(f"{manifest_path}: not a jaxquad sweep manifest") from None
        if not resume and pid == 0:
            raise UserError(
                f"--out {out}: already holds a sweep; add --resume to finish it, or choose "
                "another folder"
            )
        if old_print != fingerprint:
            raise UserError(
                f"--resume: the study differs from the one in {out / 'study.toml'} "
                "(resume it without changing the study options)"
            )
        if chunk is not None and chunk != old_chunk:
            raise UserError(f"--chunk {chunk}: the sweep in {out} uses --chunk {old_chunk}")
        chunk = old_chunk
    else:
        if resume and pid == 0 and count == 1:
            raise UserError(f"--resume: {out} holds no sweep to resume")
        chunk = DEFAULT_CHUNK if chunk is None else chunk
        if chunk < 1:
            raise UserError(f"--chunk {chunk}: must be at least 1")
        if pid == 0:
            _write_text(out / "study.toml", study_to_toml(study))
            _write_text(
                manifest_path,
                json.dumps({"fingerprint": fingerprint, "chunk": chunk, "n": study.n}, indent=1),
            )
        else:  # the other processes wait for process 0's manifest
            while not manifest_path.exists():
                time.sleep(poll_s)
    chunks = [(k, k * chunk, min((k + 1) * chunk, study.n)) for k in range(-(-study.n // chunk))]
    mine = [c for c in chunks if c[0] % count == pid]
    todo = [c for c in mine if _read_chunk(_chunk_path(out, c[0]), fingerprint, c[1], c[2]) is None]

    engine = _engine(study, devices)
    gains = study_gains(study)
    compile_before = engine.compile_s if engine.compiled is not None else 0.0
    bar = _Progress(sum(stop - start for _, start, stop in todo), progress, len(chunks))
    started = time.perf_counter()
    simulated = 0
    try:
        for k, start, stop in todo:
            sample = sample_vehicles(study, start, stop)
            raws = []
            for lo in range(0, stop - start, engine.per_call):
                hi = min(lo + engine.per_call, stop - start)
                raws.append(engine(sample, lo, hi, gains))
                bar.vehicles(hi - lo)
            raw = {key: np.concatenate([r[key] for r in raws]) for key in raws[0]}
            results = _results(study, sample, raw)
            _write_npz(
                _chunk_path(out, k),
                dict(
                    results,
                    fingerprint=np.asarray(fingerprint),
                    start=np.asarray(start),
                    stop=np.asarray(stop),
                ),
            )
            simulated += stop - start
            bar.chunk(k, start, stop)
    finally:
        bar.close()
    elapsed = time.perf_counter() - started
    compile_s = engine.compile_s - compile_before if engine.compiled is not None else 0.0
    if pid != 0:
        return None

    # Process 0 merges, waiting for the chunks of the other processes. The altitude traces
    # go chunk by chunk into a memory-mapped altitude.npy, so memory stays bounded.
    traces = None
    if study.trace_every:
        samples = len(trace_times(study))
        tmp_trace = out / ".altitude.npy.partial"
        traces = np.lib.format.open_memmap(
            tmp_trace, mode="w+", dtype=np.float32, shape=(study.n, samples)
        )
    scalars: dict[str, list[np.ndarray]] = {}
    for k, start, stop in chunks:
        part = _read_chunk(_chunk_path(out, k), fingerprint, start, stop)
        while part is None and count > 1:
            time.sleep(poll_s)
            part = _read_chunk(_chunk_path(out, k), fingerprint, start, stop)
        if part is None:
            raise UserError(f"{_chunk_path(out, k)}: missing; run again with --resume")
        if traces is not None:
            traces[start:stop] = part.pop("altitude")
        for key, value in part.items():
            scalars.setdefault(key, []).append(value)
    results = {key: np.concatenate(value) for key, value in scalars.items()}
    if traces is not None:
        traces.flush()
        del traces
        os.replace(tmp_trace, out / "altitude.npy")
        results["t"] = trace_times(study)
    _write_npz(out / "vehicles.npz", results)
    _write_parquet(out / "vehicles.parquet", results)
    summary = summarize(study, {k: v for k, v in results.items() if k != "t"})
    if study.trace_every:
        results["altitude"] = np.load(out / "altitude.npy", mmap_mode="r")
    _write_text(out / "summary.json", json.dumps(summary, indent=1) + "\n")
    run = {
        "devices": [str(d) for d in engine.devices],
        "processes": count,
        "block": engine.block,
        "chunk": chunk,
        "vehicles_simulated": simulated,
        "compile_s": round(compile_s, 3),
        "elapsed_s": round(elapsed, 3),
        "vehicle_steps_per_s": round(simulated * study.steps / (elapsed - compile_s), 1)
        if simulated and elapsed > compile_s
        else None,
        "jax": jax.__version__,
    }
    _write_text(out / "run.json", json.dumps(run, indent=1) + "\n")
    if plots:
        plot_sweep(study, results, summary, out)
    return summary


def _write_parquet(path: Path, results: Mapping[str, np.ndarray]) -> None:
    """The per-vehicle scalars as Parquet, when pyarrow is installed."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return
    columns = {k: v for k, v in results.items() if np.ndim(v) == 1 and k != "t"}
    _atomic_write(path, lambda tmp: pq.write_table(pa.table(columns), tmp))
