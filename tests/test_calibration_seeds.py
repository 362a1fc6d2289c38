"""benchmarks/calibration_seeds.py on tiny hand-made windows, with the real solver: every seed
deals disjoint fitting, calibration and test drivers, and the summary has one row per cell."""

import importlib.util
import itertools
from pathlib import Path

import numpy as np
import polars as pl

ROOT = Path(__file__).resolve().parents[1]
DRIVERS = [f"d{i}" for i in range(6)]
STEPS, DT = 11, 0.1


def _study():
    spec = importlib.util.spec_from_file_location(
        "calibration_seeds", ROOT / "benchmarks" / "calibration_seeds.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _windows() -> pl.DataFrame:
    """Per driver 8 lane-keeping and 4 lane-change windows (2 left, 2 right) from the origin,
    each driver with its own pace, as `ers segment` would cut them (split left for the study)."""
    rng = np.random.default_rng(3)
    t = np.arange(STEPS) * DT
    rows = []
    for d_i, driver in enumerate(DRIVERS):
        pace = 1.0 + 0.1 * d_i
        for k in range(12):
            mode = "lane_keep" if k < 8 else "lane_change"
            side = None if k < 8 else ("left" if k % 2 else "right")
            v0 = 15.0 + rng.normal()
            x = v0 * t + pace * rng.normal(0, 0.3) * t ** 2
            lateral = 0.0 if side is None else (1.0 if side == "left" else -1.0)
            y = (lateral * pace + rng.normal(0, 0.2)) * t ** 2 + rng.normal(0, 0.05, STEPS) * t
            rows.append({"window_id": f"{driver}-{k:02d}", "log_id": f"log-{driver}",
                         "agent_id": "ego", "driver_id": driver, "t0": float(k), "mode": mode,
                         "split": "train", "dt": DT, "x": x.tolist(), "y": y.tolist(),
                         "v0": v0, "direction": side})
    return pl.DataFrame(rows, schema_overrides={"direction": pl.String})


def test_each_seed_deals_disjoint_drivers_and_the_summary_has_one_row_per_cell():
    mod = _study()
    alphas = [1.0, 0.5]
    opts = {"alphas": alphas, "work_limit": 50.0, "time_limit": 20.0, "test_fraction": 0.3,
            "split_by": "driver", "calibration_fraction": 0.3, "unit": "window",
            "condition": "speed", "directions": "auto", "tolerance": 1e-6}
    out = mod.study(_windows(), [0, 1, 2], opts)
    tests = set()
    for run in out["runs"]:
        parts = run["drivers"]
        assert [len(parts[k]) for k in ("fitting", "calibration", "test")] == [3, 1, 2]
        for a, b in itertools.combinations(("fitting", "calibration", "test"), 2):
            assert not set(parts[a]) & set(parts[b]), (run["seed"], a, b)
        assert sorted(parts["fitting"] + parts["calibration"] + parts["test"]) == DRIVERS
        tests.add(tuple(parts["test"]))
        # each cell's per-driver coverage is over that seed's test drivers only
        assert all(set(c["by_driver"]) <= set(parts["test"]) for c in run["cells"])
    assert len(tests) > 1  # the seeds deal the drivers afresh
    keys = [(r["unit"], r["mode"], r["alpha"]) for r in out["summary"]]
    assert sorted(keys) == sorted(itertools.product(mod.UNITS, ["lane_change", "lane_keep"],
                                                    alphas))
    for r in out["summary"]:
        accs = [c["accuracy"] for run in out["runs"] for c in run["cells"]
                if (c["unit"], c["mode"], c["alpha"]) == (r["unit"], r["mode"], r["alpha"])]
        assert r["seeds"] == 3 and np.isclose(r["mean"], np.mean(accs))
        assert r["min"] == min(accs)
        assert r["below"] == np.mean([a < r["alpha"] - mod.MISS for a in accs])
        if r["unit"] == "window" and r["alpha"] == 0.5:
            assert r["promise"] == 0.5  # attainable: the promise is alpha itself
    table = mod.markdown(out["summary"]).splitlines()
    assert sum(line.startswith("| plain |") for line in table) == 2 * len(alphas)
