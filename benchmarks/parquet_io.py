"""Write + read of a large windows table and a large frames table through `pipelines.contracts`
(page checksums, manifest-free value checks): the cost of the integrity checks.

Run it from two checkouts (before and after a change) and compare:

    python benchmarks/parquet_io.py --windows 200000 --frames 5000000 --repeats 3

On a shared machine the load moves between two runs more than the change does; `--interleaved`
times, in one process and alternating round by round, this checkout's write + read of a bare
file against the same `write_table` (checks, sort, fsync) with polars' own writer and a plain
polars read + `validate` (what `contracts` did before page checksums), and prints the best of
each and their ratio.
"""

from __future__ import annotations

import argparse
import contextlib
import json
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


@contextlib.contextmanager
def _polars_writer():
    """`contracts.write_table` as before page checksums: the same checks, sort, temporary file
    and fsync, written by polars."""
    ours = contracts.write_parquet
    contracts.write_parquet = lambda df, sink, metadata=None: df.write_parquet(
        sink, metadata=metadata)
    try:
        yield
    finally:
        contracts.write_parquet = ours


def interleaved(df: pl.DataFrame, contract, rounds: int) -> dict[str, float]:
    """Best write + read of a bare file: ours (checksums, value checks) against plain polars
    (validated as before), alternating so that both see the same load."""
    best = {"plain": float("inf"), "ours": float("inf")}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{contract.name}.parquet"
        for _ in range(rounds):
            for kind in ("plain", "ours"):
                t = time.perf_counter()
                if kind == "plain":
                    with _polars_writer():
                        contracts.write_table(df, path, contract)
                    contracts.validate(pl.read_parquet(path), contract, str(path))
                else:
                    contracts.write_table(df, path, contract)
                    contracts.read_table(path, contract)
                best[kind] = min(best[kind], time.perf_counter() - t)
    return {"plain_s": round(best["plain"], 3), "ours_s": round(best["ours"], 3),
            "ratio": round(best["ours"] / best["plain"], 2)}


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
