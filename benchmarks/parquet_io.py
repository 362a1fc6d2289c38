"""Write + read of a large windows table and a large frames table through `pipelines.contracts`
(page checksums, manifest-free value checks): the cost of the integrity checks.

Run it from two checkouts (before and after a change) and compare:

    python benchmarks/parquet_io.py --windows 200000 --frames 5000000 --repeats 3

On a shared machine the load moves between two runs more than the change does; `--interleaved`
times, in one process and alternating round by round, this checkout's write + read of a bare
file and of a stage folder (manifest, digests) against what `contracts` did before page
checksums and value checks (62f4f22, copied below: the type, null and allowed-value checks,
the sort, polars' writer into a temporary file, fsync, rename; polars' reader and the same
checks), and prints the best of each, their ratios and the file sizes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import polars as pl

sys.path.insert(0, str(Path.cwd()))
from pipelines import contracts  # noqa: E402


def windows_table(n: int, steps: int, seed: int = 0) -> pl.DataFrame:
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.uniform(1.5, 2.5, (n, steps)), axis=1)
    y = np.cumsum(rng.normal(0, 0.05, (n, steps)), axis=1)
    return pl.DataFrame({
        "window_id": [f"w{i:08d}" for i in range(n)], "log_id": ["log0"] * n,
        "agent_id": ["ego"] * n, "driver_id": [f"d{i % 50}" for i in range(n)],
        "t0": np.arange(n, dtype=float), "mode": np.where(rng.random(n) < 0.8, "lane_keep",
                                                           "lane_change"),
        "split": np.where(rng.random(n) < 0.8, "train", "test"), "dt": np.full(n, 0.1),
        "x": x, "y": y, "v0": rng.uniform(5, 35, n), "f_gap": rng.uniform(0, 100, n)})


def frames_table(n: int, seed: int = 0) -> pl.DataFrame:
    rng = np.random.default_rng(seed)
    return pl.DataFrame({
        "log_id": np.repeat([f"log{i:03d}" for i in range(50)], n // 50),
        "agent_id": rng.integers(0, 40, n).astype(str), "driver_id": ["d"] * n,
        "is_ego": rng.random(n) < 0.1, "t": np.arange(n) * 0.04,
        "x": rng.normal(0, 1e3, n), "y": rng.normal(0, 5, n), "heading": rng.normal(0, 1, n),
        "speed": rng.uniform(0, 40, n), "blinker": np.where(rng.random(n) < 0.9, "none", "left"),
        "lane": rng.integers(1, 4, n).astype(np.int32)})


def _write_folder(df: pl.DataFrame, folder: Path, contract) -> None:
    """A stage folder as the stages write it (with its manifest where this ers has them)."""
    try:
        from pipelines import outputs
    except ImportError:  # an ers from before pipelines/outputs.py
        contracts.write_table(df, folder, contract)
        return
    with outputs.claim(folder, "bench") as out, out.update() as stage:
        contracts.write_table(df, stage, contract)


def time_round_trip(df: pl.DataFrame, contract, repeats: int) -> dict[str, float]:
    """Best of `repeats` write and read times: a bare .parquet file, and a stage folder."""
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        for kind in ("file", "folder"):
            path = Path(tmp) / (f"{contract.name}.parquet" if kind == "file" else kind)
            writes, reads = [], []
            for _ in range(repeats):
                t = time.perf_counter()
                if kind == "file":
                    contracts.write_table(df, path, contract)
                else:
                    _write_folder(df, path, contract)
                writes.append(time.perf_counter() - t)
                t = time.perf_counter()
                contracts.read_table(path, contract)
                reads.append(time.perf_counter() - t)
                if kind == "folder":  # a new process would hash the files again
                    sys.modules.get("pipelines.outputs") and \
                        sys.modules["pipelines.outputs"]._VERIFIED.clear()
            res[kind] = {"write_s": round(min(writes), 3), "read_s": round(min(reads), 3)}
    return res


def _before(contract):
    """The checks of `validate` before issue 19: columns, types, nulls, allowed values."""
    return contracts.Contract(contract.name, contract.columns, contract.nullable,
                              contract.allowed, contract.prefixed)


def write_before(df: pl.DataFrame, path: Path, contract) -> None:
    """`contracts.write_table` of a bare file as of 62f4f22 (before page checksums)."""
    df = contracts.validate(df, _before(contract), "<output>")
    if contract.sort_by:
        df = df.sort(list(contract.sort_by), maintain_order=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.fchmod(fd, 0o644)
    with os.fdopen(fd, "wb") as fh:
        df.write_parquet(fh, metadata=None)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def read_before(path: Path, contract) -> pl.DataFrame:
    """`contracts.read_table` of a bare file as of 62f4f22."""
    return contracts.validate(pl.read_parquet(path), _before(contract), str(path))


def interleaved(df: pl.DataFrame, contract, rounds: int) -> dict[str, float]:
    """Best write + read, alternating so that all three see the same load: before issue 19
    (a bare file), ours (a bare file: page checksums, value checks), ours into a stage folder
    (also the manifest with each file's SHA-256, and its check when read)."""
    best = {"before": float("inf"), "ours": float("inf"), "folder": float("inf")}
    cpu = dict(best)  # CPU seconds of all threads: the work, whatever the load
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / f"before-{contract.name}.parquet"
        bare = Path(tmp) / f"{contract.name}.parquet"
        folder = Path(tmp) / "folder"
        for _ in range(rounds):
            for kind in best:
                t, c = time.perf_counter(), time.process_time()
                if kind == "before":
                    write_before(df, base, contract)
                    read_before(base, contract)
                elif kind == "ours":
                    contracts.write_table(df, bare, contract)
                    contracts.read_table(bare, contract)
                else:
                    _write_folder(df, folder, contract)
                    contracts.read_table(folder, contract)
                best[kind] = min(best[kind], time.perf_counter() - t)
                cpu[kind] = min(cpu[kind], time.process_time() - c)
                if kind == "folder":  # a new process would check the manifest again
                    sys.modules["pipelines.outputs"]._VERIFIED.clear()
        size = {"before_mb": round(base.stat().st_size / 1e6, 2),
                "ours_mb": round(bare.stat().st_size / 1e6, 2)}
    return {"before_s": round(best["before"], 3), "ours_s": round(best["ours"], 3),
            "folder_s": round(best["folder"], 3),
            "ratio": round(best["ours"] / best["before"], 3),
            "folder_ratio": round(best["folder"] / best["before"], 3),
            "cpu_s": {k: round(v, 3) for k, v in cpu.items()},
            "cpu_ratio": round(cpu["ours"] / cpu["before"], 3),
            "folder_cpu_ratio": round(cpu["folder"] / cpu["before"], 3), **size}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--windows", type=int, default=200_000)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--frames", type=int, default=5_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--interleaved", type=int, default=0, metavar="ROUNDS",
                    help="Time ours against plain polars alternately, ROUNDS rounds.")
    a = ap.parse_args()
    if a.interleaved:
        print(json.dumps({
            "windows": interleaved(windows_table(a.windows, a.steps), contracts.WINDOWS,
                                   a.interleaved),
            "frames": interleaved(frames_table(a.frames), contracts.FRAMES, a.interleaved)}))
        return
    out = {"windows": time_round_trip(windows_table(a.windows, a.steps), contracts.WINDOWS,
                                      a.repeats),
           "frames": time_round_trip(frames_table(a.frames), contracts.FRAMES, a.repeats)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
