"""`ers predict` and `pipelines.predict` on three bundled sample logs taken through the real
ingest, segment, train and fit: the boxes are the fitted tubes placed at each pose, `--check`
reproduces `ers evaluate`'s oracle containment where the classifier agrees with the label,
the MCAP reads back as Foxglove scenes, and bad input exits 2 with the reason."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from conftest import PREDICT_LOGS as LOGS
from conftest import run_ers
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines import contracts, fingerprint, window_frame
from pipelines.conditioning import SCENE_FEATURES
from pipelines.predict import Predictor, by_step, corners, latest_steps, predict_frames
from pipelines.predict.foxglove import expected_entities

# its tests share one expensive fixture: one xdist worker runs them all
pytestmark = pytest.mark.xdist_group("predict_work")

@pytest.fixture(scope="module")
def predictor(work):
    return Predictor.load(work / "sets", work / "intent", windows=work / "windows")


def _log(work, log_id):
    return contracts.read_table(work / "frames" / f"{log_id}.parquet", contracts.FRAMES)


def test_boxes_are_the_predicted_modes_tube_at_the_pose(work, predictor):
    """Back in the window frame of the pose at t, every box spans its scored tube's bounds at
    that step, placed for the speed at t; the frame is the lane direction at the pose (the
    sets were fitted in the road frame)."""
    from pipelines.predict.scene import scene_steps

    assert predictor.frame == "road"
    assert predictor.modes == ("lane_keep", "lane_change_left", "lane_change_right")
    frames = _log(work, "subj01_sess1")
    chunk = next(predict_frames(frames, predictor, agents="ego", stride=0.5))
    rows = chunk.summary.filter(pl.col("alpha") == 1.0)
    table = by_step(chunk.table.filter(pl.col("alpha") == 1.0))
    assert set(table["step"].unique()) == set(range(1, 51))
    assert table.height == 50 * rows.height
    poses = scene_steps(frames, predictor.settings, "ego")
    modes = rows["mode"].unique().to_list()
    assert len(modes) == 3, "the classifier calls keeping and changes to both sides"
    for mode in modes:
        t = rows.filter(pl.col("mode") == mode)["t"][0]
        pose = poses.filter(pl.col("t") == t)
        x0, y0, v0, theta = (pose[c][0] for c in ("x", "y", "speed", "lane_dir"))
        boxes = table.filter(pl.col("t") == t).sort("step")
        assert np.allclose(boxes["yaw"].to_numpy(), theta)
        m = predictor.modes.index(mode)
        lo_x, hi_x = predictor.conditioning.place(predictor.lower_x[m, 1],
                                                  predictor.upper_x[m, 1], np.array([v0]),
                                                  predictor.dt)
        c = corners(boxes["x"].to_numpy(), boxes["y"].to_numpy(), theta,
                    boxes["half_length"].to_numpy(), boxes["half_width"].to_numpy())
        u, v = window_frame.to_window(c[..., 0], c[..., 1], x0, y0, theta)
        assert np.allclose(u.min(axis=1), lo_x[0, 1:]) and np.allclose(u.max(axis=1),
                                                                      hi_x[0, 1:])
        assert np.allclose(v.min(axis=1), predictor.lower_y[m, 1, 1:])
        assert np.allclose(v.max(axis=1), predictor.upper_y[m, 1, 1:])
    # under `speed` the boxes move on with the speed at t, the tube itself does not
    assert predictor.conditioning.condition == "speed"


@pytest.fixture(scope="module")
def variants(work, predictor):
    """The fixture's sets read as fitted with each (condition, directions) choice."""
    from pipelines.intent import load_model

    sets = contracts.read_table(work / "sets", contracts.SETS)
    model = load_model(work / "intent")
    steps = len(sets["lower_x"][0])
    planted = np.zeros((steps, 1 + len(SCENE_FEATURES)))  # 0.01 i + 0.02 i f_lead_rel_speed
    planted[:, 0] = 0.01 * np.arange(steps)
    planted[:, 1 + SCENE_FEATURES.index("f_lead_rel_speed")] = 0.02 * np.arange(steps)
    scene = {"scene_features": pl.lit(list(SCENE_FEATURES)),
             "scene_coef": pl.lit(planted.ravel().tolist())}
    return {(c, d): Predictor(sets.with_columns(condition=pl.lit(c), directions=pl.lit(d),
                                                **(scene if c == "scene" else {})),
                              model, settings=predictor.settings, frame="road")
            for c in ("none", "speed", "scene") for d in ("pooled", "mirror")}


