"""`ers simulate`: determinism, the exact CSV and MCAP formats, and the realism the paper needs
(blinker lead, speeds, no collisions, scenario gaps), measured from the written files."""

from __future__ import annotations

import json
import re

import numpy as np
import polars as pl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines.simulate import _lateral, simulate
from pipelines.simulate.writers import CSV_COLUMNS, EPOCH_S, SCHEMAS, TOPICS

# its tests share one expensive fixture: one xdist worker runs them all
pytestmark = pytest.mark.xdist_group("simulated_logs")

DT = 0.1
LENGTH = 4.5


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """One moderate simulation in both formats, shared by the measurement tests."""
    out = tmp_path_factory.mktemp("sim")
    summary = simulate(out, subjects=2, lane_changes=80, formats=("csv", "mcap"), rate_hz=10.0,
                       seed=7)
    return out, summary


def _read_csv(path) -> pl.DataFrame:
    return pl.read_csv(path, schema_overrides={"blinker": pl.String, "lane": pl.Int32,
                                               "is_ego": pl.Boolean})


@pytest.fixture(scope="module")
def frames(logs):
    out, _ = logs
    return pl.concat([_read_csv(p) for p in sorted((out / "csv").glob("*.csv"))])


def _json_decoder_factory():
    from mcap.decoder import DecoderFactory

    class JsonDecoders(DecoderFactory):
        def decoder_for(self, message_encoding, schema):
            return json.loads if message_encoding == "json" else None

    return JsonDecoders()


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    kwargs = {"subjects": 2, "lane_changes": 6, "formats": ("csv", "mcap"), "rate_hz": 10.0}
    a, b, c = (tmp_path / n for n in "abc")
    simulate(a, seed=3, **kwargs)
    simulate(b, seed=3, **kwargs)
    simulate(c, seed=4, **kwargs)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) == 5  # 2 csv, 2 mcap, manifest
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (a / "csv/subj01_sess1.csv").read_bytes() != (c / "csv/subj01_sess1.csv").read_bytes()
    assert (a / "mcap/subj01_sess1.mcap").read_bytes() != (c / "mcap/subj01_sess1.mcap"
                                                           ).read_bytes()


def test_csv_has_exactly_the_frames_columns_and_types(logs):
    out, _ = logs
    path = out / "csv" / "subj01_sess1.csv"
    text = path.read_text()
    lines = text.splitlines()
    assert lines[0].split(",") == CSV_COLUMNS
    row = re.compile(r"^subj01_sess1,subj01,(ego|s\d{3}_v\d),(true|false),\d+\.\d{3},"
                     r"-?\d+\.\d{3},-?\d+\.\d{3},-?\d+\.\d{4},\d+\.\d{3},(none|left|right|),[01]$")
    bad = [ln for ln in lines[1:] if not row.match(ln)]
    assert not bad, bad[:3]
    df = _read_csv(path)
    assert df.schema["t"] == pl.Float64 and df.schema["x"] == pl.Float64
    ego = df.filter(pl.col("is_ego"))
    assert set(ego["agent_id"]) == {"ego"}
    assert set(ego["blinker"]) <= {"none", "left", "right"} and ego["blinker"].null_count() == 0
    assert df.filter(~pl.col("is_ego"))["blinker"].null_count() == df.height - ego.height
    assert df.equals(df.sort(["t", "agent_id"], maintain_order=True))
    assert (df["heading"].abs() < np.pi).all()


