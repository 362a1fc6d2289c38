"""Ingest throughput, against the targets of issue 4.

1. CSV: `ingest` of one frames CSV vs a bare polars `read_csv` + `write_parquet` of the same
   file, in the same run (target: ingest at >= half the bare throughput).
2. MCAP JSON: messages per second through `ingest` of one sim-layout MCAP, on one core
   (target: >= 100k msg/s); and the bare `mcap` stream reader + `json.loads` over the same file.
3. Jobs: 8 CSV and 8 MCAP logs with `jobs=2` vs `jobs=1`, on the local pool and on Dask
   (target: >= 1.7x on 2 cores), and one log on 1 vs 2 polars threads.
4. Memory (`--only memory`): peak RSS of `ingest` in a child process on generated CSV and
   MCAP logs of growing size (target: < 1.5 GiB at 5 GB).

    python benchmarks/ingest.py --csv-mb 200 --mcap-steps 40000
    python benchmarks/ingest.py --only jobs --logs 8 --log-mb 40 --log-steps 20000
    python benchmarks/ingest.py --only memory --csv-gb 1,2,5 --mcap-gb 1,2,5

Files are generated in a temporary folder (or --work) and removed afterwards.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import platform
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import polars as pl

from pipelines.ingest import ingest


def make_csv(path: Path, megabytes: float, agents: int = 20, seed: int = 0) -> int:
    """A sim-layout frames CSV of about `megabytes`; returns its row count."""
    rows = int(megabytes * 1e6 / 95)
    steps = max(1, rows // agents)
    rng = np.random.default_rng(seed)
    t = np.repeat(np.arange(steps) / 10.0, agents)
    agent = np.tile(np.arange(agents), steps)
    n = t.size
    blinker = np.where(agent == 0, rng.choice(["none", "left", "right"], n, p=[.9, .05, .05]),
                       "")
    df = pl.DataFrame({
        "log_id": path.stem, "driver_id": path.stem.split("_")[0],
        "agent_id": np.where(agent == 0, "ego", np.char.add("car", agent.astype(str))),
        "is_ego": np.where(agent == 0, "true", "false"),
        "t": t, "x": 20.0 * t + 7.0 * agent, "y": rng.normal(0, 1, n),
        "heading": rng.normal(0, 0.05, n), "speed": rng.normal(20, 2, n),
        "blinker": blinker, "lane": agent % 3,
    })
    df.write_csv(path, float_precision=6)
    return n


def make_mcap(path: Path, steps: int, objects: int = 8, session: str = "subj01_sess1") -> int:
    """A sim-layout MCAP (JSON, zstd chunks); returns the number of messages."""
    from mcap.writer import Writer

    def schema(name):
        return json.dumps({"title": name, "type": "object"}).encode()

    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        ego = w.register_channel("/ego/state", "json",
                                 w.register_schema("ers.EgoState", "jsonschema",
                                                   schema("ers.EgoState")))
        sig = w.register_channel("/ego/turn_signal", "json",
                                 w.register_schema("ers.TurnSignal", "jsonschema",
                                                   schema("ers.TurnSignal")))
        obj = w.register_channel("/traffic/objects", "json",
                                 w.register_schema("ers.TrackedObjects", "jsonschema",
                                                   schema("ers.TrackedObjects")))
        for k in range(steps):
            ns = 1_700_000_000_000_000_000 + k * 100_000_000
            stamp = {"sec": ns // 10**9, "nanosec": ns % 10**9}
            x = 2.0 * k
            w.add_message(ego, ns, json.dumps({"stamp": stamp, "x": x, "y": math.sin(k / 50),
                                               "heading": 0.01, "speed": 20.0,
                                               "lane": 1}).encode(), ns)
            w.add_message(sig, ns, json.dumps({"stamp": stamp, "state": "none"}).encode(), ns)
            w.add_message(obj, ns, json.dumps({"stamp": stamp, "objects": [
                {"id": f"car{j}", "x": x + 10 * j, "y": 3.5 * (j % 3), "heading": 0.0,
                 "speed": 19.0, "lane": j % 3} for j in range(objects)]}).encode(), ns)
        w.add_metadata("session", {"log_id": session, "driver_id": session.split("_")[0],
                                   "simulator": "ers", "seed": "0"})
        w.finish()
    return 3 * steps


def make_big_csv(path: Path, gigabytes: float, agents: int = 20, block_mb: float = 100) -> int:
    """A sim-layout CSV of about `gigabytes`, written block by block (bounded memory); a few
    rows are duplicated or swapped in every block so the sort and the counts have work."""
    rows = 0
    steps_done = 0
    with path.open("wb") as fh:
        k = 0
        while fh.tell() < gigabytes * 1e9:
            block = work_block(path.stem, block_mb, agents, seed=k, step0=steps_done)
            steps_done += block.height // agents
            block.write_csv(fh, include_header=k == 0, float_precision=6)
            rows += block.height
            k += 1
    return rows


def work_block(log_id: str, megabytes: float, agents: int, seed: int, step0: int
               ) -> pl.DataFrame:
    rows = int(megabytes * 1e6 / 95)
    steps = max(2, rows // agents)
    rng = np.random.default_rng(seed)
    t = np.repeat((step0 + np.arange(steps)) / 10.0, agents)
    agent = np.tile(np.arange(agents), steps)
    n = t.size
    order = np.arange(n)
    swap = rng.integers(0, n - agents, 20)
    order[swap], order[swap + agents] = order[swap + agents], order[swap]  # a step back
    dup = np.sort(rng.integers(0, n, 10))
    order = np.insert(order, dup + 1, order[dup])  # a row repeated right after itself
    t, agent = t[order], agent[order]
    n = t.size
    blinker = np.where(agent == 0, rng.choice(["none", "left", "right"], n, p=[.9, .05, .05]),
                       "")
    return pl.DataFrame({
        "log_id": log_id, "driver_id": log_id.split("_")[0],
        "agent_id": np.where(agent == 0, "ego", np.char.add("car", agent.astype(str))),
        "is_ego": np.where(agent == 0, "true", "false"),
        "t": t, "x": 20.0 * t + 7.0 * agent, "y": rng.normal(0, 1, n),
        "heading": rng.normal(0, 0.05, n), "speed": rng.normal(20, 2, n),
        "blinker": blinker, "lane": agent % 3,
    })


def make_big_mcap(path: Path, gigabytes: float, objects: int = 20) -> int:
    """A sim-layout MCAP of about `gigabytes` with uncompressed chunks (so the size is the
    data's, not zstd's); JSON is formatted from templates, not json.dumps, to write fast."""
    from mcap.writer import CompressionType, Writer

    obj = ('{{"id": "car{j}", "x": {x:.3f}, "y": {y:.3f}, "heading": 0.0, "speed": 19.0, '
           '"lane": {lane}}}')
    steps = 0
    with path.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.NONE, chunk_size=4 * 1024 * 1024)
        w.start()
        chans = [w.register_channel(topic, "json", w.register_schema(
            name, "jsonschema", json.dumps({"title": name, "type": "object"}).encode()))
            for topic, name in (("/ego/state", "ers.EgoState"),
                                ("/ego/turn_signal", "ers.TurnSignal"),
                                ("/traffic/objects", "ers.TrackedObjects"))]
        ego, sig, objs = chans
        while fh.tell() < gigabytes * 1e9:
            for _ in range(1000):
                k = steps
                ns = 1_700_000_000_000_000_000 + k * 100_000_000
                stamp = f'{{"sec": {ns // 10**9}, "nanosec": {ns % 10**9}}}'
                x = 2.0 * k
                w.add_message(ego, ns, (f'{{"stamp": {stamp}, "x": {x}, "y": {math.sin(k / 50)}'
                                        f', "heading": 0.01, "speed": 20.0, "lane": 1}}')
                              .encode(), ns)
                state = "left" if k % 500 < 20 else "none"
                w.add_message(sig, ns, f'{{"stamp": {stamp}, "state": "{state}"}}'.encode(), ns)
                body = ", ".join(obj.format(j=j, x=x + 10 * j, y=3.5 * (j % 3), lane=j % 3)
                                 for j in range(objects))
                w.add_message(objs, ns, f'{{"stamp": {stamp}, "objects": [{body}]}}'.encode(),
                              ns)
                steps += 1
        w.add_metadata("session", {"log_id": path.stem, "driver_id": "subj01"})
        w.finish()
    return 3 * steps


_CHILD = """
import json, resource, sys, time
from pipelines.ingest import ingest
start = time.perf_counter()
s = ingest([sys.argv[1]], sys.argv[2])
print(json.dumps({"seconds": time.perf_counter() - start, "rows": s["rows"],
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def ingest_in_child(src: Path, out: Path, env: dict | None = None) -> dict:
    """Ingest `src` in a fresh process and return its time and peak RSS (the whole process:
    interpreter, polars, buffers)."""
    import subprocess

    proc = subprocess.run([sys.executable, "-c", _CHILD, str(src), str(out)],
                          check=False, capture_output=True, text=True,
                          env={**os.environ, **(env or {})})
    if proc.returncode:
        raise RuntimeError(f"ingest of {src} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench_memory(work: Path, csv_gb: list[float], mcap_gb: list[float]) -> dict:
    """Peak RSS of `ingest` on logs of growing size: flat means bounded memory."""
    out = {"csv": [], "mcap": []}
    for kind, sizes in (("csv", csv_gb), ("mcap", mcap_gb)):
        for gb in sizes:
            src = work / f"big_{kind}" / f"subj01_sess1.{kind}"
            src.parent.mkdir(exist_ok=True)
            make = make_big_csv if kind == "csv" else make_big_mcap
            gen, count = timed(functools.partial(make, src, gb))
            size = src.stat().st_size
            got = ingest_in_child(src, work / f"frames_{kind}")
            shutil.rmtree(work / f"frames_{kind}", ignore_errors=True)
            src.unlink()
            out[kind].append({"file_gb": size / 1e9, "generated_s": gen,
                              ("rows_written" if kind == "csv" else "messages"): count, **got})
            print(json.dumps({kind: out[kind][-1]}), file=sys.stderr, flush=True)
    return out


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def cpu_timed(fn):
    """(wall s, CPU s of this process over all its threads, result): on a shared machine the
    CPU time says what the work costs, the wall time what else was running."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - wall, time.process_time() - cpu, out


def bench_csv(work: Path, megabytes: float, given: Path | None = None) -> dict:
    if given is None:
        src = work / "csv" / "subj01_sess1.csv"
        src.parent.mkdir(parents=True)
        rows = make_csv(src, megabytes)
    else:  # a file kept from an earlier run (make_csv's layout): no minute spent writing it
        src, rows = given, None
    size = src.stat().st_size
    def bare_run():
        return pl.read_csv(src).write_parquet(work / "bare.parquet")

    load = os.getloadavg()[0]
    bare, bare_cpu, _ = cpu_timed(bare_run)
    ours, ours_cpu, _ = cpu_timed(lambda: ingest([str(src)], work / "frames_csv"))
    bare2, bare2_cpu, _ = cpu_timed(bare_run)
    ours2, ours2_cpu, summary = cpu_timed(lambda: ingest([str(src)], work / "frames_csv"))
    bare, ours = min(bare, bare2), min(ours, ours2)
    return {"csv_mb": size / 1e6, "rows": rows or summary["rows"],
            "load_average_at_start": load, "bare_s": bare, "ingest_s": ours,
            "bare_mb_s": size / 1e6 / bare, "ingest_mb_s": size / 1e6 / ours,
            "ratio": bare / ours, "bare_cpu_s": min(bare_cpu, bare2_cpu),
            "ingest_cpu_s": min(ours_cpu, ours2_cpu),
            "cpu_ratio": min(bare_cpu, bare2_cpu) / min(ours_cpu, ours2_cpu)}


def bench_mcap(work: Path, steps: int) -> dict:
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    src = work / "mcap" / "subj01_sess1.mcap"
    src.parent.mkdir(parents=True)
    messages = make_mcap(src, steps)

    def bare():
        n = 0
        with src.open("rb") as fh:
            for rec in StreamReader(fh).records:
                if type(rec) is Message:
                    json.loads(rec.data)
                    n += 1
        return n

    bare_s, n = timed(bare)
    assert n == messages
    runs = [cpu_timed(lambda: ingest([str(src)], work / "frames_mcap")) for _ in range(3)]
    ours, cpu = min(r[0] for r in runs), min(r[1] for r in runs)
    return {"mcap_mb": src.stat().st_size / 1e6, "messages": messages,
            "rows": runs[0][2]["rows"], "ingest_s": ours, "ingest_cpu_s": cpu,
            "msgs_per_s": messages / ours, "msgs_per_cpu_s": messages / cpu,
            "bare_decode_msgs_per_s": messages / bare_s}


def bench_jobs(work: Path, logs: int, megabytes: float, steps: int, repeat: int = 2) -> dict:
    """8 logs (CSV of `megabytes`, MCAP of `steps` steps) with 1 vs 2 workers, on the local
    pool and on a Dask LocalCluster (whose start-up is inside the timing, as a user sees it);
    and one log's ingest with polars on 1 vs 2 threads, which bounds what processes can add."""
    out = {"logs": logs, "csv_log_mb": megabytes, "mcap_log_steps": steps, "repeat": repeat,
           "load_average_at_start": os.getloadavg()[0]}
    for kind in ("csv", "mcap"):
        folder = work / f"many_{kind}"
        folder.mkdir()
        for i in range(logs):
            path = folder / f"subj{i:02d}_sess1.{kind}"
            if kind == "csv":
                make_csv(path, megabytes, seed=i)
            else:
                make_mcap(path, steps, session=path.stem)
        out[f"{kind}_total_mb"] = sum(p.stat().st_size for p in folder.iterdir()) / 1e6
        for executor in ("local", "dask"):
            times = {1: math.inf, 2: math.inf}
            for _ in range(repeat):  # best of: other jobs share the two cores
                for jobs in (1, 2):
                    dest = work / f"frames_{kind}_{executor}_{jobs}"
                    took, _ = timed(functools.partial(
                        ingest, [str(folder)], dest, jobs=jobs, executor=executor))
                    times[jobs] = min(times[jobs], took)
                    shutil.rmtree(dest)
            out[f"{kind}_{executor}"] = {"jobs1_s": times[1], "jobs2_s": times[2],
                                         "speedup": times[1] / times[2]}
            print(json.dumps({f"{kind}_{executor}": out[f"{kind}_{executor}"]}),
                  file=sys.stderr, flush=True)
        one = min(folder.iterdir())
        threads = {n: ingest_in_child(one, work / f"frames_threads_{kind}",
                                      {"POLARS_MAX_THREADS": str(n)})["seconds"]
                   for n in (1, 2)}
        shutil.rmtree(work / f"frames_threads_{kind}", ignore_errors=True)
        out[f"{kind}_one_log_threads"] = {"threads1_s": threads[1], "threads2_s": threads[2],
                                          "speedup": threads[1] / threads[2]}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--csv-mb", type=float, default=200.0)
    ap.add_argument("--csv-file", type=Path, default=None,
                    help="csv: time this CSV (make_csv's layout) instead of generating one")
    ap.add_argument("--mcap-steps", type=int, default=40000)
    ap.add_argument("--logs", type=int, default=8)
    ap.add_argument("--log-mb", type=float, default=40.0, help="jobs: size of each CSV log")
    ap.add_argument("--log-steps", type=int, default=20000, help="jobs: steps of each MCAP log")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--csv-gb", default="1,2,5", help="memory: CSV sizes (GB)")
    ap.add_argument("--mcap-gb", default="1,2,5", help="memory: MCAP sizes (GB)")
    ap.add_argument("--only", choices=["csv", "mcap", "jobs", "memory"], default=None)
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="ers-bench-ingest-", dir=args.work))
    results = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, "
                          f"Python {platform.python_version()}, polars {pl.__version__}"}
    try:
        if args.only in (None, "csv"):
            results["csv"] = bench_csv(work, args.csv_mb, args.csv_file)
        if args.only in (None, "mcap"):
            results["mcap"] = bench_mcap(work, args.mcap_steps)
        if args.only in (None, "jobs"):
            results["jobs"] = bench_jobs(work, args.logs, args.log_mb, args.log_steps)
        if args.only == "memory":
            results["memory"] = bench_memory(
                work, [float(x) for x in args.csv_gb.split(",") if x],
                [float(x) for x in args.mcap_gb.split(",") if x])
    finally:
        shutil.rmtree(work, ignore_errors=True)
    results["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    json.dump(results, sys.stdout, indent=2, default=float)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