@settings(max_examples=40, deadline=None)
@given(x=st.floats(-1e4, 1e4), y=st.floats(-1e4, 1e4), heading=st.floats(-3.14, 3.14),
       speed=st.floats(0.0, 40.0), frame=st.sampled_from(["road", "heading"]),
       condition=st.sampled_from(["none", "speed", "scene"]),
       directions=st.sampled_from(["pooled", "mirror"]), lateral=st.floats(-1.0, 1.0))
def test_predict_is_the_tube_in_the_pose_frame(variants, x, y, heading, speed, frame,
                                               condition, directions, lateral):
    """Any pose: box centres rotated back from the pose give the tube centres, plus v0 t under
    `speed` and also the planted nominal of the pose's scene under `scene`; half extents are
    the tube's half widths; a mirrored right change gets the left tube reflected."""
    import copy

    p = copy.copy(variants[(condition, directions)])
    p.frame = frame
    lane_dir = heading + 0.1
    feats = {f: [lateral if "lateral" in f else 0.0]
             for f in (*p.model.features, *SCENE_FEATURES)}
    feats["f_speed"] = feats["f_lead_rel_speed"] = [speed]
    states = pl.DataFrame({"x": [x], "y": [y], "heading": [heading], "speed": [speed],
                           "lane_dir": [lane_dir], **feats})
    tubes = p.predict(states)
    m = p.modes.index(tubes.mode[0])
    theta = lane_dir if frame == "road" else heading
    assert np.isclose(tubes.yaw[0], theta)
    u, v = window_frame.to_window(tubes.x[0], tubes.y[0], x, y, theta)
    step = np.arange(1, 51)
    shift = speed * 0.1 * step if condition != "none" else 0.0
    if condition == "scene":
        shift = shift + 0.01 * step + 0.02 * step * speed
    assert np.allclose(u, 0.5 * (p.lower_x[m, :, 1:] + p.upper_x[m, :, 1:]) + shift, atol=1e-6)
    assert np.allclose(v, 0.5 * (p.lower_y[m, :, 1:] + p.upper_y[m, :, 1:]), atol=1e-6)
    assert np.allclose(tubes.half_width[0], 0.5 * (p.upper_y[m, :, 1:] - p.lower_y[m, :, 1:]))
    if directions == "mirror" and tubes.mode[0] == "lane_change_right":
        left = p.modes.index("lane_change_left")
        assert np.allclose(p.lower_y[m], -p.upper_y[left])


def test_mirrored_sets_predict_both_directions(variants, work):
    """With directed sets the classifier's side picks the tube: left and right changes of the
    sample get their own (reflected) tubes."""
    p = variants[("none", "mirror")]
    assert p.modes == ("lane_keep", "lane_change_left", "lane_change_right")
    rows = pl.concat([c.summary for c in predict_frames(_log(work, "subj01_sess1"), p,
                                                        agents="ego", stride=0.5)])
    assert set(rows["mode"].unique()) == set(p.modes)


def test_predict_from_neighbours_is_the_stream_at_the_last_step(work, predictor):
    """`predict(states, neighbours)` computes the features as segment does: the ego's last
    lattice step gets the same mode, score and boxes as the streamed prediction there."""
    frames = _log(work, "subj02_sess1")
    ego = frames.filter(pl.col("is_ego"))
    others = frames.filter(~pl.col("is_ego"))
    tubes = predictor.predict(ego, others)
    rows = latest_steps(ego, others, predictor.settings)
    streamed = pl.concat([c.table for c in predict_frames(frames, predictor, agents="ego")])
    last = by_step(streamed.filter(pl.col("t") == rows["t"][0])).sort("alpha", "step")
    assert last["mode"][0] == tubes.mode[0]
    assert np.isclose(last["mode_score"][0], tubes.mode_score[0])
    assert np.allclose(last["x"].to_numpy(), tubes.x[0].reshape(-1))
    assert np.allclose(last["y"].to_numpy(), tubes.y[0].reshape(-1))