def test_mcap_reads_back_as_schema_valid_json_matching_the_csv(logs):
    import jsonschema
    from mcap.reader import make_reader

    out, _ = logs
    csv = _read_csv(out / "csv" / "subj02_sess1.csv")
    counts = dict.fromkeys(TOPICS, 0)
    ego_rows = csv.filter(pl.col("is_ego"))
    with open(out / "mcap" / "subj02_sess1.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[_json_decoder_factory()])
        summary = reader.get_summary()
        assert {c.chunk_start_offset for c in summary.chunk_indexes}
        assert all(c.compression == "zstd" for c in summary.chunk_indexes)
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == set(SCHEMAS)
        for s in schemas.values():
            assert s.encoding == "jsonschema"
            jsonschema.Draft202012Validator.check_schema(json.loads(s.data))
        meta = [m for m in reader.iter_metadata() if m.name == "session"]
        assert len(meta) == 1
        assert meta[0].metadata == {"log_id": "subj02_sess1", "driver_id": "subj02",
                                    "simulator": "ers", "seed": "7"}
        validators = {name: jsonschema.Draft202012Validator(json.loads(s.data))
                      for name, s in schemas.items()}
        states = []
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert channel.message_encoding == "json"
            assert TOPICS[channel.topic] == schema.name
            validators[schema.name].validate(decoded)
            ns = decoded["stamp"]["sec"] * 10**9 + decoded["stamp"]["nanosec"]
            assert message.log_time == message.publish_time == ns
            counts[channel.topic] += 1
            if channel.topic == "/ego/state":
                states.append((ns, decoded["x"], decoded["lane"]))
    assert counts["/ego/state"] == counts["/ego/turn_signal"] == counts["/traffic/objects"]
    assert counts["/ego/state"] == ego_rows.height
    ns, x, lane = map(np.array, zip(*states))
    assert np.allclose((ns - EPOCH_S * 10**9) / 1e9, ego_rows["t"].to_numpy(), atol=1e-6)
    assert np.allclose(x, ego_rows["x"].to_numpy()) and (lane == ego_rows["lane"].to_numpy()).all()


def _ego_crossings(frames: pl.DataFrame):
    """(log, index of the first frame in the new lane) for every lane change in the data."""
    for _, ego in frames.filter(pl.col("is_ego")).sort(["log_id", "t"]).group_by(
            "log_id", maintain_order=True):
        t = ego["t"].to_numpy()
        lane = ego["lane"].to_numpy()
        contiguous = np.isclose(np.diff(t), DT)
        for i in np.flatnonzero((np.diff(lane) != 0) & contiguous) + 1:
            yield ego, t, i


def test_blinker_comes_on_one_to_two_seconds_before_the_lane_line(frames):
    leads, unsignalled = [], 0
    for ego, t, i in _ego_crossings(frames):
        blink = ego["blinker"].to_numpy()
        if blink[i - 1] == "none":
            unsignalled += 1
            continue
        j = i - 1
        while j > 0 and blink[j - 1] == blink[i - 1] and np.isclose(t[j] - t[j - 1], DT):
            j -= 1
        leads.append(t[i] - t[j])
        lanes = ego["lane"].to_numpy()
        assert blink[i - 1] == ("left" if lanes[i] > lanes[i - 1] else "right")
    leads = np.array(leads)
    assert len(leads) >= 70
    assert unsignalled <= 0.1 * len(leads)  # forgotten blinkers are rare
    assert ((leads >= 1.0 - DT) & (leads <= 2.0 + DT)).all(), np.sort(leads)[[0, -1]]


def test_ego_mostly_holds_15_to_20_and_nobody_collides(frames):
    ego = frames.filter(pl.col("is_ego"))
    speed = ego["speed"].to_numpy()
    assert ((speed >= 13) & (speed <= 22)).mean() > 0.8
    assert 15 <= np.median(speed) <= 20
    cars = frames.select("log_id", "t", "agent_id", "x", "lane")
    pairs = cars.join(cars, on=["log_id", "t", "lane"], suffix="_o").filter(
        pl.col("agent_id") < pl.col("agent_id_o"))
    gap = (pairs["x"] - pairs["x_o"]).abs().to_numpy() - LENGTH
    assert len(gap) > 1000 and gap.min() > 0, gap.min()
    with_ego = pairs.filter(pl.col("agent_id") == "ego")
    assert len(with_ego) > 100


def test_scenarios_are_separated_by_silent_gaps_and_ego_restarts(frames, logs):
    out, _ = logs
    manifest = json.loads((out / "manifest.json").read_text())
    for entry in manifest["logs"]:
        ego = frames.filter((pl.col("log_id") == entry["log_id"]) & pl.col("is_ego")).sort("t")
        t, x = ego["t"].to_numpy(), ego["x"].to_numpy()
        steps = np.diff(t)
        jumps = np.flatnonzero(steps > DT * 1.5)
        assert np.isclose(steps[steps <= DT * 1.5], DT).all()
        assert len(jumps) == entry["scenarios"] - 1
        assert (steps[jumps] >= 3.0).all()
        assert (x[jumps + 1] < 3.0).all() and x[0] < 3.0
        traffic = frames.filter((pl.col("log_id") == entry["log_id"]) & ~pl.col("is_ego"))
        per_id = traffic.group_by("agent_id").agg(pl.col("t").min().alias("a"),
                                                  pl.col("t").max().alias("b"))
        starts = [s["t_start"] for s in entry["scenario_list"]]
        ends = [s["t_end"] for s in entry["scenario_list"]]
        for a, b in per_id.select("a", "b").iter_rows():  # no id spans two scenarios
            k = int(np.searchsorted(starts, a + 1e-6)) - 1
            assert b <= ends[k] + 1e-6


def test_manifest_counts_match_the_data(frames, logs):
    out, summary = logs
    manifest = json.loads((out / "manifest.json").read_text())
    crossings = {}
    for ego, _, _ in _ego_crossings(frames):
        crossings[ego["log_id"][0]] = crossings.get(ego["log_id"][0], 0) + 1
    for entry in manifest["logs"]:
        assert crossings[entry["log_id"]] == entry["lane_changes"]["completed"]
        assert entry["files"] == [f"csv/{entry['log_id']}.csv", f"mcap/{entry['log_id']}.mcap"]
    assert summary["lane_changes"] >= 80 == summary["lane_changes_target"]
    assert summary["lane_changes"] <= 80 + 2 * 2  # each log stops at the scenario that hits it
    aborted = [e for entry in manifest["logs"] for e in entry["events"]
               if e["status"] == "aborted"]
    assert sum(entry["lane_changes"]["aborted"] for entry in manifest["logs"]) == len(aborted)


def test_one_format_goes_straight_into_the_folder_and_reruns_drop_stale_logs(tmp_path):
    simulate(tmp_path, subjects=3, lane_changes=3, formats=("mcap",), rate_hz=10.0, seed=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "manifest.json", "subj01_sess1.mcap", "subj02_sess1.mcap", "subj03_sess1.mcap"]
    (tmp_path / "mine.mcap").write_bytes(b"user file")
    simulate(tmp_path, subjects=1, lane_changes=2, formats=("mcap",), rate_hz=10.0, seed=1,
             sessions=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "manifest.json", "mine.mcap", "subj01_sess1.mcap", "subj01_sess2.mcap"]


def test_cli_end_to_end_interleaved_with_json_summary(ers, tmp_path):
    out = tmp_path / "logs"
    proc = ers("simulate", "-o", out, "--subjects", "2", "--lane-changes", "10", "--sessions",
               "2", "--interleave", "--seed", "5", "--json")
    summary = json.loads(proc.stdout)
    assert summary["logs"] == 4 and summary["lane_changes"] >= 10
    names = sorted(p.name for p in out.iterdir())
    assert names == ["manifest.json", "subj01_sess1.csv", "subj01_sess2.mcap",
                     "subj02_sess1.csv", "subj02_sess2.mcap"]
    assert set(summary["files"]) == set(names)
    quiet = ers("simulate", "-o", tmp_path / "q", "--subjects", "1", "--lane-changes", "2",
                "--formats", "csv", "--quiet")
    assert quiet.stdout == b"" and quiet.stderr == b""
    assert (tmp_path / "q" / "subj01_sess1.csv").is_file()


def test_cli_refuses_unknown_format_with_exit_2(ers, tmp_path):
    proc = ers("simulate", "-o", tmp_path / "o", "--formats", "csv,rosbag", expect=2)
    assert "rosbag" in proc.stderr.decode() and len(proc.stderr.decode().splitlines()) == 1
    assert not (tmp_path / "o").exists()


@settings(max_examples=60, deadline=None)
@given(y0=st.floats(-5, 5), v0=st.floats(-3, 3), a0=st.floats(-3, 3), y1=st.floats(-5, 5),
       duration=st.floats(0.5, 8))
def test_quintic_segments_meet_their_boundary_conditions(y0, v0, a0, y1, duration):
    c = _lateral.coefficients(np.array(y0), np.array(v0), np.array(a0), np.array(y1),
                              np.array(duration))
    y, v, a, _ = _lateral.evaluate(c, 0.0, duration, 0.0)
    assert np.allclose([y, v, a], [y0, v0, a0], atol=1e-9)
    y, v, a, _ = _lateral.evaluate(c, 0.0, duration, duration * (1 - 1e-12))
    assert np.allclose([y, v, a], [y1, 0.0, 0.0], atol=1e-6)