def test_check_reproduces_evaluate_where_the_classifier_agrees(work):
    """Per held-out window whose predicted mode is its label, `--check`'s `inside` is
    `ers evaluate`'s oracle `inside`; so are the accuracies per mode and alpha."""
    windows = contracts.read_table(work / "windows", contracts.WINDOWS)
    test = contracts.modelled(windows).filter(pl.col("split") == "test")
    logs = sorted(test["log_id"].unique().to_list())
    out = work / "pred-check"
    proc = run_ers("predict", work / "frames" / f"{logs[0]}.parquet", "--sets",
                   work / "sets", "--model", work / "intent", "--windows", work / "windows",
                   "-o", out, "--agents", "ego", "--check", "-q", "--json")
    summary = json.loads(proc.stdout)
    got = contracts.read_table(out / f"{logs[0]}.parquet", contracts.PREDICTIONS)
    per_window = contracts.read_table(work / "metrics" / "windows.parquet",
                                      contracts.WINDOW_METRICS).filter(
        pl.col("mode_source") == "oracle")
    joined = (per_window.join(test.select("window_id", "log_id", "agent_id", "t0"),
                              on="window_id")
              .filter(pl.col("log_id") == logs[0])
              .join(got.select("agent_id", pl.col("t").alias("t0"), "alpha",
                               pl.col("mode").alias("predicted"),
                               pl.col("inside").alias("online")),
                    on=["agent_id", "t0", "alpha"], how="left"))
    assert joined["online"].null_count() == 0, "every held-out window start was predicted"
    agree = joined.filter(pl.col("predicted") == pl.col("used_mode"))  # the labelled set's
    assert agree.height > 50 and agree["used_mode"].n_unique() == 3  # keep, left, right
    assert (agree["inside"] == agree["online"]).all()
    acc = agree.group_by("used_mode", "alpha").agg(pl.col("inside").mean().alias("a"),
                                              pl.col("online").mean().alias("b"))
    assert np.allclose(acc["a"].to_numpy(), acc["b"].to_numpy())
    check = contracts.read_table(out / "check.parquet", contracts.PREDICTION_CHECKS)
    rows = got
    # a prediction is inside when every step is; a step is unknown only past the log's end
    steps = by_step(got)
    every = steps.group_by("agent_id", "t", "alpha").agg(
        pl.col("step_inside").all().alias("all"), pl.col("step_inside").null_count().alias("u"),
        pl.col("inside").first())
    assert (every.filter(pl.col("u") == 0)["all"] == every.filter(pl.col("u") == 0)["inside"]
            ).all()
    assert every.filter(pl.col("u") > 0)["inside"].null_count() == every.filter(
        pl.col("u") > 0).height
    want = rows.group_by("mode", "alpha").agg(
        pl.len().alias("n"), pl.col("inside").is_not_null().sum().alias("c"),
        pl.col("inside").cast(pl.Float64).mean().alias("acc")).sort("mode", "alpha")
    assert check["n_predictions"].to_list() == want["n"].to_list()
    assert check["n_checked"].to_list() == want["c"].to_list()
    assert np.allclose(check["accuracy"].to_numpy(), want["acc"].to_numpy())
    # the log's end: predictions whose horizon runs past it are not checked
    assert check["n_checked"].sum() < check["n_predictions"].sum()
    assert summary["check"] == check.to_dicts() and summary["logs"] == 1
    assert summary["agent_steps"] == got.height // 2  # two alphas


def test_cli_writes_one_file_per_log_keeps_foreign_files_and_draws_scenes(work):
    """Every agent of every log at every 30 s step, one Parquet file per log beside a foreign
    file kept as it was; the MCAP holds one Foxglove SceneUpdate per predicted step with the
    step's agents and sets."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out, scene = work / "pred-all", work / "scene.mcap"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    run_ers("predict", work / "frames", "--sets", work / "sets", "--model", work / "intent",
            "-o", out, "--alpha", "1", "--stride", "30", "-q", "--force", "--mcap", scene)
    names = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    assert names == ["notes.txt"] + [f"{Path(n).stem}.parquet" for n in LOGS]
    assert (out / "notes.txt").read_text() == "mine"
    with open(scene, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        schemas = {s.name for s in reader.get_summary().schemas.values()}
        msgs = list(reader.iter_decoded_messages())
    assert schemas == {"foxglove.SceneUpdate"}
    assert sorted({c.topic for _, c, _, _ in msgs}) == [
        f"/ers/{Path(n).stem}/scene" for n in LOGS]
    for name in LOGS:
        log_id = Path(name).stem
        table = contracts.read_table(out / f"{log_id}.parquet", contracts.PREDICTIONS)
        frames = _log(work, log_id)
        # every agent of the log, at the 30 s lattice steps where it is seen
        assert table["agent_id"].n_unique() == frames.filter(
            ((pl.col("t") / 30).round() * 30 - pl.col("t")).abs() < 0.05)["agent_id"].n_unique()
        assert ((table["t"] / 30).round() * 30 - table["t"]).abs().max() < 1e-9
        assert set(table["alpha"].unique()) == {1.0}
        assert table["x"].list.len().unique().to_list() == [50]
        meta = json.loads(contracts.read_parquet_metadata(out / f"{log_id}.parquet")
                          ["ers.predict"])
        assert meta["frame"] == "road" and meta["alphas"] == [1.0]
        mine = [m for _, c, m, d in msgs if c.topic == f"/ers/{log_id}/scene"]
        updates = [d for _, c, _, d in msgs if c.topic == f"/ers/{log_id}/scene"]
        steps = sorted(table["t"].unique().to_list())
        assert [m.log_time for m in mine] == [round(t * 1e9) for t in steps]
        assert [len(u.entities) for u in updates] == \
            expected_entities(frames, table, 0.1).tolist()
        first = updates[0]
        assert first.deletions[0].type == 1  # ALL: each update is the whole scene
        sets = [e for e in first.entities if e.id.startswith("set/")]
        assert len(sets) == table.filter(pl.col("t") == steps[0]).height
        assert all(len(e.cubes) == 50 for e in sets)
        assert len(first.entities) > len(sets)  # the agents' poses


def _load(work, **kw):
    kw.setdefault("windows", None)
    return Predictor.load(work / "sets", kw.pop("model", work / "intent"), **kw)


def test_bad_input_is_refused_with_the_reason(work, tmp_path):
    from pipelines.errors import InputError, UsageError

    with pytest.raises(UsageError, match=r"no set for mode lane_keep at alpha 0\.3 \(its "
                                         r"sets are at alpha 0\.5, 1\)"):
        _load(work, alphas=[0.3])
    with pytest.raises(UsageError, match="frame mismatch: the sets were fitted in the road "
                                         "frame, prediction was asked for the heading frame"):
        _load(work, settings={"frame": "heading"})
    model = tmp_path / "intent"
    shutil.copytree(work / "intent", model)
    doc = json.loads((model / "model.json").read_text())
    doc["dt"] = 0.2
    (model / ".ers-manifest.json").unlink()
    (model / "model.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="sets and intent model were fitted on different "
                                         "windows: the sets' dt is 0.1 s, the model's 0.2 s"):
        _load(work, model=model)
    doc = json.loads((work / "intent" / "model.json").read_text())  # trained on other windows
    doc[fingerprint.METADATA_KEY]["lane_keep"]["sha256"] = "0" * 64
    (model / "model.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"fitted on different windows \(mode lane_keep: "):
        _load(work, model=model)
    _load(work, model=model, accept_mismatch=True)
    windows = contracts.read_table(work / "windows", contracts.WINDOWS)
    fewer = windows.filter(pl.col("window_id") != windows.filter(
        pl.col("split") == "train")["window_id"][0])
    contracts.write_table(fewer, tmp_path / "windows.parquet", contracts.WINDOWS)
    with pytest.raises(InputError, match="fitted on other training windows than"):
        _load(work, windows=tmp_path / "windows.parquet")
    _load(work, windows=tmp_path / "windows.parquet", accept_mismatch=True)
    p = _load(work)
    frames = _log(work, "subj01_sess1")
    import copy

    flat = copy.copy(p)  # a log without lane indices, and none derived: no road frame
    flat.settings = {**p.settings, "lane_width": 0.0}
    no_lanes = frames.with_columns(pl.lit(None, pl.Int32).alias("lane"))
    with pytest.raises(UsageError, match="has no lanes .* but the sets were fitted in the "
                                         "road frame"):
        next(predict_frames(no_lanes, flat, agents="ego"))
    assert p.predict(frames.head(0).with_columns(
        [pl.lit(0.0).alias(f) for f in p.model.features])).x.shape == (0, 2, 50)
    with pytest.raises(UsageError, match="stride 0.15 s is not a positive multiple"):
        next(predict_frames(_log(work, "subj01_sess1"), p, stride=0.15))
    with pytest.raises(InputError, match="no agent nobody in the frames"):
        next(predict_frames(_log(work, "subj01_sess1"), p, agents="nobody"))
    with pytest.raises(InputError, match="no agent ego in the frames"):
        next(predict_frames(frames.filter(~pl.col("is_ego")), p, agents="ego"))


def test_cli_exits_2_with_one_line_and_writes_nothing(work, tmp_path):
    proc = run_ers("predict", work / "frames" / "subj01_sess1.parquet", "--sets",
                   work / "sets", "--model", work / "intent", "-o", tmp_path / "out",
                   "--alpha", "0.3", expect=2)
    err = proc.stderr.decode()
    assert err.startswith("ers: error: ") and err.count("\n") == 1, err
    assert "no set for mode lane_keep at alpha 0.3" in err
    assert not (tmp_path / "out").exists()


def test_parts_are_written_as_one_file_or_not_at_all(tmp_path):
    """`write_parts_atomic`: the parts' rows in order, validated; a bad part leaves no file
    (nor a temporary one) behind."""
    from pipelines.errors import InputError

    def part(t0, n, x=1.0):
        return pl.DataFrame({"log_id": "a", "agent_id": "b", "t": np.arange(n) + t0,
                             "mode": "lane_keep", "mode_score": 0.0, "alpha": 1.0, "yaw": 0.0,
                             "x": [[x, x]] * n, "y": [[0.0, 0.0]] * n,
                             "half_length": [[1.0, 1.0]] * n, "half_width": [[1.0, 1.0]] * n})

    path = tmp_path / "a.parquet"
    assert contracts.write_parts_atomic(iter([part(0, 3), part(3, 2)]), path,
                                        contracts.PREDICTIONS, {"k": "v"}) == 5
    back = contracts.read_table(path, contracts.PREDICTIONS)
    assert back["t"].to_list() == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert contracts.read_parquet_metadata(path)["k"] == "v"
    with pytest.raises(InputError, match="implausible value"):
        contracts.write_parts_atomic(iter([part(0, 3), part(3, 1, x=float("nan"))]),
                                     tmp_path / "b.parquet", contracts.PREDICTIONS)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.parquet"]


def test_ahead_keeps_order_and_hands_over_the_producers_error():
    from pipelines.predict.stream import ahead

    assert list(ahead(iter(range(50)), depth=2)) == list(range(50))

    def broken():
        yield 1
        raise ValueError("bad log")

    got = ahead(broken())
    assert next(got) == 1
    with pytest.raises(ValueError, match="bad log"):
        next(got)
